"""Proof that the TTNPB learned: prediction error with baselines, and the map of the trained PBs.

Prediction error. On the held-out part of every trial (the last ``validation_fraction`` of it,
never trained on), from every start t the model is rolled out ``horizon`` steps on its own predictions
with the true x and u (``TTNPB.rollout``, as the MPC uses it), the LSTM state warmed up by running the
model teacher forced over all the preceding steps of the trial, and the trial's trained PB. The error is
the RMSE [sensor unit] over the 72 force features and the ``h`` predicted steps F_{t+1}..F_{t+h}
(``h = 1``: one-step, ``h = horizon``: the multi-step error). Baselines measured on the same starts:
persistence (F_{t+k} = F_t) and the same network trained the same way without PB (p fixed to 0).

Over seeds (:func:`seed_comparison`). One training of each network is one draw (weight init and data
order), and the spread between seeds can exceed the gap between the two networks (``docs/method.md``).
So the comparison is also made over several seeds, each seed training both networks; the table gives
each predictor's mean and spread over the seeds and in how many seeds TTNPB beat the no-PB network, and
"TTNPB beats both baselines" is judged on the means.

PB map. PCA of the K trained PBs (:func:`pb_pca`); ``nn_same_surface`` is the fraction of trials whose
nearest other trial (Euclidean, in PB space: PCA of 2-D points is a rotation, so distances are the same in
the PCA plane) is of the same surface (with one trial per (surface, σ), that is the other σ);
``silhouette`` is the silhouette score of the PBs grouped by surface (the usual definition; a surface with
one trial scores 0). ``pc1_order``/``pc2_order`` list the surfaces by their mean coordinate on each axis.
When the surfaces are the simulator's presets, the Spearman rank correlation of PC1 with friction and of
PC2 with softness says whether the axes follow them. The axes' signs follow a stated rule
(:func:`orient_pb_axes`): PC1 points from low to high friction, PC2 from rigid to soft, so both
correlations are reported as non-negative and only their magnitude carries information.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
import scipy.stats
import sklearn.metrics
import torch
from sklearn.decomposition import PCA
from tqdm.auto import tqdm

from ttnpb.config import is_integer, to_dict
from ttnpb.data.trial import Trial
from ttnpb.errors import TTNPBError
from ttnpb.execution import Executor
from ttnpb.model.baselines import PERSISTENCE, Persistence
from ttnpb.model.checkpoint import ModelFileError, TrainedModel, load_model, read_torch_file
from ttnpb.model.config import TrainConfig
from ttnpb.model.features import baseline_mismatch
from ttnpb.model.network import TTNPB
from ttnpb.model.training import (
    Sequences,
    controlled_summary,
    data_digest,
    no_pb_config,
    prepare_trials,
    read_dataset,
    resume_path,
    seed_pair_configs,
    torch_threads,
    train_models,
    train_on_trials,
)
from ttnpb.sensor.layout import SUMMARY_NAMES

HORIZON = 4  # N_step of the MPC
SHORT_HISTORY = 30  # [steps] of history in the short-history table: N_max of online recognition
PREDICTORS = ("ttnpb", "no_pb", "persistence")


class EvaluationError(TTNPBError, ValueError):
    """The model and the dataset do not fit together (other trials, lengths); the message says which."""


# --------------------------------------------------------------------------------------------------
# Prediction error
# --------------------------------------------------------------------------------------------------


Predictor = TrainedModel | Persistence  # what a prediction table compares: a trained model or a baseline


@torch.no_grad()
def rollout_squared_errors(network: TTNPB | Persistence | None, pb: torch.Tensor, seq: Sequences,
                           horizon: int = HORIZON, warmup: int | None = None) -> np.ndarray:
    """Squared errors of h-step rollouts from every held-out start of one trial.

    ``network``: a TTNPB or a baseline with its interface (:class:`~ttnpb.model.baselines.Persistence`;
    None stands for it). ``warmup`` None warms the LSTM state up over every preceding step
    of the trial; an int uses only the last ``warmup`` steps before each start, from a zero state (a
    short history, as right after a change of surface). Returns (N_starts, horizon, 72) [sensor unit²],
    NaN where the step t+k lies beyond the trial (starts near the end are kept for shorter horizons).
    """
    length, first = len(seq), seq.n_train - 1  # first start: its F_{t+1} is the first held-out row
    starts = torch.arange(first, length - 1)  # (N,) every start with at least one step to predict
    steps = starts[:, None] + torch.arange(horizon)[None, :]  # (N, H) rows t..t+H-1 (inputs)
    valid = steps + 1 < length  # (N, H) whether F_{t+k+1} exists
    rows = steps.clamp(max=length - 2)  # (N, H) padded with the last row where it does not
    network = PERSISTENCE if network is None else network
    if isinstance(network, Persistence):  # no state to warm up
        predicted, _ = network.rollout(seq.forces[starts], seq.position[rows], seq.inputs[rows], pb)
    else:
        pb_rows = pb.reshape(1, -1).expand(len(starts), -1)  # (N, 2)
        if warmup is None:
            warm = _warm_states_whole_trial(network, pb_rows[:1], seq, starts)
        elif warmup == 0:
            warm = network.initial_state(len(starts))
        else:
            history = (starts[:, None] - warmup + torch.arange(warmup)[None, :]).clamp(min=0)  # (N, W)
            _, warm = network(seq.forces[history], seq.position[history], seq.inputs[history], pb_rows)
        predicted, _ = network.rollout(seq.forces[starts], seq.position[rows], seq.inputs[rows], pb_rows,
                                       warm)  # (N, H, 72)
    target = seq.forces[rows + 1]  # (N, H, 72)
    errors = (predicted - target).pow(2).numpy().astype(np.float64)
    errors[~valid.numpy()] = np.nan
    return errors


def _warm_states_whole_trial(network: TTNPB, pb_row: torch.Tensor, seq: Sequences,
                             starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The LSTM state before each start (consecutive rows), teacher forced from the start of the trial:
    each (layers, N, units)."""
    first = int(starts[0])
    state = None
    if first > 0:  # rows 0..first-1 in one call, then one step at a time, keeping each start's state
        _, state = network(seq.forces[None, :first], seq.position[None, :first], seq.inputs[None, :first],
                           pb_row)
    if state is None:
        state = network.initial_state(1)
    hs, cs = [], []
    for t in starts.tolist():
        hs.append(state[0])
        cs.append(state[1])
        now = slice(t, t + 1)
        _, state = network(seq.forces[None, now], seq.position[None, now], seq.inputs[None, now], pb_row,
                           state)
    return torch.cat(hs, dim=1), torch.cat(cs, dim=1)


