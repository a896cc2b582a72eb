"""The paper's study as cached, resumable pipelines (what ``ttnpb reproduce`` and ``make demo`` run).

A run is K *replicas* (``replicas``, ``--replicas K``) of everything that is random, and one report over
them. Replica r lives in ``<run>/replica<r>/`` with its own cached, resumable stages:
``collect`` (the training set: surfaces x σ settings), ``train`` (TTNPB and its PBs, and the no-PB
baseline), ``encoder`` (the PB encoder of the fast recognition, :mod:`ttnpb.model.encoder`), ``seeds``
(both networks again with other training seeds), ``evaluate`` (prediction errors with baselines, also over
the seeds; the PB map), ``recognition`` (online PB on Desk, Foam, Cardboard, Thin Cardboard),
``comparison`` (the online estimators paper, encoder and hybrid side by side: a change of surface, false
alarms, unseen surfaces), ``control`` (tasks 1–3 x Basic, Correct, Wrong, Adaptive over seeds; Adaptive
with ``control.estimator``, by default hybrid with the encoder stage's encoder) and ``pb_value`` (where
the PB matters: cold start and a surface never trained on, :mod:`ttnpb.experiments.pb_value`) and
``curved`` (the depth-camera fit of curved sheets and wiping along them against the flat-plane path, on the
replica's first control seed, :mod:`ttnpb.experiments.curved`). Replica r
derives every seed from r (:func:`replica_config`); replica 0 keeps the preset's own seeds, so a run with
K = 1 is the single run of before.

The run folder itself holds three stages: ``replicas`` (runs the K replica pipelines as independent units
of work through :mod:`ttnpb.execution`), ``render`` (a picture of the arm wiping, where offscreen OpenGL
exists; nothing random in it) and ``report`` (report.html, report.md, metrics.json: every claim judged in
every replica and over them, :mod:`ttnpb.experiments.verdicts`).

Cores: ``collect.workers`` is the number of local cores the run may use. Locally, the K replica
pipelines run at once, each in a thread of this process, and every unit of work of every replica (a
collection trial, a training, a recognition or control run) queues into one shared pool of ``workers``
processes (:class:`ttnpb.execution.LocalExecutor` as a context manager): a core idles only when no
replica has a unit ready. With ``--ray`` each replica is one Ray task instead (min(K, workers) side by
side, each with ``workers // that`` local processes). Every unit computes with one torch thread, so the
figures depend neither on K nor on the number of workers or where a unit ran.

The caching engine is :mod:`ttnpb.pipeline`: a stage's key covers its config, the code it can reach and
its inputs' keys and output hashes.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ttnpb.config import (
    ConfigError,
    check_count,
    check_field_types,
    check_seed,
    from_dict,
    load_yaml,
    to_dict,
)
from ttnpb.experiments.curved import CurvedSettings
from ttnpb.experiments.render import RenderSettings
from ttnpb.pipeline import PipelineError, PipelineResult, Stage, StageContext, peak_rss_mb, run_pipeline
from ttnpb.version import __version__

__all__ = ["PRESETS", "CollectSettings", "ComparisonSettings", "ControlSettings", "CurvedSettings",
           "EncoderSettings",
           "PBValueSettings", "PipelineError",
           "RecognitionSettings", "RenderSettings", "ReproduceConfig", "preset", "replica_config",
           "replica_stages", "reproduce", "check_reproduce_config", "run_replica", "run_stages"]


# --------------------------------------------------------------------------------------------------
# Configuration and presets
# --------------------------------------------------------------------------------------------------


def _check_names(where: str, values: Sequence[Any], allowed: Sequence[Any] | None = None) -> None:
    if len(values) == 0:
        raise ConfigError(f"{where} = {list(values)!r}: expected at least one value")
    if len(set(values)) != len(values):
        raise ConfigError(f"{where} = {list(values)!r}: values repeat")
    if allowed is not None:
        bad = [v for v in values if v not in allowed]
        if bad:
            raise ConfigError(f"{where} = {list(values)!r}: unknown {bad}; valid values are {list(allowed)}")


_YAML = (".yaml", ".yml")


def _material_and_shape(name: str, curved: bool) -> tuple[str, str]:
    """(material, shape) of a surface setting: ``material@shape`` where ``curved`` (collect's surfaces,
    a curved sheet), else the whole name and ""."""
    text = name.strip()
    if not curved:
        return text, ""
    material, _, shape = text.partition("@")
    return material, shape


def _surface_problem(name: Any, curved: bool = False) -> str | None:
    """Why the simulator would refuse the surface ``name`` (the message of
    :func:`ttnpb.sim.materials.get_surface`, and with ``curved`` of :func:`ttnpb.sim.shapes.get_shape` for
    a ``material@shape``); None for a preset or a YAML file (read, and checked, before the run:
    :func:`check_surface_files`) and for what is no string (the field's type check reports that)."""
    from ttnpb.errors import TTNPBError
    from ttnpb.sim.materials import get_surface
    from ttnpb.sim.shapes import get_shape

    if not isinstance(name, str):
        return None
    text = name.strip()
    material, shape = _material_and_shape(text, curved)
    try:
        if not material.endswith(_YAML):
            get_surface(material)
        if shape and not shape.endswith(_YAML):
            get_shape(shape)
    except TTNPBError as err:
        return f"{err} (in {text!r})" if shape else str(err)
    return None


def _check_surfaces(where: str, values: Sequence[Any] | str, curved: bool = False) -> None:
    """Refuse an unknown surface in the setting ``where`` (a list of surfaces, or one), naming the value,
    the key and the known surfaces, before any other check compares it with the trained ones."""
    for name in [values] if isinstance(values, str) else values:
        if (problem := _surface_problem(name, curved)) is not None:
            shown = repr(values) if isinstance(values, str) else repr(list(values))
            raise ConfigError(f"{where} = {shown}: {problem}")


@dataclass(frozen=True)
class CollectSettings:
    """The training set: every surface with every σ setting (``ttnpb.config.PAPER_SIGMAS``)."""

    surfaces: tuple[str, ...] = ("desk", "foam", "plastic", "paper", "cardboard")
    sigmas: tuple[str, ...] = ("large", "small")  # (σ_θ, σ_z) = (10, 30) and (3, 10)
    steps: int = 1000  # control steps per trial (0.2 s each)
    seed: int = 0
    workers: int = 2  # local cores of the run (replicas side by side; in each: trials, the two trainings)

    def __post_init__(self) -> None:
        check_field_types(self, "collect")
        check_seed("collect.seed", self.seed)
        _check_names("collect.surfaces", self.surfaces)
        _check_surfaces("collect.surfaces", self.surfaces, curved=True)  # material@shape: a curved sheet
        _check_names("collect.sigmas", self.sigmas, ("large", "small"))
        check_count("collect.steps", self.steps)
        check_count("collect.workers", self.workers)


@dataclass(frozen=True)
class RecognitionSettings:
    """Online PB estimation from random motion on each surface (Thin Cardboard is not trained on)."""

    surfaces: tuple[str, ...] = ("desk", "foam", "cardboard", "thin_cardboard")
    seeds: int = 5  # runs per surface
    steps: int = 100  # control steps per run
    change_from: str = "desk"  # the change-of-surface run: change_steps on this surface,
    change_to: str = "foam"  # then change_steps on this one
    change_steps: int = 100
    first_seed: int = 0  # runs use seeds first_seed, first_seed + 1, ... (replica r: r * seeds)

    def __post_init__(self) -> None:
        check_field_types(self, "recognition")
        _check_names("recognition.surfaces", self.surfaces)
        _check_surfaces("recognition.surfaces", self.surfaces)
        _check_surfaces("recognition.change_from", self.change_from)
        _check_surfaces("recognition.change_to", self.change_to)
        if self.change_from == self.change_to:  # no change for the run to recognise
            raise ConfigError(f"recognition.change_to = {self.change_to!r}: must differ from "
                              "recognition.change_from")
        check_seed("recognition.first_seed", self.first_seed)
        check_count("recognition.seeds", self.seeds)
        check_count("recognition.steps", self.steps)
        check_count("recognition.change_steps", self.change_steps)


CONTROLLERS = ("basic", "correct", "wrong", "adaptive")
TASKS = (1, 2, 3)
# the online PB estimators (ttnpb.model.recognition.ESTIMATORS, which imports torch; a test checks that
# they agree)
ESTIMATORS = ("paper", "encoder", "hybrid")


@dataclass(frozen=True)
class ControlSettings:
    """The paper's control experiment: Basic, Correct (the PB of ``surface``), Wrong (the PB of
    ``wrong_surface``) and, beyond the paper, Adaptive (PB estimated online from 0)."""

    surface: str = "foam"
    wrong_surface: str = "desk"
    tasks: tuple[int, ...] = TASKS
    controllers: tuple[str, ...] = CONTROLLERS
    seeds: int = 3
    steps: int = 150  # control steps per run
    warmup: int = 20  # first steps left out of E_ave (the approach to the surface takes about 16)
    first_seed: int = 0  # runs use seeds first_seed, first_seed + 1, ... (replica r: r * seeds)
    estimator: str = "hybrid"  # Adaptive's online PB: paper | encoder | hybrid (with the encoder stage's)

    def __post_init__(self) -> None:
        check_field_types(self, "control")
        _check_names("control.tasks", self.tasks, TASKS)
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"control.estimator = {self.estimator!r}: expected one of "
                              f"{', '.join(ESTIMATORS)}")
        check_seed("control.first_seed", self.first_seed)
        if not 0 <= self.warmup < self.steps:
            raise ConfigError(f"control.warmup = {self.warmup!r}: expected 0 <= warmup < control.steps "
                              f"({self.steps})")
        _check_names("control.controllers", self.controllers, CONTROLLERS)
        check_count("control.seeds", self.seeds)
        check_count("control.steps", self.steps)
        _check_surfaces("control.surface", self.surface)
        _check_surfaces("control.wrong_surface", self.wrong_surface)
        if self.surface == self.wrong_surface:
            raise ConfigError(f"control.wrong_surface = {self.wrong_surface!r}: must differ from "
                              "control.surface")


