"""Where the PB matters: two analyses of a trained TTNPB against the same network without PB.

*Cold start* (:func:`cold_start`): right after the pad lands on a surface the LSTM has seen little of it.
For each trained surface and each number of warm-up steps W, the h-step prediction error from every
held-out start when the LSTM state is warmed up over only the last W steps before the start, from a zero
state (W = 0: no history at all). TTNPB uses the surface's trained PB (the mean of its trials' PBs), so
it knows the surface before any step; the no-PB network can learn it only from the history. The gap
between the two curves at small W is what the PB is worth at a cold start.

*Unseen surface* (:func:`unseen_surface`): a trial on a surface the model was never trained on. Its first
part is fed to the online PB estimator (:class:`ttnpb.model.recognition.PBEstimator`, weights frozen, as in
recognition); on its second part the h-step error is measured with TTNPB given the PB fitted online,
p = 0, the trained PB of the surface nearest the fitted one, and against persistence
(F_{t+k} = F_t). The LSTM state is warmed up over every step before each start in all three.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ttnpb.data.trial import Trial
from ttnpb.errors import TTNPBError
from ttnpb.experiments.evaluation import HORIZON, rmse_over_horizon, rollout_squared_errors
from ttnpb.model.checkpoint import TrainedModel
from ttnpb.model.features import baseline_mismatch, trial_position_features
from ttnpb.model.recognition import PBEstimator, RecognitionConfig
from ttnpb.model.training import prepare_trials, torch_threads

WARMUPS = (0, 1, 2, 5, 10, 30)  # [steps] of history before each start in the cold-start analysis
UNSEEN_PREDICTORS = ("online_pb", "zero_pb", "nearest_pb", "persistence")
UNSEEN_LABELS = {"online_pb": "TTNPB, PB fitted online", "zero_pb": "TTNPB, p = 0",
                 "nearest_pb": "TTNPB, nearest trained PB", "persistence": "persistence"}


class PBValueError(TTNPBError, ValueError):
    """The models or trials do not fit the analysis (a no-PB model where TTNPB is needed, short trials)."""


def _check_pair(model: TrainedModel, no_pb_model: TrainedModel | None) -> None:
    if not model.uses_pb:
        raise PBValueError("the model to analyse has no PB (it is a no-PB baseline)")
    if no_pb_model is not None and no_pb_model.uses_pb:
        raise PBValueError("the no-PB baseline model was trained with PBs (use_pb is true)")
    if no_pb_model is not None and (
            mismatch := baseline_mismatch(model.network.config, no_pb_model.network.config)) is not None:
        raise PBValueError(mismatch)


@torch.no_grad()
def cold_start(model: TrainedModel, no_pb_model: TrainedModel, trials: Sequence[Trial],
               warmups: Sequence[int] = WARMUPS, horizon: int = HORIZON) -> dict[str, Any]:
    """The h-step error against the number of warm-up steps, per surface of ``trials`` (trained ones).

    Returns ``{"warmups": [...], "horizon": h, "surfaces": {surface: {"ttnpb": [RMSE per warm-up],
    "no_pb": [...]}}}`` [sensor unit RMSE], on the held-out part of each trial (the model's split).
    """
    _check_pair(model, no_pb_model)
    if not warmups or any(int(w) < 0 for w in warmups):
        raise PBValueError(f"warmups = {list(warmups)!r}: expected a non-empty list of steps >= 0")
    trained = set(model.surfaces)
    usable = [t for t in trials if t.surface in trained]
    if not usable:
        raise PBValueError(f"no trial of a trained surface ({', '.join(sorted(trained))}) to analyse")
    sequences = prepare_trials(usable, model.config.validation_fraction,
                               position_features=model.network.config.position_features)
    no_pb_pb = torch.zeros(2)
    surfaces: dict[str, dict[str, list[float]]] = {}
    with torch_threads(model.config.num_threads):
        for surface in sorted({s.info.surface for s in sequences}):
            own = [s for s in sequences if s.info.surface == surface]
            pb = torch.as_tensor(model.pb_for_surface(surface), dtype=torch.float32)  # (2,)
            rows: dict[str, list[float]] = {"ttnpb": [], "no_pb": []}
            predictors = (("ttnpb", model.network, pb), ("no_pb", no_pb_model.network, no_pb_pb))
            for warmup in warmups:
                for name, network, p in predictors:
                    errors = [rollout_squared_errors(network, p, seq, horizon, int(warmup)) for seq in own]
                    rows[name].append(rmse_over_horizon(errors, horizon))
            surfaces[surface] = rows
    return {"warmups": [int(w) for w in warmups], "horizon": horizon, "surfaces": surfaces}


def fit_pb_online(model: TrainedModel, trial: Trial, steps: int,
                  config: RecognitionConfig | None = None) -> np.ndarray:
    """(2,) the PB the online estimator holds after the first ``steps`` steps of ``trial`` (from p0)."""
    estimator = PBEstimator(model.network, config)
    forces = trial.flat_forces  # (T, 72)
    positions = trial_position_features(model.network.config, trial)  # (T, N_x) x_t
    for t in range(min(steps, len(trial))):
        estimator.observe(forces[t], positions[t], trial.inputs[t])
    return estimator.pb


@torch.no_grad()
def _unseen_squared(model: TrainedModel, seq: Any, pbs: dict[str, np.ndarray | None],
                    horizon: int) -> dict[str, np.ndarray]:
    """Squared errors (N, horizon, 72) of each predictor (a PB for TTNPB, None for persistence)."""
    out = {}
    for name, pb in pbs.items():
        network = None if pb is None else model.network
        p = torch.zeros(2) if pb is None else torch.as_tensor(pb, dtype=torch.float32)
        out[name] = rollout_squared_errors(network, p, seq, horizon)
    return out


def unseen_surface(model: TrainedModel, trials: Sequence[Trial], fit_fraction: float = 0.5,
                   horizon: int = HORIZON, config: RecognitionConfig | None = None) -> dict[str, Any]:
    """The four predictors on trials of surfaces the model was not trained on (see the module docstring).

    The first ``fit_fraction`` of each trial fits the PB online; the rest is where the errors are measured.
    Returns ``{"horizon": h, "fit_fraction": f, "surfaces": {surface: {"online_pb": RMSE, "zero_pb",
    "nearest_pb", "persistence", "fitted_pbs": [[p1, p2] per trial], "nearest": the trained surface
    nearest the fitted PB in most trials}}}``; a surface's RMSE pools the measured steps of all its trials.
    """
    from collections import Counter

    from ttnpb.experiments.recognition import nearest_surface

    _check_pair(model, None)
    if not 0.0 < fit_fraction < 1.0:
        raise PBValueError(f"fit_fraction = {fit_fraction!r}: expected a number in (0, 1)")
    if not trials:
        raise PBValueError("no trial of an unseen surface to analyse")
    trained = set(model.surfaces)
    seen = sorted({t.surface for t in trials if t.surface in trained})
    if seen:
        raise PBValueError(f"trials of trained surfaces ({', '.join(seen)}) are not unseen; the model was "
                           f"trained on {', '.join(model.surfaces)}")
    squared: dict[str, dict[str, list[np.ndarray]]] = {}
    fitted: dict[str, list[list[float]]] = {}
    nearest: dict[str, list[str]] = {}
    with torch_threads(model.config.num_threads):
        for trial in trials:
            # rows [0, n_train) fit, the rest measured
            seq = prepare_trials([trial], 1.0 - fit_fraction,
                                 position_features=model.network.config.position_features)[0]
            pb = fit_pb_online(model, trial, seq.n_train, config)
            near = nearest_surface(model, pb)
            errors = _unseen_squared(model, seq, {"online_pb": pb, "zero_pb": np.zeros(2),
                                                  "nearest_pb": model.pb_for_surface(near),
                                                  "persistence": None}, horizon)
            for name, values in errors.items():
                squared.setdefault(trial.surface, {}).setdefault(name, []).append(values)
            fitted.setdefault(trial.surface, []).append([float(v) for v in pb])
            nearest.setdefault(trial.surface, []).append(near)
    surfaces = {surface: {**{name: rmse_over_horizon(values, horizon) for name, values in rows.items()},
                          "fitted_pbs": fitted[surface],
                          "nearest": Counter(nearest[surface]).most_common(1)[0][0]}
                for surface, rows in squared.items()}
    return {"horizon": horizon, "fit_fraction": fit_fraction, "surfaces": surfaces}


def plot_cold_start(results: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """One panel per surface: h-step error against warm-up steps, TTNPB and no-PB; ``results`` holds one
    :func:`cold_start` result per replica (thin lines), their mean is drawn thick."""
    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()
    first = results[0]
    surfaces = list(first["surfaces"])
    fig, axes = plt.subplots(1, len(surfaces), figsize=(2.8 * len(surfaces), 2.6), squeeze=False)
    x = np.arange(len(first["warmups"]))
    for ax, surface in zip(axes[0], surfaces, strict=True):
        for name, label, colour in (("ttnpb", "TTNPB (trained PB)", "tab:blue"),
                                    ("no_pb", "no PB", "tab:orange")):
            curves = np.array([r["surfaces"][surface][name] for r in results if surface in r["surfaces"]],
                              dtype=float)  # (replicas, warm-ups)
            if len(curves) > 1:
                for curve in curves:
                    ax.plot(x, curve, "-", color=colour, alpha=0.35, linewidth=0.8)
            ax.plot(x, np.nanmean(curves, axis=0), "o-", color=colour, label=label, markersize=4)
        ax.set_xticks(x, [str(w) for w in first["warmups"]])
        ax.set_title(surface, fontsize=9)
        ax.set_xlabel("warm-up steps", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0][0].set_ylabel(f"{first['horizon']}-step RMSE [sensor unit]", fontsize=8)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def plot_unseen(results: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Grouped bars per unseen surface: the four predictors' h-step error, mean over the replicas'
    :func:`unseen_surface` results (bars) and each replica (points)."""
    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()
    first = results[0]
    surfaces = list(first["surfaces"])
    fig, ax = plt.subplots(figsize=(1.8 + 2.2 * len(surfaces), 2.8))
    width = 0.8 / len(UNSEEN_PREDICTORS)
    for i, name in enumerate(UNSEEN_PREDICTORS):
        x = np.arange(len(surfaces)) + (i - (len(UNSEEN_PREDICTORS) - 1) / 2) * width
        values = np.array([[r["surfaces"][s][name] if s in r["surfaces"] else np.nan for s in surfaces]
                           for r in results], dtype=float)  # (replicas, surfaces)
        ax.bar(x, np.nanmean(values, axis=0), width, label=UNSEEN_LABELS[name])
        if len(results) > 1:
            for row in values:
                ax.plot(x, row, "o", color="k", markersize=2.5)
    nearest = [", ".join(sorted({str(r["surfaces"][s]["nearest"]) for r in results if s in r["surfaces"]}))
               for s in surfaces]
    labels = [f"{s}\n(nearest: {n})" for s, n in zip(surfaces, nearest, strict=True)]
    ax.set_xticks(np.arange(len(surfaces)), labels, fontsize=8)
    ax.set_ylabel(f"{first['horizon']}-step RMSE [sensor unit]", fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def run_pb_value(model_path: str | Path, no_pb_model_path: str | Path, dataset_path: str | Path,
                 unseen_dataset_path: str | Path | None, out_dir: str | Path,
                 warmups: Sequence[int] = WARMUPS, horizon: int = HORIZON,
                 fit_fraction: float = 0.5) -> dict[str, Any]:
    """Both analyses from files: the trained surfaces' trials of ``dataset_path`` and the unseen ones of
    ``unseen_dataset_path``; writes ``cold_start.png`` and ``unseen_surface.png`` into ``out_dir``."""
    from ttnpb.model.checkpoint import load_model
    from ttnpb.model.training import read_dataset

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model, no_pb_model = load_model(model_path), load_model(no_pb_model_path)
    cold = cold_start(model, no_pb_model, read_dataset(dataset_path), warmups, horizon)
    plot_cold_start([cold], out / "cold_start.png")
    result: dict[str, Any] = {"cold_start": cold, "unseen": None}
    if unseen_dataset_path is not None:
        unseen = unseen_surface(model, read_dataset(unseen_dataset_path), fit_fraction, horizon)
        plot_unseen([unseen], out / "unseen_surface.png")
        result["unseen"] = unseen
    return result
