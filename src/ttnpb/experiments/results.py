"""The reproduction's results as typed models: one definition of each figure that ``metrics.json`` holds.

``metrics.json`` is written from :class:`Metrics` (``model_dump(mode="json")``), read back through it
(:func:`parse_metrics`), and its JSON schema (``metrics.schema.json``, :func:`metrics_schema`) is generated
from it. The models pin what the report relies on and let every other key through unchanged (``extra =
"allow"``), so a run's metrics.json keeps exactly the keys and values its stages produced.

What the models check:

- each figure the report reads is a finite number (a NaN is written as null and then fails by name), each
  name a non-empty string, each verdict ``true``, ``false`` or ``null`` (not checked);
- the sections are complete for the run's config (:meth:`Metrics.complete_for_config`): every trained
  surface has its 4-step prediction errors, every recognition surface its ``correct_fraction`` (null only
  for an untrained surface without an expected neighbour) and ``nearest``, every task every controller's
  E_ave, every estimator of an enabled comparison its change of surface (and, with a detector, its false
  alarms), an enabled curved section its wiped shapes and aims (or the reason it has none), every stage
  its time; K replicas give K ``per_replica`` entries and K verdicts per claim.

A problem is reported as one line naming its field path, e.g. ``missing control.task1.basic.mean`` or
``pb_map.silhouette = None: expected a finite number`` (:func:`schema_errors`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ModelWrapValidatorHandler,
    PlainValidator,
    PrivateAttr,
    SerializerFunctionWrapHandler,
    ValidationError,
    WithJsonSchema,
    model_serializer,
    model_validator,
)
from pydantic_core import PydanticCustomError

from ttnpb.errors import TTNPBError

METRICS_SCHEMA_VERSION = 1
PREDICTION_KEYS = ("ttnpb_4step", "no_pb_4step", "persistence_4step")  # required per trained surface


class ReportError(TTNPBError, ValueError):
    """metrics.json does not match the schema; the message lists every missing or bad key."""


# --------------------------------------------------------------------------------------------------
# Value types (each validator returns its input unchanged: an int stays an int, so a round trip through
# the models gives the same JSON values)
# --------------------------------------------------------------------------------------------------


def _finite_number(value: Any) -> int | float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise PydanticCustomError("finite_number", "expected a finite number")
    return value


def _non_empty_string(value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise PydanticCustomError("non_empty_string", "expected a non-empty string")
    return value


def _verdict(value: Any) -> bool | None:
    if value is not None and not isinstance(value, bool):
        raise PydanticCustomError("verdict", "expected true, false or null (not checked)")
    return value


def _count(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise PydanticCustomError("count", "expected a non-negative integer")
    return value


def _positive_count(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise PydanticCustomError("positive_count", "expected a positive integer")
    return value


Number = Annotated[int | float, PlainValidator(_finite_number), WithJsonSchema({"type": "number"})]
"""A finite number (not a bool, not NaN or ±inf)."""
Name = Annotated[str, PlainValidator(_non_empty_string), WithJsonSchema({"type": "string", "minLength": 1})]
Verdict = Annotated[bool | None, PlainValidator(_verdict),
                    WithJsonSchema({"type": ["boolean", "null"],
                                    "description": "true: holds, false: does not, null: not checked"})]
Count = Annotated[int, PlainValidator(_count), WithJsonSchema({"type": "integer", "minimum": 0})]
PositiveCount = Annotated[int, PlainValidator(_positive_count), WithJsonSchema({"type": "integer",
                                                                                "minimum": 1})]


class _Section(BaseModel):
    """A section of metrics.json: the keys named here are checked, any other key is kept as it is, and
    the keys are written back in the order they were read (so a round trip gives the same file)."""

    model_config = ConfigDict(extra="allow")
    _key_order: tuple[str, ...] = PrivateAttr(default=())

    @model_validator(mode="wrap")
    @classmethod
    def _remember_key_order(cls, data: Any, handler: ModelWrapValidatorHandler[Any]) -> Any:
        model = handler(data)
        if isinstance(data, Mapping):
            model._key_order = tuple(data)
        return model

    @model_serializer(mode="wrap")
    def _in_key_order(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out = handler(self)
        first = [k for k in self._key_order if k in out]
        return {**{k: out[k] for k in first}, **{k: v for k, v in out.items() if k not in self._key_order}}


# --------------------------------------------------------------------------------------------------
# The run's config (only what decides which figures must be there)
# --------------------------------------------------------------------------------------------------


class SurfacesConfig(_Section):
    surfaces: list[str]


class ControlConfig(_Section):
    tasks: list[int]
    controllers: list[str]


class ComparisonConfig(_Section):
    enabled: bool = True
    estimators: list[str] = []


class CurvedConfig(_Section):
    enabled: bool = True
    shapes: list[str] = []


class RunConfig(_Section):
    """The preset as run (``to_dict`` of the reproduction's config); its other keys are kept as they are."""

    preset: str | None = None
    collect: SurfacesConfig
    recognition: SurfacesConfig
    control: ControlConfig
    comparison: ComparisonConfig | None = None
    curved: CurvedConfig | None = None


# --------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------


class PBMap(_Section):
    """The trained PBs in the plane of their first two principal components."""

    nn_same_surface: Number  # fraction of trials whose nearest trained PB is of the same surface
    silhouette: Number  # silhouette of the PBs grouped by surface
    pc1_order: list[str] | None = None  # surfaces (or trials) in order along PC1
    pc2_order: list[str] | None = None
    pc1_friction_spearman: Number | None = None
    pc2_softness_spearman: Number | None = None  # rank correlation of PC2 with the surfaces' softness


class PredictionErrors(_Section):
    """One surface's prediction error on held-out steps [``prediction_units``]: TTNPB, the same network
    without PB and persistence (F_{t+k} = F_t), 1 and 4 steps ahead."""

    ttnpb_1step: Number | None = None
    no_pb_1step: Number | None = None
    persistence_1step: Number | None = None
    ttnpb_4step: Number | None = None
    no_pb_4step: Number | None = None
    persistence_4step: Number | None = None


class PredictionOverSeeds(_Section):
    """The prediction errors over training seeds (each seed trains both networks)."""

    seeds: list[int] = []
    horizon: int | None = None
    mean: dict[str, PredictionErrors] = {}
    std: dict[str, PredictionErrors] = {}
    ttnpb_wins: dict[str, Count] = {}  # seeds where TTNPB beat the no-PB network, per surface


class RecognitionResult(_Section):
    """Where the online PB ends after random motion on one surface."""

    correct_fraction: Number | None = None  # runs that end nearest the expected trained PB
    nearest: Name | None = None  # the trained surface most often nearest at the end
    nearest_counts: dict[str, Count] | None = None  # runs ending nearest each trained surface
    trained: bool | None = None
    correct_means: str | None = None  # what counts as correct when it is not the surface's own PB


class SurfaceChange(_Section):
    """A change of surface in the middle of a run."""

    from_: str | None = Field(None, alias="from")
    to: str | None = None
    change_at: int | None = None
    steps_to_switch: Number | None = None  # until the online PB is nearest the new surface for good
    switched_fraction: Number | None = None

    model_config = ConfigDict(extra="allow", populate_by_name=True)


class Recognition(_Section):
    """Online recognition: one :class:`RecognitionResult` per surface (the extra keys), the change of
    surface and the stage's settings."""

    __pydantic_extra__: dict[str, RecognitionResult] = Field(init=False)
    surface_change: SurfaceChange | None = None
    settings: dict[str, Any] | None = None

    def surfaces(self) -> dict[str, RecognitionResult]:
        return dict(self.__pydantic_extra__ or {})


class ControllerRuns(_Section):
    """E_ave of one controller on one task, over seeds (and replicas x seeds in the pooled table); L_ave,
    the task's loss on the measured forces (what the planner minimises), likewise; each run's mean u."""

    mean: Number
    std: Number  # ddof 0
    per_seed: list[Number | None] | None = None
    per_replica_mean: list[Number | None] | None = None
    loss_mean: Number | None = None
    loss_std: Number | None = None  # ddof 0
    loss_per_seed: list[Number | None] | None = None
    loss_per_replica_mean: list[Number | None] | None = None
    median_per_seed: list[Number | None] | None = None  # E of each run's median frame
    input_per_seed: list[list[Number]] | None = None  # (seeds, 3): mean (τ_ref_roll, τ_ref_pitch, f_ref_z)


class ControlTable(_Section):
    """The control table: ``task<k>`` (extra keys) -> controller -> :class:`ControllerRuns`."""

    __pydantic_extra__: dict[str, dict[str, ControllerRuns]] = Field(init=False)
    settings: dict[str, Any] | None = None

    def tasks(self) -> dict[str, dict[str, ControllerRuns]]:
        """The task tables, in task order."""
        extra = self.__pydantic_extra__ or {}
        return {k: extra[k] for k in sorted(extra) if k.startswith("task")}


class EstimatorSwitch(_Section):
    """A change of surface mid-run: steps until the online PB is nearest the new surface for good."""

    from_: str | None = Field(None, alias="from")
    to: str | None = None
    per_seed: list[Count | None]  # null: never switched
    median: Number | None = None  # over the seeds that switched; null: none did
    switched: Count
    seeds: Count
    within_10: Count  # seeds that switched within 10 steps

    model_config = ConfigDict(extra="allow", populate_by_name=True)


class FinalDistance(_Section):
    """On a trained surface: the mean final distance of the online PB to its trained PB, and the fraction
    of runs that end nearest it."""

    distance: Number
    nearest_own: Number
    runs: PositiveCount | None = None


class EstimatorFigures(_Section):
    """One estimator of the comparison (:func:`~ttnpb.experiments.recognition.compare_estimators`)."""

    switch: EstimatorSwitch | None = None
    false_alarms: dict[str, list[Count]] | None = None  # per constant surface, per run; null: no detector
    false_alarms_total: Count | None = None
    final_distance: dict[str, FinalDistance] = {}
    unseen: dict[str, dict[str, Any]] = {}


class EstimatorComparison(_Section):
    """The online estimators side by side: one :class:`EstimatorFigures` per estimator (the extra keys),
    pooled over the replicas' runs, and the settings."""

    __pydantic_extra__: dict[str, EstimatorFigures] = Field(init=False)
    settings: dict[str, Any] | None = None

    def estimators(self) -> dict[str, EstimatorFigures]:
        return dict(self.__pydantic_extra__ or {})


class PBValue(_Section):
    """Where the PB matters: cold start and a surface never trained on (:mod:`ttnpb.experiments.pb_value`),
    or the reason the stage did not run."""

    cold_start: dict[str, Any] | None = None
    unseen: dict[str, Any] | None = None
    reason: str | None = None


class CurvedRun(_Section):
    """One wipe of a sheet (:func:`ttnpb.experiments.curved.contact_figures`): the share of steps in contact
    after the first contact, the spread of F^ave_z after it (null: never in contact), the largest taxel
    F_z [sensor unit], the safety stop (null: none) and, for the MPC, task 1's E_ave."""

    steps: Count | None = None
    stopped: str | None = None
    contact_share: Number
    fz_std: Number | None = None
    max_taxel_fz: Number
    e_ave: Number | None = None


class CurvedFit(_Section):
    """The point-cloud fit against the true surface on the wiping path."""

    height_max_mm: Number
    height_rms_mm: Number
    normal_max_deg: Number
    normal_rms_deg: Number
    samples: Count | None = None


class CurvedShape(_Section):
    fit: CurvedFit
    runs: dict[str, CurvedRun]  # basic_follow, basic_flat_path, mpc_follow, mpc_flat_path


class CurvedReplica(_Section):
    """One replica's curved-surface figures (its seed), or the reason it has none."""

    reason: str | None = None
    seed: int | None = None
    shapes: dict[str, CurvedShape] | None = None
    reference: CurvedRun | None = None  # the flat sheet, MPC task 1, same seed


class Range(_Section):
    """A figure over replicas: its smallest, largest and mean value (nulls left out) and each replica's."""

    min: Number | None = None
    max: Number | None = None
    mean: Number | None = None
    per_replica: list[Number | None] = []


class PooledCurvedRun(_Section):
    contact_share: Range
    fz_std: Range | None = None
    max_taxel_fz: Range
    e_ave: Range | None = None
    stopped: Count  # runs that stopped on a safety limit
    runs: Count


class PooledCurvedShape(_Section):
    fit: dict[str, Range]
    runs: dict[str, PooledCurvedRun]


class CurvedAim(_Section):
    """An aim of the curved-surface work judged in each replica and over them."""

    key: str = ""
    aim: Name
    rule: str
    measured: str
    holds: Verdict
    holds_in: Count
    per_replica: list[ReplicaVerdict]


class CurvedPooled(_Section):
    """The curved-surface figures over replicas (:func:`ttnpb.experiments.curved.pool_curved`), or the
    reason there are none."""

    reason: str | None = None
    replicas: PositiveCount | None = None
    seeds: list[int | None] = []
    shapes: dict[str, PooledCurvedShape] = {}
    reference: PooledCurvedRun | None = None
    aims: list[CurvedAim] = []


class Timing(_Section):
    """Wall-clock time [s]: ``<stage>_s`` per stage (extra keys), their total, and each replica's; each
    replica's CPU time [s] per stage (its thread and the pool processes that ran its units), which unlike
    the wall time does not count a unit's wait in the shared pool's queue."""

    __pydantic_extra__: dict[str, Number] = Field(init=False)
    total_s: Number
    per_replica_s: dict[str, dict[str, Number]] | None = None
    per_replica_cpu_s: dict[str, dict[str, Number]] | None = None

    def stages(self) -> dict[str, int | float]:
        return dict(self.__pydantic_extra__ or {})


class Machine(_Section):
    """The machine a run's figures came from (``report.machine_facts``); another CPU type's round-off
    gives other figures."""

    cpu: str  # the CPU's name (with family and model on x86 Linux)
    torch_cpu_capability: str  # the vector instructions torch's kernels use: AVX2, AVX512, ...


class Resources(_Section):
    peak_rss_mb: Number  # the largest resident memory of the run's processes [MiB]
    cpus_available: int | None = None
    peak_total_rss_mb: Number | None = None  # all processes of the run together [MiB]
    machine: Machine | None = None  # absent from the runs of versions that did not record it


# --------------------------------------------------------------------------------------------------
# Claims
# --------------------------------------------------------------------------------------------------


class ReplicaClaim(_Section):
    """One claim judged on one replica's figures (:class:`ttnpb.experiments.report.Claim`)."""

    key: str = ""
    topic: Name
    paper: str  # what the paper found
    measured: str  # this replica's figures
    holds: Verdict
    rule: str  # what counts as "holds"


class ReplicaVerdict(_Section):
    replica: Count
    measured: str
    holds: Verdict


class Comparison(_Section):
    """A paired comparison over replicas x seeds (:class:`ttnpb.experiments.verdicts.PairedComparison`)."""

    label: str
    mean_difference: Number | None = None
    pairs: Count
    interval: list[Number] | None = None  # the bootstrap interval of the mean difference
    confidence: Number | None = None
    beyond_spread: bool | None = None
    differences: list[Number] = []


class ClaimOverReplicas(_Section):
    """A claim judged over K replicas (:class:`ttnpb.experiments.verdicts.ReplicatedClaim`)."""

    key: str = ""
    topic: Name
    paper: str
    measured: str
    holds: Verdict
    holds_in: Count  # replicas in which it holds
    replicas: PositiveCount | None = None
    rule: str
    per_replica: list[ReplicaVerdict]
    comparisons: list[Comparison] = []


class ReplicaSeeds(_Section):
    collect: int | None = None
    train: list[int] = []
    recognition: list[int] = []
    control: list[int] = []


class ReplicaFigures(_Section):
    """One replica: its seeds, claims and figures (its figure sections are kept as they are: a replica's
    figure may be null where the mean over replicas is not)."""

    replica: Count
    folder: str = ""
    seeds: ReplicaSeeds = ReplicaSeeds()
    claims: list[ReplicaClaim] = []
    curved: CurvedReplica | None = None


# --------------------------------------------------------------------------------------------------
# metrics.json
# --------------------------------------------------------------------------------------------------


class Metrics(_Section):
    """metrics.json: the figures over replicas, each replica's, the claims, and the run's time and memory."""

    schema_version: Literal[1]  # METRICS_SCHEMA_VERSION
    replicas: PositiveCount
    stages: list[str] = []
    pb_map: PBMap
    prediction: dict[str, PredictionErrors] = {}
    prediction_units: str | None = None
    prediction_seeds: PredictionOverSeeds | None = None
    summary_change_r2: dict[str, Any] | None = None
    recognition: Recognition = Recognition()
    control: ControlTable = ControlTable()
    pb_value: PBValue | None = None
    estimator_comparison: EstimatorComparison | None = None
    curved: CurvedPooled | None = None
    timing: Timing
    resources: Resources
    config: RunConfig
    spread_rule: str | None = None
    per_replica: list[ReplicaFigures]
    claims: list[ClaimOverReplicas]

    @model_validator(mode="after")
    def complete_for_config(self) -> Metrics:
        """Every figure the run's config calls for is there (see the module docstring)."""
        problems: list[str] = []

        def number(path: str, value: Any, present: bool) -> None:
            if not present:
                problems.append(f"missing {path}")
            elif value is None:
                problems.append(f"{path} = None: expected a finite number")

        for surface in self.config.collect.surfaces:
            row = self.prediction.get(surface)
            for key in PREDICTION_KEYS:
                present = row is not None and key in row.model_fields_set
                number(f"prediction.{surface}.{key}", getattr(row, key, None), present)
        recognised = self.recognition.surfaces()
        for surface in self.config.recognition.surfaces:
            entry = recognised.get(surface)
            present = entry is not None and "correct_fraction" in entry.model_fields_set
            untrained = entry is not None and entry.trained is False
            if not (untrained and present and entry.correct_fraction is None):
                number(f"recognition.{surface}.correct_fraction",
                       entry.correct_fraction if entry else None, present)
            if entry is None or entry.nearest is None:
                problems.append(f"missing recognition.{surface}.nearest")
        tasks = self.control.tasks()
        for task in self.config.control.tasks:
            for controller in self.config.control.controllers:
                if controller not in tasks.get(f"task{task}", {}):
                    problems += [f"missing control.task{task}.{controller}.mean",
                                 f"missing control.task{task}.{controller}.std"]
        wanted = self.config.comparison
        if wanted is not None and wanted.enabled:
            compared = self.estimator_comparison.estimators() if self.estimator_comparison else {}
            for estimator in wanted.estimators:
                entry = compared.get(estimator)
                if entry is None or entry.switch is None:
                    problems.append(f"missing estimator_comparison.{estimator}.switch")
                if estimator != "paper" and (entry is None or entry.false_alarms_total is None):
                    problems.append(f"missing estimator_comparison.{estimator}.false_alarms_total")
        curved = self.config.curved
        if curved is not None and curved.enabled:
            if self.curved is None:
                problems.append("missing curved")
            elif self.curved.reason is None:
                problems += [f"missing curved.shapes.{shape}" for shape in curved.shapes
                             if shape not in self.curved.shapes]
                if not self.curved.aims:
                    problems.append("missing curved.aims")
        stage_times = self.timing.stages()
        problems += [f"missing timing.{stage}_s" for stage in self.stages if f"{stage}_s" not in stage_times]
        if len(self.per_replica) != self.replicas:
            problems.append(f"per_replica: expected a list of {self.replicas} replicas' figures")
        problems += [f"claims[{i}].per_replica: expected {self.replicas} verdicts"
                     for i, claim in enumerate(self.claims) if len(claim.per_replica) != self.replicas]
        if problems:
            raise PydanticCustomError("incomplete", "{problems}", {"problems": problems})
        return self

    def as_json(self) -> dict[str, Any]:
        """metrics.json's content: exactly the keys and values the models were given."""
        return self.model_dump(mode="json", by_alias=True, exclude_unset=True)


def metrics_schema() -> dict[str, Any]:
    """The JSON schema of metrics.json, generated from :class:`Metrics` (the completeness rules that
    depend on the run's config are checked by the model, not expressible in the schema)."""
    schema = Metrics.model_json_schema(by_alias=True)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "ttnpb reproduction metrics.json"
    return schema


def _path(loc: tuple[int | str, ...]) -> str:
    text = ""
    for part in loc:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text


def _messages(error: ValidationError) -> list[str]:
    messages: list[str] = []
    for item in error.errors(include_url=False):
        path, kind = _path(item["loc"]), item["type"]
        if kind == "incomplete":
            messages += item["ctx"]["problems"]
        elif kind == "missing":
            messages.append(f"missing {path}")
        elif kind in ("finite_number", "non_empty_string", "verdict", "count", "positive_count",
                      "literal_error"):
            messages.append(f"{path} = {item['input']!r}: {item['msg'][0].lower()}{item['msg'][1:]}")
        else:
            messages.append(f"{path}: {item['msg'][0].lower()}{item['msg'][1:]}")
    return messages


def schema_errors(data: Any) -> list[str]:
    """Every way ``data`` breaks the models, one line each naming the field path (empty when valid)."""
    if not isinstance(data, Mapping):
        return [f"metrics is {type(data).__name__}, expected a mapping"]
    try:
        Metrics.model_validate(data)
    except ValidationError as err:
        return _messages(err)
    return []


def parse_metrics(data: Any, where: str = "metrics.json") -> Metrics:
    """``data`` as :class:`Metrics`; :class:`ReportError` names every problem (the first 12) in one line."""
    if not isinstance(data, Mapping):
        raise ReportError(f"{where} does not match the schema: metrics is {type(data).__name__}, "
                          "expected a mapping")
    try:
        return Metrics.model_validate(data)
    except ValidationError as err:
        errors = _messages(err)
    shown = "; ".join(errors[:12]) + (f"; and {len(errors) - 12} more" if len(errors) > 12 else "")
    raise ReportError(f"{where} does not match the schema: {shown}")