# a surface as a user would declare one (ttnpb.sim.materials.SurfaceSpec fields): a 3 mm rubber mat, grippy
# and fairly soft, lying on the desk; never in any training set
USER_SURFACE: dict[str, Any] = {"name": "rubber_mat", "friction": 0.9, "timeconst": 0.02,
                                "compliant_depth": 1.5, "thickness": 3.0}


@dataclass(frozen=True)
class PBValueSettings:
    """Where the PB matters (:mod:`ttnpb.experiments.pb_value`): the cold start on every trained surface,
    and ``unseen`` surfaces (preset names; ``user_surface`` adds :data:`USER_SURFACE`) recorded once each
    (``steps`` steps, σ large) for the analysis of a surface never trained on."""

    enabled: bool = True
    warmups: tuple[int, ...] = (0, 1, 2, 5, 10, 30)  # [steps] of history before each start
    unseen: tuple[str, ...] = ("thin_cardboard",)
    user_surface: bool = True
    steps: int = 300  # control steps of each unseen surface's trial
    fit_fraction: float = 0.5  # first share of that trial fits the PB online; the rest is measured

    def __post_init__(self) -> None:
        check_field_types(self, "pb_value")
        _check_names("pb_value.warmups", self.warmups)
        if any(w < 0 for w in self.warmups):
            raise ConfigError(f"pb_value.warmups = {list(self.warmups)!r}: expected steps >= 0")
        check_count("pb_value.steps", self.steps)
        if not 0.0 < self.fit_fraction < 1.0:
            raise ConfigError(f"pb_value.fit_fraction = {self.fit_fraction!r}: expected a number in (0, 1)")
        if self.unseen:
            _check_names("pb_value.unseen", self.unseen)
            _check_surfaces("pb_value.unseen", self.unseen)


@dataclass(frozen=True)
class EncoderSettings:
    """The PB encoder of the fast recognition (:func:`ttnpb.model.encoder.fit_encoder`), fitted on the
    replica's model and training set; the fields of :class:`ttnpb.model.encoder.EncoderConfig` that a
    preset changes (its width and learning rate stay the documented defaults)."""

    window: int = 10  # [transitions] the longest history the encoder reads
    iterations: int = 3000  # Adam steps
    batch: int = 256  # windows per step
    seed: int = 0  # seed of the init and the window sampling (replica r: seed + r)

    def __post_init__(self) -> None:
        check_field_types(self, "encoder")
        for name in ("window", "iterations", "batch"):
            check_count(f"encoder.{name}", getattr(self, name))
        check_seed("encoder.seed", self.seed)

    def encoder_config(self) -> Any:
        from ttnpb.model.encoder import EncoderConfig

        return EncoderConfig(window=self.window, iterations=self.iterations, batch=self.batch, seed=self.seed)