def rmse_over_horizon(squared: Sequence[np.ndarray], h: int) -> float:
    """RMSE over the first ``h`` steps of every start that has all ``h`` steps inside its trial."""
    pooled = []
    for errors in squared:  # (N, H, 72)
        part = errors[:, :h]
        complete = ~np.isnan(part).any(axis=(1, 2))
        pooled.append(part[complete].reshape(-1))
    values = np.concatenate(pooled)
    return float(math.sqrt(values.mean())) if values.size else math.nan


def prediction_table(models: dict[str, Predictor | None], sequences: Sequence[Sequences],
                     horizon: int = HORIZON, progress: bool = False,
                     warmup: int | None = None) -> dict[str, dict[str, float]]:
    """``{surface: {"<predictor>_1step", "<predictor>_<horizon>step", ...}}`` [sensor unit RMSE] for each
    named predictor: a trained model (its PB for a trial is its trained PB of that trial) or a baseline
    such as :data:`~ttnpb.model.baselines.PERSISTENCE` (None stands for it)."""
    per_surface: dict[str, dict[str, list[np.ndarray]]] = {}
    work = [(name, k) for name in models for k in range(len(sequences))]
    for name, k in tqdm(work, desc="evaluate", unit="trial", disable=not progress, dynamic_ncols=True):
        model, seq = models[name], sequences[k]
        if model is None or isinstance(model, Persistence):
            errors = rollout_squared_errors(model, torch.zeros(2), seq, horizon)
        else:
            errors = rollout_squared_errors(model.network, model.pbs[k], seq, horizon, warmup)
        per_surface.setdefault(seq.info.surface, {}).setdefault(name, []).append(errors)
    table: dict[str, dict[str, float]] = {}
    for surface in sorted(per_surface):
        row = {}
        for name in models:
            squared = per_surface[surface][name]
            row[f"{name}_1step"] = rmse_over_horizon(squared, 1)
            row[f"{name}_{horizon}step"] = rmse_over_horizon(squared, horizon)
        table[surface] = row
    return table


def format_prediction_table(table: dict[str, dict[str, float]], horizon: int = HORIZON) -> str:
    """The prediction-error table as aligned text (RMSE [sensor unit]; * marks the best 4-step)."""
    columns = [f"{p}_{h}step" for h in (1, horizon) for p in PREDICTORS]
    header = f"{'surface':<16}" + "".join(f"{c:>20}" for c in columns)
    lines = [header, "-" * len(header)]
    for surface, row in table.items():
        best = min(PREDICTORS, key=lambda p: row.get(f"{p}_{horizon}step", math.inf))
        cells = []
        for column in columns:
            mark = "*" if column == f"{best}_{horizon}step" else " "
            cells.append(f"{row.get(column, math.nan):>19.2f}{mark}")
        lines.append(f"{surface:<16}" + "".join(cells))
    return "\n".join(lines)





