"""``ttnpb sweep``: a sweep of training and planner settings with Ray Tune, scored by the evaluation.

A sweep YAML names the training data, the settings to vary (``search``), the objective and how many
trials to run (see ``examples/sweep.yaml`` and docs/cluster.md)::

    dataset: runs/demo/replica0/data/train.h5     # a file every node can read (shared storage)
    objective: ttnpb_4step               # one of OBJECTIVES
    mode: min                            # min or max
    samples: 1                           # repeats of a grid; random draws for uniform/loguniform
    train: {epochs: 40, num_threads: 1}  # the base TrainConfig of every trial
    search:
      train.pb_lr: {grid: [0.001, 0.003, 0.01]}
      train.summary_weight: {grid: [0.0, 1.0]}
      planner.gamma_max: {loguniform: [0.01, 0.3]}   # the MPC's largest step size
      task.smoothing_weight: {choice: [0.1, 1.0]}     # the smoothing weight of the control task
    control: {surface: foam, task: 2, controller: correct, steps: 60, seed: 0}

Each trial trains the TTNPB with its settings (or, when nothing under ``train.`` varies and ``model`` is
given, uses that model), then measures: the PB map's ``nn_same_surface`` and ``silhouette``, the held-out
``ttnpb_1step`` / ``ttnpb_<H>step`` RMSE (mean over surfaces), and with a ``control`` section the task's
``e_ave`` under the MPC. Data movement: the dataset and the trained models are files (the dataset path
must be readable on every node; the models go under the sweep folder, which should be shared storage
too); the metrics travel back through Ray. Writes ``results.csv`` (one row per trial: its settings and
metrics), ``sweep.png`` (the objective against each swept setting) and Tune's state under ``tune/``;
running the same command again resumes the sweep (finished trials are kept, unfinished ones rerun); a
folder holding a sweep of another config (``sweep_config.json``) is refused: use a new ``--out``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ttnpb.config import (
    ConfigError,
    check_count,
    check_field_types,
    check_seed,
    convert_value,
    from_dict,
    type_mismatch,
)
from ttnpb.errors import TTNPBError

OBJECTIVES = ("nn_same_surface", "silhouette", "ttnpb_1step", "ttnpb_4step", "e_ave")
DIMENSION_KINDS = ("grid", "choice", "uniform", "loguniform")
SECTIONS = ("train", "planner", "task")  # what a ``search`` key may start with
TUNE_DIR = "tune"
RESULTS_CSV = "results.csv"
PLOT = "sweep.png"
RECORD = "sweep_config.json"  # the config the sweep in a folder was started with


class SweepConfigError(TTNPBError, ValueError):
    """A sweep YAML that does not describe a sweep: the message names the file and the field."""


@dataclass(frozen=True)
class Dimension:
    """One swept setting: ``kind`` is grid (every value), choice (one drawn per trial), uniform or
    loguniform (``values`` = [low, high])."""

    kind: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class ControlObjective:
    """The control run whose E_ave a trial reports, on the simulator: ``surface`` a preset or a surface
    YAML, ``task`` as :func:`~ttnpb.planning.tasks.load_task` takes it, ``controller`` a controller or
    PB spec as :func:`~ttnpb.planning.policies.resolve_pb` takes it, but not ``wrong`` (a sweep names no
    wrong surface)."""

    surface: str = "foam"
    task: int | str = 1
    controller: str = "correct"
    steps: int = 60
    seed: int = 0

    def __post_init__(self) -> None:
        from ttnpb.planning.policies import ControllerError, parse_pb_pair
        from ttnpb.planning.tasks import TaskError, load_task
        from ttnpb.robot.surface import SurfaceRefError, surface_ref
        from ttnpb.sim.materials import UnknownSurfaceError

        check_field_types(self, "")
        check_count("steps", self.steps)
        check_seed("seed", self.seed)
        if self.controller.strip().lower() == "wrong":
            raise ConfigError("controller = 'wrong': a sweep names no wrong surface; give the surface whose "
                              "PB to use by its name, or x,y")
        if "," in self.controller:  # a fixed PB
            try:
                parse_pb_pair(self.controller, what="controller")
            except ControllerError as err:
                raise ConfigError(str(err)) from None
        # any other name is basic, correct, adaptive (online) or a trained surface's, which resolve_pb
        # checks against each trial's model
        try:
            load_task(self.task)
            surface_ref(self.surface)
        except (TaskError, SurfaceRefError, UnknownSurfaceError) as err:
            raise ConfigError(str(err)) from None


@dataclass(frozen=True)
class SweepConfig:
    dataset: str
    search: dict[str, Dimension]
    objective: str = "ttnpb_4step"
    mode: str = "min"
    samples: int = 1
    train: dict[str, Any] = field(default_factory=dict)
    model: str | None = None  # a trained model for sweeps of planner/task settings only
    control: ControlObjective | None = None

    @property
    def trains(self) -> bool:
        return self.model is None or any(key.startswith("train.") for key in self.search)


def _dimension(where: str, spec: Any) -> Dimension:
    if not isinstance(spec, Mapping) or len(spec) != 1 or next(iter(spec)) not in DIMENSION_KINDS:
        raise SweepConfigError(f"{where}: expected one of {{{', '.join(DIMENSION_KINDS)}: [...]}}, "
                               f"got {spec!r}")
    kind, values = next(iter(spec.items()))
    if not isinstance(values, list) or not values:
        raise SweepConfigError(f"{where}.{kind}: expected a non-empty list, got {values!r}")
    if kind in ("uniform", "loguniform"):
        numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        if len(values) != 2 or not numbers or not values[0] < values[1] or (
                kind == "loguniform" and values[0] <= 0):
            raise SweepConfigError(f"{where}.{kind}: expected [low, high] with low < high"
                                   f"{' and low > 0' if kind == 'loguniform' else ''}, got {values!r}")
    return Dimension(kind, tuple(values))


def _check_values(where: str, key: str, dim: Dimension, control: ControlObjective | None) -> list[Any]:
    """Each value of ``dim`` (each bound of a range) as the setting ``key`` of a trial: converted to the
    field's type, and for the planner and the task its config built with it, so the field's own checks
    apply (``train`` settings are checked together, :func:`_check_train_combinations`); a range must vary
    a real number. Returns the converted values."""
    from ttnpb.model.config import TrainConfig
    from ttnpb.planning.mpc import PlannerConfig
    from ttnpb.planning.tasks import Task, TaskError, load_task

    section, _, name = key.partition(".")
    owner = {"train": TrainConfig, "planner": PlannerConfig, "task": Task}[section]
    hint = typing.get_type_hints(owner)[name]
    takes = type_mismatch(hint, 0.5)
    if dim.kind in ("uniform", "loguniform") and takes is not None:
        raise SweepConfigError(f"{where}.{dim.kind}: draws real numbers, but {key} takes {takes}; "
                               "use grid or choice")
    converted = []
    for i, value in enumerate(dim.values):
        at = f"{where}.{dim.kind}[{i}]"
        try:
            value = convert_value(hint, value, at)
            if section == "planner":
                from_dict(PlannerConfig, {name: value}, where=at)
            elif section == "task" and control is not None:  # task.smoothing_weight needs a control run
                load_task(control.task).with_smoothing(value)
        except ConfigError as err:
            raise SweepConfigError(str(err)) from None
        except TaskError as err:
            raise SweepConfigError(f"{at}: {err}") from None
        converted.append(value)
    return converted


# [trainings] a grid larger than this is checked one swept value at a time, the others at the base values
MAX_CHECKED_COMBINATIONS = 10_000


def _check_train_combinations(where: str, search: dict[str, Dimension], values: dict[str, list[Any]],
                              train: dict[str, Any]) -> None:
    """Every combination of the swept ``train`` values (``values``, converted; a range by its two bounds)
    with the base ``train`` section builds a TrainConfig, so that a setting checked against another
    (``segment >= window``) is checked against the value that other setting takes in the same trial, not
    against its base value. Past ``MAX_CHECKED_COMBINATIONS`` each value is checked alone instead.
    ``where`` begins each message (the file)."""
    from ttnpb.model.config import TrainConfig

    keys = [key for key in search if key.startswith("train.")]
    if not keys:
        return
    if math.prod(len(values[key]) for key in keys) > MAX_CHECKED_COMBINATIONS:
        combinations = [[(key, i)] for key in keys for i in range(len(values[key]))]
    else:
        combinations = [list(zip(keys, picks, strict=True))
                        for picks in itertools.product(*(range(len(values[key])) for key in keys))]
    for combination in combinations:
        at = where + " with ".join(f"search.{key}.{search[key].kind}[{i}]" for key, i in combination)
        settings = {key.partition(".")[2]: values[key][i] for key, i in combination}
        try:
            from_dict(TrainConfig, {**train, **settings}, where=at)
        except ConfigError as err:
            raise SweepConfigError(str(err)) from None


def _path(where: str, value: Any, what: str, base: Path) -> str:
    """``value``, a path relative to the sweep file's folder ``base``, made absolute."""
    if not isinstance(value, str) or not value.strip():
        raise SweepConfigError(f"{where} = {value!r}: expected the path of {what}")
    return str((base / value).resolve())