@dataclass(frozen=True)
class ComparisonSettings:
    """The online estimators side by side (:func:`ttnpb.experiments.recognition.compare_estimators`):
    ``change_from`` for ``change_at`` steps, then ``change_to`` for ``change_steps``, ``seeds`` runs per
    estimator; then ``constant_steps`` on every trained surface (the false alarms: 300 at full, the aim's
    length) and ``unseen_steps`` on each of ``unseen`` (preset names or SurfaceSpec YAML files, relative
    to the working directory; their figures read the last 100 steps), with the first ``constant_seeds``
    of them. Replica r uses seeds ``first_seed + r * seeds`` onwards."""

    enabled: bool = True
    estimators: tuple[str, ...] = ESTIMATORS
    seeds: int = 2
    change_from: str = "desk"
    change_to: str = "foam"
    change_at: int = 60  # [steps] on change_from before the change
    change_steps: int = 100  # [steps] on change_to after it
    constant_seeds: int = 1
    constant_steps: int = 300  # on each trained surface; alarms in the first 20 steps are the approach
    unseen_steps: int = 150  # on each unseen surface (the same rule for alarms)
    unseen: tuple[str, ...] = ("thin_cardboard", "examples/surfaces/rubber_mat.yaml",
                               "examples/surfaces/cork_board.yaml")
    first_seed: int = 0

    def __post_init__(self) -> None:
        check_field_types(self, "comparison")
        _check_names("comparison.estimators", self.estimators, ESTIMATORS)
        for name in ("seeds", "change_at", "change_steps", "constant_seeds"):
            check_count(f"comparison.{name}", getattr(self, name))
        check_seed("comparison.first_seed", self.first_seed)
        if self.constant_seeds > self.seeds:
            raise ConfigError(f"comparison.constant_seeds = {self.constant_seeds!r}: expected at most "
                              f"comparison.seeds ({self.seeds})")
        for name in ("constant_steps", "unseen_steps"):
            if not getattr(self, name) > COMPARISON_APPROACH_STEPS:
                raise ConfigError(f"comparison.{name} = {getattr(self, name)!r}: expected more than the "
                                  f"{COMPARISON_APPROACH_STEPS} steps of the approach")
        _check_surfaces("comparison.change_from", self.change_from)
        _check_surfaces("comparison.change_to", self.change_to)
        if self.change_from == self.change_to:
            raise ConfigError(f"comparison.change_to = {self.change_to!r}: must differ from "
                              "comparison.change_from")
        if self.unseen:
            _check_names("comparison.unseen", self.unseen)
            _check_surfaces("comparison.unseen", self.unseen)


COMPARISON_APPROACH_STEPS = 20  # [steps] the comparison's alarms before this are the first contact


@dataclass(frozen=True)
class ReproduceConfig:
    """Everything the reproduction depends on; stored in metrics.json as ``config``.

    ``train`` holds overrides of :class:`ttnpb.model.config.TrainConfig` fields (checked against it
    when the train stage runs). ``estimates_s`` are rough stage durations on 2 cores, used only for the
    time-left figure of the progress lines.
    """

    preset: str = "full"
    collect: CollectSettings = field(default_factory=CollectSettings)
    train: dict[str, Any] = field(default_factory=dict)
    recognition: RecognitionSettings = field(default_factory=RecognitionSettings)
    control: ControlSettings = field(default_factory=ControlSettings)
    render: RenderSettings = field(default_factory=RenderSettings)
    pb_value: PBValueSettings = field(default_factory=PBValueSettings)
    encoder: EncoderSettings = field(default_factory=EncoderSettings)
    comparison: ComparisonSettings = field(default_factory=ComparisonSettings)
    curved: CurvedSettings = field(default_factory=CurvedSettings)
    replicas: int = 1  # independent replicas of everything random (replica_config)
    # training seeds of the evaluation's TTNPB vs no-PB comparison (the model's own and the next ones;
    # each other seed trains both networks once more)
    prediction_seeds: int = 3
    estimates_s: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_field_types(self, "")
        check_count("prediction_seeds", self.prediction_seeds)
        check_count("replicas", self.replicas)
        if self.curved.enabled:  # the other sections check their own surfaces; an unknown one is named so
            _check_surfaces("curved.surface", self.curved.surface)
        trained = set(self.collect.surfaces)
        overlap = sorted(set(self.pb_value.unseen) & trained)
        if overlap:
            raise ConfigError(f"pb_value.unseen = {list(self.pb_value.unseen)!r}: {overlap} are trained on "
                              f"(collect.surfaces is {list(self.collect.surfaces)})")
        for where, name in (("control.surface", self.control.surface),
                            ("control.wrong_surface", self.control.wrong_surface),
                            ("comparison.change_from", self.comparison.change_from),
                            ("comparison.change_to", self.comparison.change_to),
                            *((("curved.surface", self.curved.surface),) if self.curved.enabled else ())):
            if name not in trained:
                raise ConfigError(f"{where} = {name!r}: the model must be trained on it; collect.surfaces "
                                  f"is {list(self.collect.surfaces)}")

    @classmethod
    def from_yaml(cls, path: str | Path, base: ReproduceConfig | None = None) -> ReproduceConfig:
        """A config file holds a subset of the fields; the rest comes from ``base`` (the preset)."""
        data = load_yaml(path)
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of reproduce fields, got {type(data).__name__}")
        return from_dict(cls, _deep_merge(to_dict(base or cls()), data), where=str(path))


def _deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and key != "train":
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