@torch.no_grad()
def summary_change_r2(model: TrainedModel, sequences: Sequence[Sequences]) -> dict[str, dict[str, float]]:
    """How well the model predicts what the controller changes: per surface, the R² (1 − SSE / SST,
    pooled over the surface's held-out steps) of the predicted one-step change of τ_roll, τ_pitch and
    F^ave_z (teacher forced, state warmed up from the start of the trial, the trial's PB).

    The P-controller moves these three with u; a model that predicts F well in MSE can still miss how u
    moves them (R² near 0), and then the MPC cannot use u for tasks 2 and 3.
    """
    pooled: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {}
    for k, seq in enumerate(sequences):
        predicted, _ = model.network(seq.forces[None, :-1], seq.position[None, :-1], seq.inputs[None, :-1],
                                     model.pbs[k : k + 1])  # (1, T-1, 72): F_{t+1} for t = 0..T-2
        first = seq.n_train - 1
        now = controlled_summary(seq.forces[first:-1])  # (N, 3)
        true_change = controlled_summary(seq.forces[first + 1 :]) - now
        predicted_change = controlled_summary(predicted[0, first:]) - now
        pooled.setdefault(seq.info.surface, []).append((true_change, predicted_change))
    table = {}
    for surface, parts in pooled.items():
        true_change, predicted_change = (torch.cat(p) for p in zip(*parts, strict=True))
        sse = (true_change - predicted_change).pow(2).sum(0)
        sst = (true_change - true_change.mean(0)).pow(2).sum(0).clamp_min(1e-12)
        table[surface] = {name: float(v) for name, v in zip(SUMMARY_NAMES, 1.0 - sse / sst, strict=True)}
    return dict(sorted(table.items()))


# --------------------------------------------------------------------------------------------------
# Over training seeds
# --------------------------------------------------------------------------------------------------

SeedPairs = dict[int, tuple[TrainedModel, TrainedModel]]  # seed -> (TTNPB, no-PB network)


def seed_comparison(pairs: SeedPairs, sequences: Sequence[Sequences], horizon: int = HORIZON,
                    progress: bool = False) -> dict[str, Any]:
    """The prediction table of every seed's (TTNPB, no-PB) pair and its summary over the seeds.

    Returns ``{"seeds": [...], "horizon": horizon, "per_seed": {seed: table},
    "mean": {surface: {column: value}}, "std": {...} (over seeds, ddof 0), "ttnpb_wins": {surface: seeds
    where TTNPB's <horizon>-step error is below the no-PB network's}, "beats_baselines": {surface: bool,
    on the means}}``; the columns are those of :func:`prediction_table` [sensor unit RMSE]. Persistence
    has no seed: it is measured once.
    """
    if not pairs:
        raise EvaluationError("a comparison over seeds needs at least one seed's pair of models")
    seeds = sorted(pairs)
    persistence = prediction_table({PERSISTENCE.name: PERSISTENCE}, sequences, horizon)
    per_seed = {}
    for seed in seeds:
        ttnpb, no_pb = pairs[seed]
        table = prediction_table({"ttnpb": ttnpb, "no_pb": no_pb}, sequences, horizon, progress=progress)
        per_seed[seed] = {s: {**row, **persistence[s]} for s, row in table.items()}
    surfaces = list(persistence)
    columns = list(per_seed[seeds[0]][surfaces[0]])
    mean = {s: {c: float(np.mean([per_seed[k][s][c] for k in seeds])) for c in columns} for s in surfaces}
    std = {s: {c: float(np.std([per_seed[k][s][c] for k in seeds])) for c in columns} for s in surfaces}
    key = f"{{}}_{horizon}step"
    wins = {s: sum(per_seed[k][s][key.format("ttnpb")] < per_seed[k][s][key.format("no_pb")] for k in seeds)
            for s in surfaces}
    beats = {s: bool(mean[s][key.format("ttnpb")] < min(mean[s][key.format("no_pb")],
                                                        mean[s][key.format("persistence")]))
             for s in surfaces}
    return {"seeds": seeds, "horizon": horizon, "per_seed": {str(k): v for k, v in per_seed.items()},
            "mean": mean, "std": std, "ttnpb_wins": wins, "beats_baselines": beats}


def format_seed_table(comparison: dict[str, Any], horizon: int = HORIZON) -> str:
    """The over-seeds table as aligned text: mean ± std of each predictor's <horizon>-step error."""
    n = len(comparison["seeds"])
    header = (f"{'surface':<16}" + "".join(f"{p + f'_{horizon}step':>24}" for p in PREDICTORS)
              + f"{'TTNPB better':>14}")
    lines = [header, "-" * len(header)]
    for surface, row in comparison["mean"].items():
        spread = comparison["std"][surface]
        cells = [f"{row[f'{p}_{horizon}step']:>15.2f} ± {spread[f'{p}_{horizon}step']:<6.2f}"
                 for p in PREDICTORS]
        lines.append(f"{surface:<16}" + "".join(cells)
                     + f"{comparison['ttnpb_wins'][surface]:>8d} of {n}")
    return "\n".join(lines)