def load_sweep_config(path: str | Path) -> SweepConfig:
    """Read and check a sweep YAML; every problem raises :class:`SweepConfigError` naming the field."""
    from ttnpb.model.config import TrainConfig
    from ttnpb.planning.mpc import PlannerConfig

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise SweepConfigError(f"{path}: cannot read the sweep config: {err.strerror}") from None
    except UnicodeDecodeError as err:
        raise SweepConfigError(f"{path}: not a YAML text file (byte {err.start} is not UTF-8 text)") from None
    except yaml.YAMLError as err:
        raise SweepConfigError(f"{path}: not valid YAML: {str(err).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise SweepConfigError(f"{path}: expected a mapping of sweep settings")
    known = {f.name for f in dataclasses.fields(SweepConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise SweepConfigError(f"{path}: unknown field(s) {', '.join(unknown)}; "
                               f"valid: {', '.join(sorted(known))}")
    for required in ("dataset", "search"):
        if required not in data:
            raise SweepConfigError(f"{path}: the field {required!r} is missing")
    if not isinstance(data["search"], dict) or not data["search"]:
        raise SweepConfigError(f"{path}: search: expected a mapping of settings to vary")
    fields = {"train": {f.name for f in dataclasses.fields(TrainConfig)},
              "planner": {f.name for f in dataclasses.fields(PlannerConfig)}, "task": {"smoothing_weight"}}
    search = {}
    for key, spec in data["search"].items():
        section, _, name = str(key).partition(".")
        if section not in SECTIONS or name not in fields[section]:
            raise SweepConfigError(f"{path}: search.{key}: expected train.<TrainConfig field>, "
                                   "planner.<PlannerConfig field> or task.smoothing_weight")
        search[str(key)] = _dimension(f"{path}: search.{key}", spec)
    objective, mode = data.get("objective", "ttnpb_4step"), data.get("mode", "min")
    if objective not in OBJECTIVES:
        raise SweepConfigError(f"{path}: objective = {objective!r}; valid: {', '.join(OBJECTIVES)}")
    if mode not in ("min", "max"):
        raise SweepConfigError(f"{path}: mode = {mode!r}; expected min or max")
    samples = data.get("samples", 1)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise SweepConfigError(f"{path}: samples = {samples!r}: expected a positive integer")
    train = data.get("train") or {}
    if not isinstance(train, dict):
        raise SweepConfigError(f"{path}: train: expected a mapping of TrainConfig fields")
    try:
        from_dict(TrainConfig, dict(train), where=f"{path}: train")
        control = None if data.get("control") is None else from_dict(ControlObjective, data["control"],
                                                                      where=f"{path}: control")
    except ConfigError as err:
        raise SweepConfigError(str(err)) from None
    needs_control = objective == "e_ave" or any(k.split(".")[0] in ("planner", "task") for k in search)
    if needs_control and control is None:
        raise SweepConfigError(f"{path}: the objective or the search needs a control run: add a 'control' "
                               "section (surface, task, controller, steps, seed)")
    values = {key: _check_values(f"{path}: search.{key}", key, dim, control) for key, dim in search.items()}
    _check_train_combinations(f"{path}: ", search, values, train)
    dataset = _path(f"{path}: dataset", data["dataset"], "the training data (HDF5)", path.parent)
    model = None if data.get("model") is None else _path(f"{path}: model", data["model"],
                                                          "a trained model, or null", path.parent)
    return SweepConfig(dataset=dataset, search=search, objective=objective, mode=mode, samples=samples,
                       train=dict(train), model=model, control=control)


def _param_space(config: SweepConfig) -> dict[str, Any]:
    from ray import tune

    make = {"grid": tune.grid_search, "choice": tune.choice,
            "uniform": lambda v: tune.uniform(*v), "loguniform": lambda v: tune.loguniform(*v)}
    return {key: make[dim.kind](list(dim.values)) for key, dim in config.search.items()}


def run_sweep_trial(config: SweepConfig, params: Mapping[str, Any], model_path: Path) -> dict[str, float]:
    """One trial: train (when the sweep varies training) into ``model_path``, then measure the objectives."""
    import numpy as np

    from ttnpb.execution import pin_torch_to_one_thread
    from ttnpb.experiments.evaluation import HORIZON, pb_map_metrics, prediction_table
    from ttnpb.model.checkpoint import load_model
    from ttnpb.model.config import TrainConfig
    from ttnpb.model.training import prepare_trials, read_dataset, train
    from ttnpb.planning.mpc import PlannerConfig

    pin_torch_to_one_thread()
    section = {name: {k.partition(".")[2]: v for k, v in params.items() if k.startswith(name + ".")}
               for name in SECTIONS}
    if config.trains:
        train_config = from_dict(TrainConfig, {**config.train, **section["train"], "num_threads": 1},
                                 where="sweep trial")
        if not model_path.is_file():
            train(config.dataset, model_path, train_config, resume=True, progress=False)
    model = load_model(model_path if config.trains else config.model)
    metrics = pb_map_metrics(model)
    result = {"nn_same_surface": float(metrics["nn_same_surface"]),
              "silhouette": float(metrics["silhouette"])}
    sequences = prepare_trials(read_dataset(config.dataset), model.config.validation_fraction,
                               position_features=model.network.config.position_features)
    table = prediction_table({"ttnpb": model}, sequences, HORIZON)
    result["ttnpb_1step"] = float(np.mean([row["ttnpb_1step"] for row in table.values()]))
    result[f"ttnpb_{HORIZON}step"] = float(np.mean([row[f"ttnpb_{HORIZON}step"] for row in table.values()]))
    if config.control is not None:
        from ttnpb.experiments.control import run_control
        from ttnpb.planning.tasks import load_task

        c = config.control
        task = load_task(c.task)
        if "smoothing_weight" in section["task"]:
            task = task.with_smoothing(float(section["task"]["smoothing_weight"]))
        run = run_control(model, c.surface, task, c.controller, c.steps, c.seed,
                          planner=PlannerConfig(**section["planner"]))
        result["e_ave"] = float(run.e_ave)
    return result


def _trainable(params: dict[str, Any], config: SweepConfig, models: str) -> None:
    from ray import tune

    trial_id = tune.get_context().get_trial_id()
    tune.report(run_sweep_trial(config, params, Path(models) / f"{trial_id}.pt"))


def _record_text(config: SweepConfig) -> str:
    return json.dumps(dataclasses.asdict(config), sort_keys=True, indent=1, default=str)


def check_sweep(config: SweepConfig, out: str | Path, where: str = "") -> None:
    """Before Ray starts: the dataset is a readable ttnpb dataset with trials, and a sweep already in
    ``out`` (its tune folder) was started with this same config, so that running again resumes it rather
    than silently reporting the old trials of another config. Raises :class:`SweepConfigError`, its
    message begun by ``where`` (e.g. "sweep.yaml: ") for the fields of the file."""
    from ttnpb.data.dataset import DatasetError, read_trials

    try:
        if not read_trials(config.dataset):
            raise SweepConfigError(f"{where}dataset: {config.dataset}: holds no recorded trial")
    except DatasetError as err:
        raise SweepConfigError(f"{where}dataset: {err}") from None
    if not config.trains and not Path(str(config.model)).is_file():
        raise SweepConfigError(f"{where}model: {config.model}: no such file")
    _check_record(config, out)


def _check_record(config: SweepConfig, out: str | Path) -> None:
    out = Path(out).resolve()
    record = out / RECORD
    if (out / TUNE_DIR / "sweep").exists() and record.is_file():
        try:
            same = record.read_text(encoding="utf-8") == _record_text(config)
        except (OSError, UnicodeDecodeError) as err:
            raise SweepConfigError(f"{record}: cannot read the config of the sweep in --out: {err}") from None
        if not same:
            raise SweepConfigError(f"--out {out} holds a sweep started with another config (see {record}); "
                                   "running again only resumes the same config: use a new --out")


def run_sweep(config: SweepConfig, out: str | Path) -> Path:
    """Run (or resume) the sweep into ``out`` on the Ray instance this process is connected to; returns the
    results table. Call after starting Ray (a :class:`~ttnpb.execution.RayExecutor`); a folder holding a
    sweep of another config is refused (:func:`check_sweep`)."""
    from ray import tune

    _check_record(config, out)
    out = Path(out).resolve()
    (out / "models").mkdir(parents=True, exist_ok=True)
    (out / RECORD).write_text(_record_text(config), encoding="utf-8")
    trainable = tune.with_resources(
        tune.with_parameters(_trainable, config=config, models=str(out / "models")), {"cpu": 1})
    experiment = out / TUNE_DIR / "sweep"
    if tune.Tuner.can_restore(str(experiment)):
        tuner = tune.Tuner.restore(str(experiment), trainable, resume_errored=True)
    else:
        tuner = tune.Tuner(trainable, param_space=_param_space(config),
                           tune_config=tune.TuneConfig(metric=config.objective, mode=config.mode,
                                                       num_samples=config.samples),
                           run_config=tune.RunConfig(name="sweep", storage_path=str(out / TUNE_DIR),
                                                     verbose=0))
    grid = tuner.fit()
    frame = grid.get_dataframe()
    settings = [f"config/{key}" for key in config.search]
    metrics = [name for name in OBJECTIVES if name in frame.columns]
    errors = [str(r.error).strip().splitlines()[-1] for r in grid if r.error is not None]
    if frame.empty:
        raise SweepConfigError(f"no trial of the sweep finished{': ' + errors[0] if errors else ''}")
    table = frame[["trial_id", *settings, *metrics]]
    table = table.rename(columns={s: s.removeprefix("config/") for s in settings})
    table = table.sort_values([config.objective, "trial_id"], ascending=[config.mode == "min", True])
    path = out / RESULTS_CSV
    table.to_csv(path, index=False)
    plot_sweep(table, config, out / PLOT)
    return path


def plot_sweep(table: Any, config: SweepConfig, path: Path) -> Path:
    """The objective against each swept setting, one panel per setting."""
    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()
    keys = list(config.search)
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.2), squeeze=False)
    for ax, key in zip(axes[0], keys, strict=True):
        ax.scatter(table[key], table[config.objective])
        values = list(table[key])
        positive = all(isinstance(v, (int, float)) and v > 0 for v in values)
        if config.search[key].kind == "loguniform" or (positive and max(values) / min(values) >= 100):
            ax.set_xscale("log")
        ax.set_xlabel(key)
        ax.set_ylabel(config.objective)
        ax.grid(alpha=0.3)
    best = table.iloc[0]
    fig.suptitle(f"{config.objective} ({config.mode}); best: "
                 + ", ".join(f"{k}={best[k]:.3g}" if isinstance(best[k], float) and math.isfinite(best[k])
                             else f"{k}={best[k]}" for k in keys))
    return save_figure(fig, path)