PRESETS: dict[str, ReproduceConfig] = {
    # the paper's scale: 5 surfaces x 2 σ x 1000 steps, recognition over 5 seeds, control over 3 seeds;
    # 3 replicas
    "full": ReproduceConfig(
        preset="full",
        replicas=3,
        estimates_s={"collect": 120, "train": 210, "seeds": 420, "evaluate": 30, "recognition": 130,
                     "encoder": 30, "comparison": 150, "control": 300, "pb_value": 40, "curved": 40,
                     "render": 15, "report": 10},
    ),
    # the same report on less data (aim: < 3 min on 2 cores)
    "quick": ReproduceConfig(
        preset="quick",
        collect=CollectSettings(steps=200),
        # 20 epochs took 4 s on this set and left the held-out loss at 0.73 of persistence's, still falling.
        # The summary term of F_z's modes alone: on these 2000 steps the all-axes term ("xyz", the full
        # preset's) gave 0 of 9 claims with 80 epochs and 1 with 200 (the PB map unordered; task 1 Correct
        # E_ave 122 and 80 against Basic's 61), "z" 2 of 9 (PC1, PC2) with task 1 Correct 82
        train={"epochs": 80, "summary_axes": "z"},
        recognition=RecognitionSettings(seeds=2, steps=50, change_steps=50),
        control=ControlSettings(seeds=2, steps=60),
        render=RenderSettings(steps=25),
        pb_value=PBValueSettings(steps=200),
        encoder=EncoderSettings(iterations=1000),
        comparison=ComparisonSettings(change_at=40, change_steps=50, constant_steps=60, unseen_steps=60),
        curved=CurvedSettings(basic_steps=60),
        prediction_seeds=1,
        replicas=1,  # one replica: the report says that it shows no spread over replicas
        estimates_s={"collect": 25, "train": 40, "seeds": 0, "evaluate": 10, "recognition": 15, "encoder": 10,
                     "comparison": 40, "control": 35, "pb_value": 10, "curved": 15, "render": 10,
                     "report": 5},
    ),
    # the CI end-to-end test: every stage and every figure on the smallest data that still has them, in two
    # replicas side by side (one core each)
    "tiny": ReproduceConfig(
        preset="tiny",
        collect=CollectSettings(surfaces=("desk", "foam", "cardboard"), steps=60, workers=2),
        train={"epochs": 3},
        recognition=RecognitionSettings(surfaces=("desk", "foam", "thin_cardboard"), seeds=1, steps=30,
                                        change_steps=20),
        control=ControlSettings(seeds=1, steps=30),
        render=RenderSettings(steps=10, frames=2, width=240, height=180),
        pb_value=PBValueSettings(steps=60),
        encoder=EncoderSettings(iterations=100, batch=64),
        comparison=ComparisonSettings(seeds=1, change_at=15, change_steps=10, constant_steps=22,
                                      unseen_steps=22, unseen=("thin_cardboard",)),
        curved=CurvedSettings(shapes=("cylinder",), pictures=("cylinder", "wave"), basic_steps=20),
        prediction_seeds=2,
        replicas=2,
        estimates_s={"collect": 6, "train": 10, "seeds": 10, "evaluate": 4, "recognition": 6, "encoder": 2,
                     "comparison": 8, "control": 10, "pb_value": 4, "curved": 8, "render": 5, "report": 6},
    ),
}


def preset(name: str) -> ReproduceConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown reproduce preset {name!r}; valid presets are {sorted(PRESETS)}") from None



# --------------------------------------------------------------------------------------------------
# Replicas
# --------------------------------------------------------------------------------------------------


def replica_folder(replica: int) -> str:
    return f"replica{replica}"


def replica_dirs(run_dir: str | Path) -> list[Path]:
    """The replica folders (``replica<r>``) of a reproduction's run folder, in replica order; empty for a
    folder without them (a one-replica run's own layout)."""
    found = ((int(p.name[len("replica"):]), p) for p in Path(run_dir).glob("replica*")
             if p.is_dir() and p.name[len("replica"):].isdigit())
    return [p for _, p in sorted(found)]


def _base_train_seed(config: ReproduceConfig) -> int:
    return int(_train_config(config.train).seed)


def replica_config(config: ReproduceConfig, replica: int, workers: int | None = None) -> ReproduceConfig:
    """The config of replica ``replica``: every seed derived from it, the rest as ``config``.

    Collection seed ``collect.seed + r``; training seed ``train.seed + r * prediction_seeds`` (the seeds
    stage trains the next ``prediction_seeds - 1``, so replicas never share a training seed); the
    recognition and control runs seeds ``r * seeds`` onwards. Replica 0 keeps the preset's seeds. Every
    replica trains with one torch thread (``train.num_threads``); ``workers`` (default
    ``collect.workers``) is what the replica may use for its own parallel parts.
    """
    if replica < 0 or replica >= config.replicas:
        raise ConfigError(f"replica {replica!r}: expected 0 <= replica < replicas ({config.replicas})")
    c, r, k = config.collect, config.recognition, config.control
    e, m = config.encoder, config.comparison
    train = {**config.train, "seed": _base_train_seed(config) + replica * config.prediction_seeds,
             "num_threads": 1}
    return dataclasses.replace(
        config, replicas=1, train=train,
        collect=dataclasses.replace(c, seed=c.seed + replica, workers=workers or c.workers),
        recognition=dataclasses.replace(r, first_seed=r.first_seed + replica * r.seeds),
        control=dataclasses.replace(k, first_seed=k.first_seed + replica * k.seeds),
        encoder=dataclasses.replace(e, seed=e.seed + replica),
        comparison=dataclasses.replace(m, first_seed=m.first_seed + replica * m.seeds))


def replica_seeds(config: ReproduceConfig) -> dict[str, Any]:
    """The seeds a replica's config uses (shown in metrics.json per replica)."""
    train_seed = _base_train_seed(config)
    return {"collect": config.collect.seed,
            "train": list(range(train_seed, train_seed + config.prediction_seeds)),
            "recognition": list(range(config.recognition.first_seed,
                                      config.recognition.first_seed + config.recognition.seeds)),
            "control": list(range(config.control.first_seed,
                                  config.control.first_seed + config.control.seeds)),
            "encoder": config.encoder.seed,
            "comparison": list(range(config.comparison.first_seed,
                                     config.comparison.first_seed + config.comparison.seeds))}