# fields of TrainConfig that do not change what a training gives (how it is run)
_HOW_TO_RUN = ("num_threads", "checkpoint_interval")


def _what_trains(config: TrainConfig | dict[str, Any]) -> dict[str, Any]:
    """The config's fields that decide the trained model (all but how it is run)."""
    fields = to_dict(config) if isinstance(config, TrainConfig) else dict(config)
    return {k: v for k, v in fields.items() if k not in _HOW_TO_RUN}


def _reusable(path: Path, config: TrainConfig, trial_names: list[str], digest: str) -> bool:
    """Whether the model file at ``path`` is a finished training with ``config`` on these trials, whose
    steps have the SHA-256 ``digest`` (:func:`~ttnpb.model.training.data_digest`; a file written before it
    was kept has none), and a file written while training still ran has neither stopped early nor run
    every epoch."""
    try:
        model = load_model(path)
    except ModelFileError:
        return False
    metadata = model.metadata
    finished = bool(metadata.get("stopped_early")) or metadata.get("epochs_run", 0) >= config.epochs
    same = (_what_trains(model.config) == _what_trains(config)
            and [t.name for t in model.trials] == trial_names
            and metadata.get("data_digest", digest) == digest)
    return finished and same


def seed_pairs(model: TrainedModel, dataset_path: str | Path, folder: str | Path, seeds: Sequence[int], *,
               workers: int = 1, progress: bool = True, executor: Executor | None = None) -> SeedPairs:
    """For each seed, the TTNPB and the no-PB network trained with ``model``'s config and that seed on the
    dataset, in ``folder`` (``ttnpb_seed<s>.pt``, ``no_pb_seed<s>.pt``). A model file already there from
    the same config and trials is reused, an interrupted training resumes, anything else is trained
    afresh; ``workers`` >= 2 trains that many at once, or ``executor`` runs the trainings
    (:func:`~ttnpb.model.training.train_models`)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    trial_names = [t.name for t in model.trials]
    configs = seed_pair_configs(model.config, seeds)
    # what the trainings read of the dataset (every seed's config splits and features it alike)
    digest = data_digest(prepare_trials(read_dataset(dataset_path), model.config.validation_fraction,
                                        position_features=model.config.network.position_features))
    jobs = {}
    for name, config in configs.items():
        path = folder / f"{name}.pt"
        if _reusable(path, config, trial_names, digest):
            continue
        checkpoint = resume_path(path)
        if checkpoint.is_file():
            try:
                state = read_torch_file(checkpoint, "training checkpoint")
                stale = (_what_trains(state.get("config") or {}) != _what_trains(config)
                         or state.get("data_digest", digest) != digest)
            except ModelFileError:
                stale = True
            if stale:
                checkpoint.unlink()
        jobs[name] = (path, config)
    if jobs:
        train_models(dataset_path, jobs, workers=workers, resume=True, progress=progress, executor=executor)
    models = {name: load_model(folder / f"{name}.pt") for name in configs}
    return {int(seed): (models[f"ttnpb_seed{seed}"], models[f"no_pb_seed{seed}"]) for seed in seeds}


# --------------------------------------------------------------------------------------------------
# The PB map
# --------------------------------------------------------------------------------------------------


def pca(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA of (K, D) points: (mean (D,), components (D, D) rows by decreasing variance, explained variance
    ratio (D,)), by scikit-learn's exact (full SVD) PCA.

    Sign rule, stated here rather than left to the library: each component's largest-magnitude entry is
    positive. With fewer points than dimensions, the missing axes complete the basis with zero variance.
    When all points are equal no direction is preferred: the components are the coordinate axes, last
    first, and each explains the same share.
    """
    points = np.asarray(points, dtype=np.float64)
    n_dims = points.shape[1]
    mean = points.mean(axis=0)
    if not np.any(points != mean):
        return mean, np.eye(n_dims)[::-1].copy(), np.full(n_dims, 1.0 / n_dims)
    fitted = PCA(n_components=min(len(points), n_dims), svd_solver="full").fit(points)
    components = fitted.components_  # (n, D) rows by decreasing variance
    variance = np.zeros(n_dims)
    variance[: len(components)] = fitted.explained_variance_  # (D,) ddof = 1
    if len(components) < n_dims:
        components = np.vstack([components, scipy.linalg.null_space(components).T])  # (D, D)
    signs = np.sign(components[np.arange(n_dims), np.abs(components).argmax(axis=1)])
    components = components * np.where(signs == 0, 1.0, signs)[:, None]
    return fitted.mean_, components, np.clip(variance / variance.sum(), 0.0, 1.0)