def replica_workers(config: ReproduceConfig) -> tuple[int, int]:
    """(replicas side by side, workers inside each) for ``collect.workers`` cores, where each replica is
    a unit of work of its own (``--ray``)."""
    side_by_side = max(1, min(config.replicas, config.collect.workers))
    return side_by_side, max(1, config.collect.workers // side_by_side)


@dataclass(frozen=True)
class ReplicaUnit:
    """One replica as a unit of work (pickled to a worker process where replicas run side by side)."""

    index: int
    run_dir: str
    config: ReproduceConfig
    progress: bool
    log: Callable[[str], None] | None = None  # None: print to stderr with the replica's name


def _stderr_line(prefix: str) -> Callable[[str], None]:
    def log(line: str) -> None:
        print(f"{prefix}{line}", file=sys.stderr, flush=True)

    return log


def run_replica(unit: ReplicaUnit, executor: Any = None) -> dict[str, Any]:
    """Run one replica's stages in its folder (cached, resumable) with one torch thread, their units of
    work on ``executor`` (default: as ``collect.workers`` says); returns its results, seeds and each
    stage's key, output hashes and time."""
    log = unit.log or _stderr_line(f"replica {unit.index}: ")
    with _one_torch_thread():
        result = run_pipeline(replica_stages(), unit.run_dir, unit.config, progress=unit.progress,
                              estimates_s=unit.config.estimates_s, log=log, executor=executor)
    stages = {o.name: {"key": o.record.key, "outputs": o.record.outputs, "ran": o.ran,
                       "seconds": float(o.record.seconds or 0.0), "cpu_seconds": o.record.cpu_seconds,
                       "peak_rss_mb": o.record.peak_rss_mb,
                       "peak_total_rss_mb": o.record.peak_total_rss_mb} for o in result.outcomes}
    return {"replica": unit.index, "folder": replica_folder(unit.index), "seeds": replica_seeds(unit.config),
            "results": result.results, "stages": stages}


# --------------------------------------------------------------------------------------------------
# The paper's stages (inside one replica)
# --------------------------------------------------------------------------------------------------

DATASET = "data/train.h5"
MODEL = "model/ttnpb.pt"
NO_PB_MODEL = "model/no_pb.pt"  # the same network trained with p fixed to 0 (the evaluation's baseline)
SEEDS_DIR = "seeds"  # both networks trained with the other seeds of the comparison over seeds
EVALUATION_DIR = "evaluate"
RECOGNITION_DIR = "recognition"
ENCODER_DIR = "encoder"
ENCODER = f"{ENCODER_DIR}/ttnpb.encoder.pt"  # the PB encoder of MODEL (the encoder stage's, not model/'s)
COMPARISON_DIR = "comparison"
CONTROL_DIR = "control"
PB_VALUE_DIR = "pb_value"
UNSEEN_DATASET = f"{PB_VALUE_DIR}/unseen.h5"
UNSEEN_TRIAL_INDEX = 10_000  # the unseen trials' seed stream: trial_seed(collection seed, this)
CURVED_DIR = "curved"
RENDER_DIR = "render"
ARM_PICTURE = f"{RENDER_DIR}/arm_wiping.png"


def _collect(ctx: StageContext) -> dict[str, Any]:
    from ttnpb.data.collection import collect_dataset

    c: CollectSettings = ctx.config.collect
    path = collect_dataset(ctx.path(DATASET), list(c.surfaces), list(c.sigmas), c.steps, seed=c.seed,
                           workers=c.workers, resume=ctx.resume, progress=ctx.progress,
                           executor=ctx.executor)
    return {"dataset": str(Path(path).relative_to(ctx.run_dir)), "trials": len(c.surfaces) * len(c.sigmas),
            "steps_per_trial": c.steps}


def _train_config(overrides: dict[str, Any]) -> Any:
    from ttnpb.model.config import TrainConfig

    return from_dict(TrainConfig, dict(overrides), where="reproduce.train")


def _model_record(model: Any) -> dict[str, Any]:
    """What a stage records of a trained model."""
    return {"surfaces": model.surfaces, "trials": len(model.trials),
            "metadata": {k: v for k, v in model.metadata.items() if isinstance(v, (int, float, str))
                         and k not in _TIMING_METADATA}}


_TIMING_METADATA = ("train_seconds", "seconds", "created", "wall_s")  # not results: they differ run to run


def _train(ctx: StageContext) -> dict[str, Any]:
    """TTNPB and, for the evaluation, the same network without PB (``no_pb_config``); with
    ``collect.workers`` >= 2 both at once (:func:`ttnpb.model.training.train_models`)."""
    from ttnpb.model.training import no_pb_config, train_models

    config = _train_config(ctx.config.train)
    jobs = {"ttnpb": (ctx.path(MODEL), config), "no_pb": (ctx.path(NO_PB_MODEL), no_pb_config(config))}
    trained = train_models(ctx.run_dir / DATASET, jobs, workers=ctx.config.collect.workers,
                           resume=ctx.resume, progress=ctx.progress, executor=ctx.executor)
    return {"model": MODEL, "no_pb_model": NO_PB_MODEL, **_model_record(trained["ttnpb"]),
            "no_pb_metadata": _model_record(trained["no_pb"])["metadata"]}


def _other_seeds(config: ReproduceConfig) -> list[int]:
    """The training seeds of the over-seeds comparison besides the model's own."""
    first = int(_train_config(config.train).seed)
    return list(range(first + 1, first + config.prediction_seeds))


def _seeds(ctx: StageContext) -> dict[str, Any]:
    """TTNPB and no-PB networks of the other training seeds (``prediction_seeds`` - 1 pairs), for the
    evaluation's comparison over seeds; in their own folder, so the train stage's outputs stay as they
    are."""
    from ttnpb.experiments.evaluation import seed_pairs
    from ttnpb.model.checkpoint import load_model

    seeds = _other_seeds(ctx.config)
    if not seeds:
        return {"seeds": []}
    folder = ctx.folder(SEEDS_DIR)
    pairs = seed_pairs(load_model(ctx.run_dir / MODEL), ctx.run_dir / DATASET, folder, seeds,
                       workers=ctx.config.collect.workers, progress=ctx.progress, executor=ctx.executor)
    return {"seeds": seeds, "validation_loss": {str(seed): [pair[0].metadata.get("validation_loss"),
                                                            pair[1].metadata.get("validation_loss")]
                                                for seed, pair in pairs.items()}}


def _evaluate(ctx: StageContext) -> dict[str, Any]:
    from ttnpb.experiments.evaluation import evaluate

    return dict(evaluate(ctx.run_dir / MODEL, ctx.run_dir / DATASET, ctx.folder(EVALUATION_DIR),
                         no_pb_model_path=ctx.run_dir / NO_PB_MODEL, progress=ctx.progress,
                         seeds=ctx.config.prediction_seeds, seed_folder=ctx.run_dir / SEEDS_DIR,
                         workers=ctx.config.collect.workers, executor=ctx.executor))


@dataclass
class _TorchThreadsHeld:
    """How many blocks of this process are inside :func:`_one_torch_thread` now, and torch's thread
    count from before the first of them entered."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    blocks: int = 0
    count_before: int = 0


_TORCH_THREADS = _TorchThreadsHeld()


@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    """Recognition and control run the network on batches of 1 to 5 sequences, where one thread is
    fastest; several threads also spin against each other on a busy machine (an MPC step measured 220 ms
    with one thread and 1.7 s with two on a loaded 2-core machine). A whole replica runs like this, so its
    figures do not depend on where it runs. Torch's thread count belongs to the process, and replicas run
    in threads of one process: the first block to enter sets it to 1 and the last to leave restores it,
    so no replica's computation ever sees another count."""
    import torch

    held = _TORCH_THREADS
    with held.lock:
        if held.blocks == 0:
            held.count_before = torch.get_num_threads()
            torch.set_num_threads(1)
        held.blocks += 1
    try:
        yield
    finally:
        with held.lock:
            held.blocks -= 1
            if held.blocks == 0:
                torch.set_num_threads(held.count_before)


def _recognition(ctx: StageContext) -> dict[str, Any]:
    from ttnpb.experiments.recognition import run_recognition_study

    r: RecognitionSettings = ctx.config.recognition
    with _one_torch_thread():
        return dict(run_recognition_study(ctx.run_dir / MODEL, ctx.folder(RECOGNITION_DIR),
                                          surfaces=tuple(r.surfaces), seeds=r.seeds, steps=r.steps,
                                          change=(r.change_from, r.change_to), change_steps=r.change_steps,
                                          progress=ctx.progress, first_seed=r.first_seed,
                                          executor=ctx.executor))


def _control(ctx: StageContext) -> dict[str, Any]:
    from ttnpb.experiments.control import run_control_study

    c: ControlSettings = ctx.config.control
    with _one_torch_thread():
        return dict(run_control_study(ctx.run_dir / MODEL, ctx.folder(CONTROL_DIR),
                                      surface=c.surface, wrong_surface=c.wrong_surface, tasks=tuple(c.tasks),
                                      controllers=tuple(c.controllers), seeds=c.seeds, steps=c.steps,
                                      warmup=c.warmup, progress=ctx.progress, first_seed=c.first_seed,
                                      executor=ctx.executor, estimator=c.estimator,
                                      encoder_path=None if c.estimator == "paper" else ctx.run_dir / ENCODER))


def _fit_encoder_unit(job: tuple[str, str, str, Any]) -> dict[str, Any]:
    """The encoder fit as a unit of work: (model file, dataset file, encoder file to write, EncoderConfig)
    -> the fit's report. It seeds torch's global generator (the encoder's initial weights), which belongs
    to the process, so it runs in a process of its own, never beside another replica's fit in threads."""
    from ttnpb.model.checkpoint import load_model
    from ttnpb.model.encoder import fit_encoder, save_encoder
    from ttnpb.model.training import read_dataset

    model_path, dataset_path, out_path, encoder_config = job
    fitted, report = fit_encoder(load_model(model_path), read_dataset(dataset_path), encoder_config)
    save_encoder(fitted, out_path)
    return report


def _encoder(ctx: StageContext) -> dict[str, Any]:
    """The PB encoder of the replica's model, fitted on its training set (``ttnpb train-encoder`` with the
    preset's settings), in its own folder: the train stage's ``model/`` stays as that stage wrote it. On
    the run's executor when there is one (a unit of work), else here with one torch thread."""
    settings: EncoderSettings = ctx.config.encoder
    job = (str(ctx.run_dir / MODEL), str(ctx.run_dir / DATASET), str(ctx.path(ENCODER)),
           settings.encoder_config())
    if ctx.executor is not None:
        (report,) = ctx.executor.map(_fit_encoder_unit, [job])
    else:
        with _one_torch_thread():
            report = _fit_encoder_unit(job)
    return {"encoder": ENCODER, **{k: v for k, v in report.items() if k not in _TIMING_METADATA}}


def comparison_surfaces(settings: ComparisonSettings) -> list[Any]:
    """The comparison's unseen surfaces, each as what the simulator will be given (a SurfaceSpec's fields
    for a YAML file, so the stage's key follows the file's content); a bad name or file raises a
    one-line error naming ``comparison.unseen``."""
    from ttnpb.errors import TTNPBError
    from ttnpb.robot.surface import surface_ref

    surfaces = []
    for name in settings.unseen:
        try:
            ref = surface_ref(name)
        except TTNPBError as err:
            raise ConfigError(f"comparison.unseen: {err}") from None
        surfaces.append(name if ref.spec is None or ref.name == name else to_dict(ref.spec))
    return surfaces


def check_surface_files(config: ReproduceConfig) -> None:
    """Read every surface YAML file the config's stages will read (and the shape files of collect's
    ``material@shape``), so that a missing or bad one fails before the first stage, in one line naming its
    key; the comparison's unseen surfaces are read by :func:`comparison_surfaces`."""
    from ttnpb.errors import TTNPBError
    from ttnpb.robot.surface import surface_ref
    from ttnpb.sim.shapes import get_shape

    keys: list[tuple[str, Sequence[str], bool]] = [
        ("collect.surfaces", config.collect.surfaces, True),
        ("recognition.surfaces", config.recognition.surfaces, False),
        ("recognition.change_from", [config.recognition.change_from], False),
        ("recognition.change_to", [config.recognition.change_to], False),
        ("control.surface", [config.control.surface], False),
        ("control.wrong_surface", [config.control.wrong_surface], False),
    ]
    if config.pb_value.enabled:
        keys.append(("pb_value.unseen", config.pb_value.unseen, False))
    if config.comparison.enabled:
        keys += [("comparison.change_from", [config.comparison.change_from], False),
                 ("comparison.change_to", [config.comparison.change_to], False)]
    for where, names, curved in keys:
        for name in names:
            material, shape = _material_and_shape(name, curved)
            try:
                if material.endswith(_YAML):
                    surface_ref(material)
                if shape.endswith(_YAML):
                    get_shape(shape)
            except TTNPBError as err:
                raise ConfigError(f"{where}: {err}") from None


def _comparison(ctx: StageContext) -> dict[str, Any]:
    """The estimators side by side (paper, encoder, hybrid) with the encoder stage's encoder:
    :func:`ttnpb.experiments.recognition.compare_estimators`, the replica's own seeds."""
    from ttnpb.experiments.recognition import compare_estimators

    m: ComparisonSettings = ctx.config.comparison
    if not m.enabled:
        return {"reason": "disabled in the config (comparison.enabled: false)"}
    comparison_surfaces(m)  # a bad surface fails before any run
    with _one_torch_thread():
        return dict(compare_estimators(
            ctx.run_dir / MODEL, ctx.folder(COMPARISON_DIR), encoder_path=ctx.run_dir / ENCODER,
            estimators=tuple(m.estimators), seeds=m.seeds, first_seed=m.first_seed,
            change=(m.change_from, m.change_to), change_at=m.change_at, change_steps=m.change_steps,
            constant_seeds=m.constant_seeds, constant_steps=m.constant_steps, unseen_steps=m.unseen_steps,
            unseen_surfaces=tuple(m.unseen), progress=ctx.progress, executor=ctx.executor))


def _pb_value(ctx: StageContext) -> dict[str, Any]:
    """Cold start on the trained surfaces' trials; one trial per unseen surface (recorded here, its own
    seed stream) for the surface never trained on."""
    from ttnpb.data.collection import collect_dataset
    from ttnpb.data.exploration import trial_seed
    from ttnpb.experiments.pb_value import run_pb_value
    from ttnpb.sim.materials import surface_from_dict

    settings: PBValueSettings = ctx.config.pb_value
    if not settings.enabled:
        return {"cold_start": None, "unseen": None, "reason": "disabled in the config (pb_value.enabled)"}
    surfaces: list[Any] = list(settings.unseen)
    if settings.user_surface:
        surfaces.append(surface_from_dict(USER_SURFACE, "reproduce.USER_SURFACE"))
    unseen = None
    if surfaces:
        unseen = collect_dataset(ctx.path(UNSEEN_DATASET), surfaces, ["large"], settings.steps,
                                 seed=trial_seed(ctx.config.collect.seed, UNSEEN_TRIAL_INDEX),
                                 workers=ctx.config.collect.workers, resume=ctx.resume, progress=ctx.progress,
                                 split="unseen", executor=ctx.executor)
    with _one_torch_thread():
        return dict(run_pb_value(ctx.run_dir / MODEL, ctx.run_dir / NO_PB_MODEL, ctx.run_dir / DATASET,
                                 unseen, ctx.folder(PB_VALUE_DIR),
                                 warmups=tuple(settings.warmups), fit_fraction=settings.fit_fraction))


def _curved_reference_log(config: ReproduceConfig) -> str | None:
    """The control stage's log of the flat sheet's MPC task-1 run (Correct) on the curved stage's seed,
    relative to the replica folder; None where the control stage does not run it."""
    c, s = config.control, config.curved
    if c.surface == s.surface and 1 in c.tasks and "correct" in c.controllers:
        return f"{CONTROL_DIR}/runs/task1_correct_seed{c.first_seed}.npz"
    return None


def _curved(ctx: StageContext) -> dict[str, Any]:
    """Curved surfaces (:func:`ttnpb.experiments.curved.run_curved_study`) on the replica's first control
    seed, the MPC runs as long as the control stage's, its task-1 Correct run on the flat sheet reused as
    the reference; the reason instead where it is disabled or offscreen OpenGL is missing."""
    from ttnpb.experiments.curved import run_curved_study

    settings: CurvedSettings = ctx.config.curved
    if not settings.enabled:
        return {"reason": "disabled in the config (curved.enabled: false)"}
    control: ControlSettings = ctx.config.control
    reference = _curved_reference_log(ctx.config)
    with _one_torch_thread():
        result = dict(run_curved_study(ctx.folder(CURVED_DIR), settings, seed=control.first_seed,
                                       model_path=ctx.run_dir / MODEL, mpc_steps=control.steps,
                                       warmup=control.warmup,
                                       reference_log=None if reference is None else ctx.run_dir / reference,
                                       executor=ctx.executor))
    if "reason" in result and ctx.log is not None:
        ctx.log(f"curved: no figures: {result['reason']}")
    return result


def replica_stages() -> list[Stage]:
    """One replica's stages in order (see the module docstring)."""
    collect_params = ("surfaces", "sigmas", "steps", "seed")  # not workers: the data do not depend on it
    return [
        Stage("collect", _collect, params=lambda c: {k: to_dict(c.collect)[k] for k in collect_params},
              outputs=(DATASET,)),
        Stage("train", _train, params=lambda c: dict(c.train), after=("collect",),
              outputs=(str(Path(MODEL).parent),)),
        Stage("encoder", _encoder, params=lambda c: to_dict(c.encoder), after=("collect", "train"),
              outputs=(ENCODER_DIR,)),
        Stage("seeds", _seeds, params=lambda c: {"train": dict(c.train), "seeds": _other_seeds(c)},
              after=("collect", "train"), outputs=(SEEDS_DIR,)),
        Stage("evaluate", _evaluate, params=lambda c: {"prediction_seeds": c.prediction_seeds},
              after=("collect", "train", "seeds"), outputs=(EVALUATION_DIR,)),
        Stage("recognition", _recognition, params=lambda c: to_dict(c.recognition), after=("train",),
              outputs=(RECOGNITION_DIR,)),
        Stage("comparison", _comparison,
              params=lambda c: {**to_dict(c.comparison), "unseen": comparison_surfaces(c.comparison)},
              after=("train", "encoder"), outputs=(COMPARISON_DIR,)),
        Stage("control", _control, params=lambda c: to_dict(c.control), after=("train", "encoder"),
              outputs=(CONTROL_DIR,)),
        Stage("pb_value", _pb_value,
              params=lambda c: {"pb_value": to_dict(c.pb_value), "seed": c.collect.seed,
                                "user_surface": USER_SURFACE if c.pb_value.user_surface else None},
              after=("collect", "train"), outputs=(PB_VALUE_DIR,)),
        Stage("curved", _curved,
              params=lambda c: {"curved": to_dict(c.curved), "seed": c.control.first_seed,
                                "mpc_steps": c.control.steps, "warmup": c.control.warmup,
                                "reference": _curved_reference_log(c)},
              after=("train", "control"), outputs=(CURVED_DIR,)),
    ]


# --------------------------------------------------------------------------------------------------
# The run folder's stages: the replicas, the picture, the report
# --------------------------------------------------------------------------------------------------


def _replicas(ctx: StageContext) -> dict[str, Any]:
    """The K replica pipelines. Locally: all at once, each in a thread of this process, their units of
    work in one shared pool of ``collect.workers`` processes. On the run's executor (a Ray cluster with
    ``--ray``): as independent units of work, min(K, workers) side by side. Each replica's own stages are
    cached and resumed in its folder."""
    config: ReproduceConfig = ctx.config
    if ctx.executor is None:
        return _replicas_sharing_a_pool(ctx)
    side_by_side, inner = replica_workers(config)
    units = [ReplicaUnit(index=r, run_dir=str(ctx.run_dir / replica_folder(r)),
                         config=replica_config(config, r, workers=inner),
                         progress=ctx.progress and side_by_side == 1,
                         log=_ctx_log(ctx, r) if side_by_side == 1 else None)
             for r in range(config.replicas)]
    done: dict[int, dict[str, Any]] = {}
    for index, summary in ctx.executor.as_completed(run_replica, units):
        done[index] = summary
    return {"replicas": [done[r] for r in range(config.replicas)], "side_by_side": side_by_side,
            "workers_per_replica": inner}


def _replicas_sharing_a_pool(ctx: StageContext) -> dict[str, Any]:
    """Every replica in its own thread, every unit of work in one pool of ``collect.workers`` processes
    (one replica alone: with progress bars, as a single run; one worker: one replica after another).
    The first replica that fails stops the run: its error is raised once the others have stopped too
    (their finished stages stay cached)."""
    from ttnpb.execution import LocalExecutor

    config: ReproduceConfig = ctx.config
    workers, alone = config.collect.workers, config.replicas == 1
    units = [ReplicaUnit(index=r, run_dir=str(ctx.run_dir / replica_folder(r)),
                         config=replica_config(config, r, workers=workers),
                         progress=ctx.progress and alone, log=_ctx_log(ctx, r))
             for r in range(config.replicas)]
    if workers == 1:  # one core: the replicas one after another, every unit in this process
        return {"replicas": [run_replica(unit) for unit in units], "side_by_side": 1,
                "workers_per_replica": 1}
    with LocalExecutor(workers) as pool, \
            concurrent.futures.ThreadPoolExecutor(max_workers=config.replicas,
                                                  thread_name_prefix="ttnpb-replica") as threads:
        futures = [threads.submit(run_replica, unit, pool) for unit in units]
        try:
            concurrent.futures.wait(futures, return_when=concurrent.futures.FIRST_EXCEPTION)
        except BaseException:  # Ctrl-C: the other replicas stop too, each leaving its stages resumable
            pool.stop()
            raise
        failed = [f for f in futures if f.done() and f.exception() is not None]
        if failed:
            pool.stop()
            raise failed[0].exception()  # type: ignore[misc]
        summaries = [future.result() for future in futures]
    return {"replicas": summaries, "side_by_side": config.replicas, "workers_per_replica": workers}


def _ctx_log(ctx: StageContext, replica: int) -> Callable[[str], None]:
    """The run's log with the replica's name in front (for a replica run in this process)."""
    outer = ctx.log or _stderr_line("")
    return lambda line: outer(f"replica {replica}: {line}")


def _render(ctx: StageContext) -> dict[str, Any]:
    """The arm picture in a subprocess per OpenGL backend (MUJOCO_GL is read when mujoco loads): EGL
    (Mesa), then OSMesa. Absent, with the reason, where neither works."""
    from ttnpb.experiments import render

    settings: RenderSettings = ctx.config.render
    if not settings.enabled:
        return {"picture": None, "reason": "disabled in the config (render.enabled: false)"}
    out = ctx.path(ARM_PICTURE)
    reasons = []
    for backend in ("egl", "osmesa"):
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        try:
            done = subprocess.run([sys.executable, "-m", render.__name__, str(out),
                                   render.settings_json(settings)],
                                  env=env, capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:
            reasons.append(f"{backend}: timed out")
            continue
        if done.returncode == 0 and out.is_file():
            return {"picture": ARM_PICTURE, "gl": backend, "reason": None}
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        reasons.append(f"{backend}: {last[:200]}")
    return {"picture": None, "reason": "no offscreen OpenGL for MuJoCo (" + "; ".join(reasons) + "); install "
            "Mesa's EGL (libegl-mesa0) or libosmesa6"}


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _report(ctx: StageContext) -> dict[str, Any]:
    from ttnpb.experiments.report import build_metrics, collect_figures, write_report

    t0 = time.perf_counter()
    replicas = ctx.results["replicas"]["replicas"]
    timing = {name: float(record.seconds or 0.0) for name, record in ctx.records.items()}
    per_replica_s = {str(r["replica"]): {name: stage["seconds"] for name, stage in r["stages"].items()}
                     for r in replicas}
    per_replica_cpu_s = {str(r["replica"]): {name: stage["cpu_seconds"] for name, stage in r["stages"].items()
                                             if stage.get("cpu_seconds") is not None}
                         for r in replicas}
    peaks = [peak_rss_mb(), *(rec.peak_rss_mb or 0.0 for rec in ctx.records.values()),
             *(s["peak_rss_mb"] or 0.0 for r in replicas for s in r["stages"].values())]
    peak_total = max([0.0, *(rec.peak_total_rss_mb or 0.0 for rec in ctx.records.values())])
    figures = collect_figures(ctx.run_dir, replicas, ctx.results.get("render", {}))
    names = [*ctx.records, "report"]
    timing["report"] = time.perf_counter() - t0  # figures drawn; writing the files takes a moment more
    metrics = build_metrics(to_dict(ctx.config), replicas, timing, max(peaks), names,
                            extra={"ttnpb_version": __version__, "created": _now(),
                                   "render": ctx.results.get("render", {})})
    metrics["timing"]["per_replica_s"] = per_replica_s
    if any(per_replica_cpu_s.values()):
        metrics["timing"]["per_replica_cpu_s"] = per_replica_cpu_s
    metrics["resources"]["peak_total_rss_mb"] = peak_total
    paths = write_report(ctx.run_dir, metrics, figures)
    return {name: str(path.relative_to(ctx.run_dir)) for name, path in paths.items()}


def _without_estimates(config: ReproduceConfig) -> dict[str, Any]:
    return {k: v for k, v in to_dict(config).items() if k != "estimates_s"}


def run_stages() -> list[Stage]:
    """The run folder's stages: the replicas, the picture of the arm, the report (module docstring)."""
    return [
        Stage("replicas", _replicas,
              params=lambda c: {k: v for k, v in _without_estimates(c).items() if k != "render"},
              outputs=(), keep_outputs=True),
        Stage("render", _render, params=lambda c: to_dict(c.render), outputs=(RENDER_DIR,)),
        Stage("report", _report, params=_without_estimates, after=("replicas", "render"),
              outputs=("figures", "report.md", "report.html", "metrics.json", "metrics.schema.json")),
    ]


def _replica_outputs(config: ReproduceConfig) -> tuple[str, ...]:
    return tuple(replica_folder(r) for r in range(config.replicas))


def check_reproduce_config(config: ReproduceConfig) -> None:
    """What :func:`reproduce` checks before its first stage, beyond the config's own checks: a bad
    training field, a missing or bad surface file, a comparison surface that does not exist fail now, in
    one line, not after the collection."""
    _train_config(config.train)
    check_surface_files(config)
    if config.comparison.enabled:
        comparison_surfaces(config.comparison)


def reproduce(out: str | Path, config: ReproduceConfig | None = None, *, progress: bool = True,
              log: Callable[[str], None] | None = None, executor: Any = None) -> PipelineResult:
    """Run the whole study into ``out`` (cached, resumable): the replicas, the picture, the report.
    ``executor``: where the replicas run (default: ``collect.workers`` local processes)."""
    config = config or PRESETS["full"]
    check_reproduce_config(config)
    stages = run_stages()
    stages[0] = dataclasses.replace(stages[0], outputs=_replica_outputs(config))
    side_by_side, _ = replica_workers(config)
    per_replica = sum(float(config.estimates_s.get(s.name, 1.0)) for s in replica_stages())
    estimates = {**config.estimates_s,
                 "replicas": per_replica * -(-config.replicas // side_by_side)}  # rounds of side-by-side
    return run_pipeline(stages, out, config, progress=progress, estimates_s=estimates, log=log,
                        executor=executor)