def pb_pca(model: TrainedModel) -> tuple[np.ndarray, np.ndarray]:
    """The PCA plane of the trained PBs: (mean (2,), components (2, 2)); a PB p maps to
    ``(p - mean) @ components.T`` (see :func:`project_pbs`), so online PB trajectories and fitted PBs can
    be drawn over the trained PB map. The axes' signs follow :func:`orient_pb_axes`."""
    mean, components, _ = pca(model.pbs_numpy())
    return mean, orient_pb_axes(model, mean, components)


def orient_pb_axes(model: TrainedModel, mean: np.ndarray, components: np.ndarray) -> np.ndarray:
    """The PB map's sign rule: PC1 points from low to high friction and PC2 from rigid to soft.

    An axis is flipped when the Spearman correlation between the trained surfaces' mean coordinates on it
    and the surfaces' friction (PC1) or softness (PC2, the effective contact time constant) is negative.
    Where the properties are unknown (a surface that is not a simulator preset) or the correlation is 0 or
    undefined, the axis keeps :func:`pca`'s rule (its largest-magnitude entry positive). Flipping a sign
    changes no distance and no magnitude of a correlation, only which way the figures read.
    """
    components = np.array(components, dtype=np.float64)  # (2, 2), a copy
    properties = surface_properties(model.surfaces)
    if properties is None or len(model.surfaces) < 2:
        return components
    centres = surface_positions(model, mean, components)
    names = model.surfaces
    for axis, name in ((0, "friction"), (1, "softness")):
        if axis >= len(components):
            break
        rho = spearman([centres[s][axis] for s in names], [properties[s][name] for s in names])
        if math.isfinite(rho) and rho < 0:
            components[axis] = -components[axis]
    return components


def surface_positions(model: TrainedModel, mean: np.ndarray | None = None,
                      components: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Each trained surface's position on the PB map: the mean PC coordinates (2,) of its trials' PBs, in
    the plane of :func:`pb_pca` unless ``mean`` and ``components`` are given."""
    if mean is None or components is None:
        mean, components = pb_pca(model)
    projected = project_pbs(model.pbs_numpy(), mean, components)  # (K, 2)
    surfaces = [t.surface for t in model.trials]
    return {s: projected[[i for i, t in enumerate(surfaces) if t == s]].mean(0) for s in model.surfaces}


def project_pbs(points: np.ndarray, mean: np.ndarray, components: np.ndarray) -> np.ndarray:
    """(..., 2) PBs -> (..., 2) coordinates (PC1, PC2) in the plane of :func:`pb_pca`."""
    return (np.asarray(points, dtype=np.float64) - mean) @ components.T


def nearest_same_label_fraction(points: np.ndarray, labels: Sequence[str]) -> float:
    """Fraction of points whose nearest other point (Euclidean) has the same label."""
    points = np.asarray(points, dtype=np.float64)
    distance = np.linalg.norm(points[:, None] - points[None, :], axis=-1)  # (K, K)
    np.fill_diagonal(distance, np.inf)
    nearest = distance.argmin(axis=1)
    return float(np.mean([labels[i] == labels[j] for i, j in enumerate(nearest)]))


def silhouette_score(points: np.ndarray, labels: Sequence[str]) -> float:
    """Mean silhouette (b - a) / max(a, b) of the points grouped by label (Euclidean), by scikit-learn; a
    singleton scores 0.

    a: mean distance to the other points of the same label; b: the smallest mean distance to the points
    of another label. Needs at least two labels; when every point has its own label, every point is a
    singleton and the score is 0.
    """
    points = np.asarray(points, dtype=np.float64)
    labels = np.asarray(labels)
    n_groups = len(set(labels.tolist()))
    if n_groups < 2:
        raise ValueError("the silhouette score needs at least two groups")
    if n_groups == len(labels):
        return 0.0
    return float(sklearn.metrics.silhouette_score(points, labels, metric="euclidean"))


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman rank correlation (average ranks for ties), by scipy; NaN when either side is constant."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if len(x) < 2 or np.all(x == x[0]) or np.all(y == y[0]):
        return math.nan
    return float(scipy.stats.spearmanr(x, y).statistic)


def surface_properties(surfaces: Sequence[str]) -> dict[str, dict[str, float]] | None:
    """Friction and softness of the simulator's preset surfaces, or None if any is not a preset (or the
    simulator is not installed). Softness: the stack's effective contact time constant [s] (MuJoCo
    solref; the contact stiffness goes as its inverse square, so larger is softer)."""
    try:
        from ttnpb.sim.materials import PRESETS
    except ImportError:
        return None
    if not all(s in PRESETS for s in surfaces):
        return None
    return {s: {"friction": float(PRESETS[s].friction), "softness": float(PRESETS[s].effective_timeconst)}
            for s in surfaces}


def pb_map_metrics(model: TrainedModel) -> dict[str, Any]:
    """The PB map's figures (see the module docstring) and every trial's PCA coordinates."""
    pbs = model.pbs_numpy()  # (K, 2)
    surfaces = [t.surface for t in model.trials]
    mean, components, explained = pca(pbs)
    components = orient_pb_axes(model, mean, components)
    projected = project_pbs(pbs, mean, components)  # (K, 2)
    centres = surface_positions(model, mean, components)
    result: dict[str, Any] = {
        "nn_same_surface": nearest_same_label_fraction(pbs, surfaces),
        "silhouette": silhouette_score(pbs, surfaces) if len(model.surfaces) > 1 else math.nan,
        "pc1_order": sorted(model.surfaces, key=lambda s: centres[s][0]),
        "pc2_order": sorted(model.surfaces, key=lambda s: centres[s][1]),
        "explained_variance": explained.tolist(),
        "mean": mean.tolist(),
        "components": components.tolist(),
        "points": [{"trial": t.name, "surface": t.surface, "sigma": list(t.sigma),
                    "pb": pbs[i].tolist(), "pc": projected[i].tolist()} for i, t in enumerate(model.trials)],
    }
    properties = surface_properties(model.surfaces)
    if properties is not None and len(model.surfaces) >= 3:
        names = model.surfaces
        result["pc1_friction_spearman"] = spearman([centres[s][0] for s in names],
                                                   [properties[s]["friction"] for s in names])
        result["pc2_softness_spearman"] = spearman([centres[s][1] for s in names],
                                                   [properties[s]["softness"] for s in names])
        result["surface_properties"] = properties
    return result


def plot_pb_map(model: TrainedModel, path: str | Path, metrics: dict[str, Any] | None = None) -> Path:
    """The trained PBs in their PCA plane, coloured by surface, marked by σ (the paper's figure)."""
    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()

    metrics = metrics or pb_map_metrics(model)
    points = metrics["points"]
    sigmas = sorted({tuple(p["sigma"]) for p in points}, reverse=True)
    markers = ["o", "^", "s", "D", "v", "P"]
    colours = plt.get_cmap("tab10")
    figure, axes = plt.subplots(figsize=(6.4, 5.2), constrained_layout=True)
    for index, surface in enumerate(model.surfaces):
        for point in (p for p in points if p["surface"] == surface):
            marker = markers[sigmas.index(tuple(point["sigma"])) % len(markers)]
            axes.scatter(*point["pc"], color=colours(index % 10), marker=marker, s=70, edgecolor="black",
                         linewidth=0.5, zorder=3)
            axes.annotate(f"{surface} σ=({point['sigma'][0]:g},{point['sigma'][1]:g})", point["pc"],
                          textcoords="offset points", xytext=(5, 4), fontsize=7)
    handles = [plt.Line2D([], [], color=colours(i % 10), marker="o", linestyle="", label=s)
               for i, s in enumerate(model.surfaces)]
    handles += [plt.Line2D([], [], color="grey", marker=markers[i % len(markers)], linestyle="",
                           label=f"σ = ({s[0]:g}, {s[1]:g})") for i, s in enumerate(sigmas)]
    axes.legend(handles=handles, fontsize=8, loc="best")
    explained = metrics["explained_variance"]
    axes.set_xlabel(f"PC1 ({100 * explained[0]:.0f}% of variance)")
    axes.set_ylabel(f"PC2 ({100 * explained[1]:.0f}% of variance)" if len(explained) > 1 else "PC2")
    axes.set_title(f"Trained PBs: nearest other trial same surface {metrics['nn_same_surface']:.2f}, "
                   f"silhouette {metrics['silhouette']:.2f}", fontsize=9)
    axes.grid(alpha=0.3)
    axes.set_aspect("equal", adjustable="datalim")  # distances in the plane are distances between PBs
    return save_figure(figure, path)


# --------------------------------------------------------------------------------------------------
# The whole evaluation
# --------------------------------------------------------------------------------------------------


def _match_trials(model: TrainedModel, trials: Sequence[Trial], where: str) -> list[Trial]:
    """The dataset's trials in the model's order; the same names and lengths the model was trained on."""
    by_name = {t.name: t for t in trials}
    missing = [t.name for t in model.trials if t.name not in by_name]
    if missing:
        raise EvaluationError(f"{where}: the model was trained on trials {missing} that the dataset lacks")
    matched = [by_name[t.name] for t in model.trials]
    lengths = model.metadata.get("trial_lengths")
    if lengths is not None:
        for trial, length in zip(matched, lengths, strict=True):
            if len(trial) != length:
                raise EvaluationError(f"{where}: trial {trial.name} has {len(trial)} steps, the model was "
                                      f"trained on {length}: not the dataset the model was trained on")
    return matched


def no_pb_baseline(model: TrainedModel, trials: Sequence[Trial], path: str | Path,
                   progress: bool = True) -> TrainedModel:
    """The no-PB baseline for ``model``: its training config with ``use_pb=False``, trained on the same
    trials, cached at ``path`` (a finished run there is reused; an unfinished one resumes)."""
    config: TrainConfig = no_pb_config(model.config)
    try:
        return train_on_trials(trials, path, config, resume=True, progress=progress,
                               dataset_label=str(model.metadata.get("dataset", "")))
    except ModelFileError:  # a checkpoint from another config or dataset: train afresh
        resume_path(path).unlink(missing_ok=True)
        return train_on_trials(trials, path, config, resume=False, progress=progress,
                               dataset_label=str(model.metadata.get("dataset", "")))


def check_horizons(horizon: Any, short_history: Any, sequences: Sequence[Sequences]) -> None:
    """Raise EvaluationError unless ``horizon`` is a positive integer no longer than the longest held-out
    part of ``sequences`` (beyond it no rollout is complete and the table is all NaN) and
    ``short_history`` is None or an integer from 0 to the longest trial's length (a longer history
    would only reach before the trial's start, at the cost of time and memory)."""
    if not is_integer(horizon) or horizon < 1:
        raise EvaluationError(f"horizon = {horizon!r}: expected a positive integer")
    longest = max(len(seq) - seq.n_train for seq in sequences)
    if horizon > longest:
        raise EvaluationError(f"horizon = {horizon}: longer than the longest held-out part of a trial "
                              f"({longest} steps), so no rollout of it would be complete")
    if short_history is not None and (not is_integer(short_history) or short_history < 0):
        raise EvaluationError(f"short_history = {short_history!r}: expected an integer >= 0 steps")
    longest_trial = max(len(seq) for seq in sequences)
    if short_history is not None and short_history > longest_trial:  # a history before every trial's start
        raise EvaluationError(f"short_history = {short_history}: longer than the longest trial "
                              f"({longest_trial} steps); expected <= {longest_trial}")


def check_evaluation_inputs(model: TrainedModel, trials: Sequence[Trial], no_pb_model: TrainedModel | None,
                            horizon: Any, short_history: Any) -> tuple[list[Trial], list[Sequences]]:
    """Raise :class:`EvaluationError` for what the evaluation cannot use: a model without PB, a dataset
    without the model's trials, a horizon or history that does not fit (:func:`check_horizons`), a no-PB
    baseline that has PBs, other trials or another network (None: trained later, nothing to check).
    Returns the model's trials (matched by name) and their sequences. Called before anything is
    created or trained, so that a refused evaluation leaves nothing behind."""
    if not model.uses_pb:
        raise EvaluationError("the model to evaluate has no PB (it is a no-PB baseline)")
    matched = _match_trials(model, trials, "dataset")
    sequences = prepare_trials(matched, model.config.validation_fraction,
                               position_features=model.network.config.position_features)
    check_horizons(horizon, short_history, sequences)
    if no_pb_model is not None:
        if no_pb_model.uses_pb:
            raise EvaluationError("the no-PB baseline model was trained with PBs (use_pb is true)")
        if [t.name for t in no_pb_model.trials] != [t.name for t in model.trials]:
            raise EvaluationError("the no-PB baseline was trained on other trials than the model")
        if (mismatch := baseline_mismatch(model.network.config, no_pb_model.network.config)) is not None:
            raise EvaluationError(mismatch)
    return matched, sequences


def evaluate_trials(model: TrainedModel, trials: Sequence[Trial], out_dir: str | Path,
                    no_pb_model: TrainedModel | None = None, horizon: int = HORIZON,
                    progress: bool = True, short_history: int | None = SHORT_HISTORY,
                    other_seeds: SeedPairs | None = None) -> dict[str, Any]:
    """:func:`evaluate` on in-memory trials (in any order; matched to the model's by name).

    ``other_seeds``: (TTNPB, no-PB) pairs of other training seeds (:func:`seed_pairs`); with them the
    result also holds ``prediction_seeds`` (:func:`seed_comparison` over these and the model's own pair).
    """
    out_dir = Path(out_dir)
    matched, sequences = check_evaluation_inputs(model, trials, no_pb_model, horizon, short_history)
    out_dir.mkdir(parents=True, exist_ok=True)
    if no_pb_model is None:
        no_pb_model = no_pb_baseline(model, matched, out_dir / "no_pb_model.pt", progress=progress)
    predictors = {"ttnpb": model, "no_pb": no_pb_model, PERSISTENCE.name: PERSISTENCE}
    with torch_threads(model.config.num_threads):
        table = prediction_table(predictors, sequences, horizon, progress=progress)
        short = (prediction_table(predictors, sequences, horizon, progress=progress, warmup=short_history)
                 if short_history is not None else None)
        summary_r2 = {"ttnpb": summary_change_r2(model, sequences),
                      "no_pb": summary_change_r2(no_pb_model, sequences)}

    def beats(table: dict[str, dict[str, float]]) -> dict[str, bool]:
        return {s: bool(row[f"ttnpb_{horizon}step"] < min(row[f"no_pb_{horizon}step"],
                                                          row[f"persistence_{horizon}step"]))
                for s, row in table.items()}

    pb_map = pb_map_metrics(model)
    plot_pb_map(model, out_dir / "pb_map.png", pb_map)
    result: dict[str, Any] = {
        "prediction": table,
        "prediction_beats_baselines": beats(table),
        "pb_map": pb_map,
        "horizon": horizon,
        "units": "RMSE over the 72 force features and the predicted steps [sensor unit]",
        "summary_change_r2": summary_r2,
        "validation_fraction": model.config.validation_fraction,
        "no_pb_validation_loss": no_pb_model.metadata.get("validation_loss"),
        "ttnpb_validation_loss": model.metadata.get("validation_loss"),
    }
    if short is not None:
        result.update(short_history=short_history, prediction_short_history=short,
                      prediction_short_history_beats_baselines=beats(short))
    if other_seeds:
        pairs = {**other_seeds, int(model.config.seed): (model, no_pb_model)}
        for seed, (ttnpb, no_pb) in pairs.items():
            if [t.name for t in ttnpb.trials] != [t.name for t in model.trials] or not ttnpb.uses_pb \
                    or no_pb.uses_pb or [t.name for t in no_pb.trials] != [t.name for t in model.trials]:
                raise EvaluationError(f"seed {seed}: the pair must be a TTNPB and a no-PB network trained on "
                                      "the model's trials")
        with torch_threads(model.config.num_threads):
            result["prediction_seeds"] = seed_comparison(pairs, sequences, horizon, progress=progress)
    (out_dir / "evaluation.json").write_text(json.dumps(result, indent=2, allow_nan=True))
    return result


def evaluate(model_path: str | Path, dataset_path: str | Path, out_dir: str | Path,
             no_pb_model_path: str | Path | None = None, horizon: int = HORIZON,
             progress: bool = True, short_history: int | None = SHORT_HISTORY, seeds: int = 1,
             seed_folder: str | Path | None = None, workers: int = 1,
             executor: Executor | None = None) -> dict[str, Any]:
    """Measure a trained model on the held-out parts of its dataset and draw its PB map.

    Returns ``{"prediction": {surface: {"ttnpb_1step", "ttnpb_4step", "no_pb_1step", "no_pb_4step",
    "persistence_1step", "persistence_4step"}}, "prediction_beats_baselines": {surface: bool},
    "pb_map": {"nn_same_surface", "silhouette", "pc1_order", "pc2_order", "explained_variance", "mean",
    "components", "points", ["pc1_friction_spearman", "pc2_softness_spearman"]}, ...}`` and writes
    ``pb_map.png`` and ``evaluation.json`` into ``out_dir``. The no-PB baseline is read from
    ``no_pb_model_path`` or else trained with the model's config (cached as ``out_dir/no_pb_model.pt``).
    ``prediction`` warms the LSTM state up over the whole preceding trial (as in a long control run);
    ``prediction_short_history`` (same keys) over only the last ``short_history`` steps before each
    start, from a zero state (as right after a change of surface; None: skip it).

    ``seeds`` > 1 also compares the two networks over that many training seeds (the model's seed and the
    next ``seeds - 1``): the other seeds' pairs are trained with the model's config into ``seed_folder``
    (default ``out_dir/seeds``; reused when already there), ``workers`` at once (or on ``executor``), and
    the result holds
    ``prediction_seeds`` (:func:`seed_comparison`).
    """
    if seeds < 1:
        raise EvaluationError(f"seeds = {seeds!r}: expected a positive number of training seeds")
    model = load_model(model_path)
    no_pb_model = load_model(no_pb_model_path) if no_pb_model_path is not None else None
    trials = read_dataset(dataset_path)
    check_evaluation_inputs(model, trials, no_pb_model, horizon, short_history)  # before seeds train
    other = None
    if seeds > 1:
        first = int(model.config.seed)
        other = seed_pairs(model, dataset_path, seed_folder or Path(out_dir) / "seeds",
                           range(first + 1, first + seeds), workers=workers, progress=progress,
                           executor=executor)
    return evaluate_trials(model, trials, out_dir, no_pb_model=no_pb_model, horizon=horizon,
                           progress=progress, short_history=short_history, other_seeds=other)
