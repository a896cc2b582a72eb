"""Curved surfaces, measured: the depth-camera fit and the surface-following path against the flat one.

For each wiped shape (:class:`CurvedSettings`, by default the cylinder and the wave sheet, Foam): the
simulated depth camera scans the sheet (its noise drawn from the run's seed), the surface is fitted from
the point cloud and its height and normal errors are measured on the wiping path; then Foam on that
shape is wiped four times, with the Basic input and with the MPC on task 1 (by default flat Foam's
trained PB; ``curved_pb`` of :func:`run_curved_study`: the curved sheet's own, or any PB), each once along
the fitted surface (:class:`ttnpb.control.surface_path.SurfacePath`) and once along the flat-plane path.
The flat sheet of the same material, MPC task 1 on the same seed, is the reference of E_ave; the
reproduction takes that run from its control stage (the same call, so one definition).

Per run (:func:`contact_figures`): the share of steps in contact after the first contact, the safety
stop (if any), the spread of F^ave_z after contact, the largest taxel F_z; for the MPC also E_ave.

:func:`run_curved_study` computes one seed's figures (the reproduction's ``curved`` stage, one seed per
replica, and ``benchmarks/bench_curved.py``, several seeds); :func:`pool_curved` gives their ranges over
replicas and judges the aims (:func:`curved_aims`). Rendering needs offscreen OpenGL (EGL or OSMesa);
without it the study returns the reason instead of figures.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ttnpb.config import ConfigError, check_field_types

__all__ = ["CONTACT_SHARE_MIN", "E_AVE_RATIO_MAX", "HEIGHT_ERROR_MAX_MM", "NORMAL_ERROR_MAX_DEG", "RUN_KEYS",
           "CurvedSettings", "contact_figures", "curved_aims", "pool_curved", "run_curved_study"]

# The aims of the curved-surface work (on the cylinder and the wave sheet, Foam, every seed)
CONTACT_SHARE_MIN = 0.98  # the surface-following MPC keeps contact on at least this share of steps
E_AVE_RATIO_MAX = 1.3  # ... and its task-1 E_ave is at most this times its flat-Foam value
HEIGHT_ERROR_MAX_MM = 1.0  # the point-cloud fit on the path: height error below this [mm]
NORMAL_ERROR_MAX_DEG = 2.0  # ... and normal error below this [deg]
FZ_STD_SKIP_STEPS = 10  # [steps] after the first contact left out of F^ave_z's spread (the landing)

# the four runs per shape: (input, path)
RUN_KEYS = ("basic_follow", "basic_flat_path", "mpc_follow", "mpc_flat_path")
RUN_LABELS = {"basic_follow": ("Basic", "along the surface"), "basic_flat_path": ("Basic", "flat plane"),
              "mpc_follow": ("MPC", "along the surface"), "mpc_flat_path": ("MPC", "flat plane")}
FIGURE_METRICS = ("contact_share", "fz_std", "max_taxel_fz", "e_ave")
FIT_METRICS = ("height_max_mm", "height_rms_mm", "normal_max_deg", "normal_rms_deg")
UNITS_LOG = "units.jsonl"  # in the study's folder: each finished job's figures (what a rerun reuses)


def _shape_names() -> tuple[str, ...]:
    from ttnpb.sim.shapes import SHAPE_PRESETS

    return tuple(SHAPE_PRESETS)


@dataclass(frozen=True)
class CurvedSettings:
    """The reproduction's curved-surface section (the ``curved`` stage of each replica).

    The MPC runs take ``control.steps`` and ``control.warmup`` and the replica's first control seed, so
    the flat reference is the control stage's own task-1 Correct run on that seed."""

    enabled: bool = True
    surface: str = "foam"  # the material on every shape (must be trained: the MPC uses its PB)
    shapes: tuple[str, ...] = ("cylinder", "wave")  # shape presets fitted and wiped
    pictures: tuple[str, ...] = ("cylinder", "bowl", "wave", "tilted")  # shape presets pictured
    basic_steps: int = 200  # control steps of each Basic run

    def __post_init__(self) -> None:
        check_field_types(self, "curved")
        presets = _shape_names()
        for where, names in (("curved.shapes", self.shapes), ("curved.pictures", self.pictures)):
            if len(names) == 0:
                raise ConfigError(f"{where} = []: expected at least one shape preset")
            if len(set(names)) != len(names):
                raise ConfigError(f"{where} = {list(names)!r}: values repeat")
            bad = [n for n in names if n not in presets]
            if bad:
                raise ConfigError(f"{where} = {list(names)!r}: unknown {bad}; valid shape presets are "
                                  f"{list(presets)}")
        if self.basic_steps <= 0:  # an integer: check_field_types
            raise ConfigError(f"curved.basic_steps = {self.basic_steps!r}: expected a positive integer")
        if not self.surface:
            raise ConfigError(f"curved.surface = {self.surface!r}: expected a trained surface's name")


# --------------------------------------------------------------------------------------------------
# One run's figures
# --------------------------------------------------------------------------------------------------


def contact_figures(forces: Any, threshold: float) -> dict[str, float | None]:
    """forces (T, 24, 3) [sensor unit] -> the share of steps with F^ave_z > ``threshold`` from the first
    such step on, the std of F^ave_z after the first :data:`FZ_STD_SKIP_STEPS` of them (None without
    contact) and the largest taxel F_z."""
    import numpy as np

    forces = np.asarray(forces)
    mean_fz = forces[:, :, 2].mean(axis=1)  # (T,) F^ave_z
    largest = float(forces[:, :, 2].max())
    touching = np.nonzero(mean_fz > threshold)[0]
    if len(touching) == 0:
        return {"contact_share": 0.0, "fz_std": None, "max_taxel_fz": largest}
    after = mean_fz[touching[0]:]
    spread = after[FZ_STD_SKIP_STEPS:]
    return {"contact_share": float(np.mean(after > threshold)),
            "fz_std": float(np.std(spread)) if len(spread) else None, "max_taxel_fz": largest}


def _control_run_figures(run: Any, threshold: float) -> dict[str, Any]:
    """A :class:`ttnpb.experiments.control.ControlRun`'s figures."""
    return {"steps": len(run.errors), "stopped": run.stopped, "e_ave": float(run.e_ave),
            **contact_figures(run.forces, threshold)}


def control_log_figures(path: str | Path, threshold: float) -> dict[str, Any]:
    """The figures of a run log written by :meth:`ttnpb.experiments.control.ControlRun.save`."""
    import numpy as np

    with np.load(path) as log:
        forces = np.asarray(log["forces"])  # (T, 24, 3)
        attrs = json.loads(str(log["attrs"]))
    return {"steps": len(forces), "stopped": attrs.get("stopped"), "e_ave": float(attrs["e_ave"]),
            **contact_figures(forces, threshold)}


# --------------------------------------------------------------------------------------------------
# The study: one unit of work per shape
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ShapeJob:
    """One shape of the study as a unit of work: scan (and, with ``wipe``, fit and the four runs)."""

    shape: str
    surface: str
    seed: int
    out_dir: str  # this shape's folder: depth.npy, surface.npz, run logs
    wipe: bool  # False: the depth scan only (a picture)
    basic_steps: int = 0
    mpc_steps: int = 0
    warmup: int = 0
    model_path: str | None = None  # None: no MPC runs
    curved_pb: str = "flat"  # the PB of the MPC on the curved sheet: see :func:`curved_pb_choice`


def _shape_unit(job: ShapeJob) -> dict[str, Any]:
    """Scan ``job.shape`` and, with ``job.wipe``, fit it and wipe it four times; the figures, or
    ``{"render_error": ...}`` where no offscreen OpenGL could render the scan."""
    import numpy as np

    from ttnpb.config import WipeConfig
    from ttnpb.control.loop import ConstantInput, run_wipe
    from ttnpb.control.surface_path import SurfacePath
    from ttnpb.perception import RenderError, fit_errors, fit_surface, path_footprint, scan_surface
    from ttnpb.robot.sim import SimRobot
    from ttnpb.sim.config import SimConfig
    from ttnpb.sim.materials import get_surface
    from ttnpb.sim.model_builder import place_shape
    from ttnpb.sim.shapes import get_shape

    out = Path(job.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shape = get_shape(job.shape)
    try:
        depth, points = scan_surface(job.surface, shape, seed=job.seed)
    except RenderError as err:
        return {"render_error": str(err)}
    np.save(out / "depth.npy", depth.astype(np.float32))  # (H, W) [mm], NaN: no return
    if not job.wipe:
        return {}
    wipe = WipeConfig()
    threshold = wipe.safety.contact_threshold
    fitted = fit_surface(points, path_footprint(wipe.path))
    fitted.save(out / "surface.npz")
    truth = place_shape(SimConfig(), get_surface(job.surface), shape)
    result: dict[str, Any] = {"fit": fit_errors(fitted, truth, wipe.path).as_dict(), "runs": {}}
    follow = SurfacePath(fitted)
    model = None
    if job.model_path is not None:
        from ttnpb.experiments.recognition import cached_model

        model = cached_model(job.model_path)
    for label, surface_path in (("follow", follow), ("flat_path", None)):
        with SimRobot(job.surface, shape=shape, wipe=wipe) as robot:
            basic = run_wipe(robot, ConstantInput(), job.basic_steps, wipe, seed=job.seed,
                             surface_path=surface_path)
        forces = np.stack([r.forces for r in basic.records])  # (T, 24, 3)
        np.save(out / f"basic_{label}_forces.npy", forces.astype(np.float32))
        result["runs"][f"basic_{label}"] = {
            "steps": basic.steps, "stopped": None if basic.violation is None else str(basic.violation.limit),
            **contact_figures(forces, threshold)}
        if model is not None:
            controller, pb_surface = curved_pb_choice(job.curved_pb, job.surface, job.shape)
            run = mpc_run(model, job.surface, job.mpc_steps, job.seed, job.warmup, shape, surface_path,
                          controller=controller, pb_surface=pb_surface)
            run.save(out / f"mpc_{label}.npz")
            result["runs"][f"mpc_{label}"] = _control_run_figures(run, threshold)
    return result


def mpc_run(model: Any, surface: str, steps: int, seed: int, warmup: int, shape: Any = None,
            surface_path: Any = None, *, controller: str = "correct", pb_surface: str | None = None) -> Any:
    """The MPC on task 1 with ``surface``'s trained PB (the control stage's Correct run on the flat
    sheet when ``shape`` is None); ``controller``/``pb_surface`` as :func:`ttnpb.experiments.control.
    run_control` takes them choose another PB."""
    from ttnpb.experiments.control import run_control

    return run_control(model, surface, 1, controller, steps=steps, seed=seed, warmup=warmup, shape=shape,
                       surface_path=surface_path, pb_surface=pb_surface)


CURVED_PB_CHOICES = ("flat", "own")  # named choices of curved_pb; anything else is a PB spec


def curved_pb_choice(curved_pb: str, surface: str, shape: str) -> tuple[str, str | None]:
    """The MPC's PB on ``surface`` curved to ``shape`` as run_control's (controller, pb_surface):
    ``"flat"`` the flat sheet's trained PB (the default, what the reproduction runs), ``"own"`` the curved
    sheet's own trained PB (``surface@shape``, which the model must have been trained on), otherwise a
    PB spec of :func:`ttnpb.planning.policies.resolve_pb` (``x,y`` or a trained surface's name)."""
    if curved_pb == "flat":
        return "correct", surface
    if curved_pb == "own":
        return "correct", f"{surface}@{shape}"
    return curved_pb, None


def check_curved_pb(model_path: str, curved_pb: str, surface: str, shapes: Sequence[str]) -> None:
    """Fail with one line, before any run, where the model has no PB for ``curved_pb`` on a shape."""
    from ttnpb.experiments.recognition import cached_model
    from ttnpb.planning.policies import resolve_pb

    model = cached_model(model_path)
    for shape in shapes:
        controller, pb_surface = curved_pb_choice(curved_pb, surface, shape)
        if curved_pb == "own" and pb_surface not in model.surfaces:
            raise ConfigError(f"curved PB 'own': {model_path} has no trained PB for {pb_surface!r} (it was "
                              f"trained on {', '.join(model.surfaces)}); train on that sheet "
                              "(scripts/pb_map_shapes.py) or give a PB as x,y")
        pb = resolve_pb(model, controller, pb_surface)
        if pb is None or isinstance(pb, str):
            raise ConfigError(f"curved PB {curved_pb!r}: expected flat, own, x,y or a trained surface "
                              "(a fixed PB, not basic or online)")


@dataclass(frozen=True)
class ReferenceJob:
    """The flat sheet's MPC task-1 run as a unit of work (where no control stage logged it)."""

    model_path: str
    surface: str
    steps: int
    seed: int
    warmup: int
    log_path: str


def _reference_unit(job: ReferenceJob) -> dict[str, Any]:
    from ttnpb.config import WipeConfig
    from ttnpb.experiments.recognition import cached_model

    run = mpc_run(cached_model(job.model_path), job.surface, job.steps, job.seed, job.warmup)
    run.save(job.log_path)
    return _control_run_figures(run, WipeConfig().safety.contact_threshold)


def run_curved_study(out_dir: str | Path, settings: CurvedSettings | None = None, *, seed: int = 0,
                     model_path: str | Path | None = None, mpc_steps: int = 150, warmup: int = 20,
                     reference_log: str | Path | None = None, executor: Any = None,
                     curved_pb: str = "flat") -> dict[str, Any]:
    """One seed's curved-surface figures into ``out_dir`` (``<shape>/`` folders with the depth scan,
    the fitted surface and the run logs; ``shapes.png``, ``wiping.png``; ``curved.json``).

    ``model_path``: a trained TTNPB model (None: Basic runs only). ``reference_log``: the flat sheet's
    MPC task-1 run on this seed, as the control stage logged it; if it is missing, that run is made
    here (always with the flat sheet's PB). ``curved_pb``: the MPC's PB on the curved sheets
    (:func:`curved_pb_choice`; default the flat sheet's). Each shape is a unit of work on ``executor``
    (default: one after the other here); a shape finished by an earlier, interrupted call into the same
    folder is taken from its ``units.jsonl`` rather than run again. Returns
    ``{"settings", "seed", "shapes": {shape: {"fit", "runs"}}, "reference", "pictures"}``, or ``{"reason":
    ...}`` where offscreen OpenGL is missing."""
    from ttnpb.config import WipeConfig

    settings = settings or CurvedSettings()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = None if model_path is None else str(model_path)
    names = list(dict.fromkeys([*settings.pictures, *settings.shapes]))  # the picture's order
    if model is not None:
        check_curved_pb(model, curved_pb, settings.surface, settings.shapes)
    jobs: list[Any] = [ShapeJob(name, settings.surface, seed, str(out / name), name in settings.shapes,
                                settings.basic_steps, mpc_steps, warmup, model, curved_pb) for name in names]
    reference: dict[str, Any] | None = None
    reference_path, reused = out / "flat_mpc.npz", False  # made here, unless the control stage's log exists
    if reference_log is not None and Path(reference_log).is_file():
        reference_path, reused = Path(reference_log), True
    if model is not None and reused:
        reference = {**control_log_figures(reference_log, WipeConfig().safety.contact_threshold),
                     "log": "control stage"}
    elif model is not None:
        jobs.append(ReferenceJob(model, settings.surface, mpc_steps, seed, warmup, str(reference_path)))
    done = _run_jobs(jobs, executor, out / UNITS_LOG)
    failed = [d["render_error"] for d in done if isinstance(d, Mapping) and "render_error" in d]
    if failed:
        return {"reason": failed[0]}
    if len(done) > len(names):
        reference = {**done[-1], "log": "this stage"}
    shapes = {name: done[i] for i, name in enumerate(names) if name in settings.shapes}
    result = {"settings": {**asdict(settings), "mpc_steps": mpc_steps, "warmup": warmup,
                           "curved_pb": curved_pb}, "seed": seed,
              "shapes": shapes, "reference": reference,
              "pictures": plot_shapes(out, names, settings.surface, out / "shapes.png").name,
              "wiping": plot_wiping(out, settings.shapes, reference_path, out / "wiping.png").name}
    (out / "curved.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def _curved_unit(job: ShapeJob | ReferenceJob) -> dict[str, Any]:
    from ttnpb.control.loop import interruption_ends_the_study

    with interruption_ends_the_study():  # a wipe cut short by Ctrl-C is never recorded as finished
        return _shape_unit(job) if isinstance(job, ShapeJob) else _reference_unit(job)


def _job_key(job: ShapeJob | ReferenceJob) -> str:
    """What a finished job's record in ``units.jsonl`` is found by: the job's fields, and the model file's
    size and modification time (a model retrained to the same path makes its jobs run again)."""
    model = Path(job.model_path) if job.model_path is not None else None
    stamp = None
    if model is not None and model.is_file():
        stamp = (model.stat().st_size, model.stat().st_mtime_ns)
    return repr((type(job).__name__, sorted(asdict(job).items()), stamp))


def _run_jobs(jobs: Sequence[ShapeJob | ReferenceJob], executor: Any, log: Path) -> list[dict[str, Any]]:
    """The jobs' results in order: on ``executor`` (one unit each), or one after the other here.

    Each finished job's result is appended to ``log`` (JSON lines) the moment it finishes, and a job whose
    record is there already is not run again: an interrupted study keeps every shape it finished, and a
    rerun into the same folder runs only the rest."""
    from ttnpb.execution import LocalExecutor, finished_units

    keys = [_job_key(job) for job in jobs]
    done: dict[str, dict[str, Any]] = finished_units(log)
    todo = [index for index, key in enumerate(keys) if key not in done]
    runner = executor if executor is not None else LocalExecutor(workers=1)
    with log.open("a") as handle:
        for position, result in runner.as_completed(_curved_unit, [jobs[i] for i in todo]):
            key = keys[todo[position]]
            done[key] = result
            if "render_error" not in result:  # a machine without offscreen OpenGL records nothing
                handle.write(json.dumps({"unit": key, "record": result}) + "\n")
                handle.flush()
    return [done[key] for key in keys]


# --------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------


def plot_shapes(out: Path, names: Sequence[str], surface: str, path: Path) -> Path:
    """The depth scan of each shape side by side (``<shape>/depth.npy`` under ``out``)."""
    import numpy as np

    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()
    figure, axes = plt.subplots(1, len(names), figsize=(3.0 * len(names), 2.5), squeeze=False,
                                constrained_layout=True)
    for axis, name in zip(axes[0], names, strict=True):
        depth = np.load(out / name / "depth.npy")  # (H, W) [mm]
        image = axis.imshow(depth, cmap="viridis")
        figure.colorbar(image, ax=axis, label="depth [mm]", shrink=0.8)
        axis.set_title(f"{name} ({surface}); image right = +y", fontsize=8)
        axis.axis("off")
    return save_figure(figure, path, dpi=100)


def plot_wiping(out: Path, shapes: Sequence[str], reference_log: str | Path, path: Path) -> Path:
    """Per wiped shape, F^ave_z over the run of each input and path, with the flat sheet's MPC run."""
    import numpy as np

    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()
    figure, axes = plt.subplots(1, len(shapes), figsize=(4.2 * len(shapes), 3.0), squeeze=False,
                                constrained_layout=True, sharey=True)

    def mean_fz(forces: Any) -> Any:
        return np.asarray(forces)[:, :, 2].mean(axis=1)  # (T,)

    reference = None
    if Path(reference_log).is_file():
        with np.load(reference_log) as log:
            reference = mean_fz(log["forces"])
    for axis, name in zip(axes[0], shapes, strict=True):
        folder = out / name
        for key in RUN_KEYS:
            controller, route = RUN_LABELS[key]
            if key.startswith("basic"):
                forces = np.load(folder / f"{key}_forces.npy")
            elif (folder / f"{key}.npz").is_file():
                with np.load(folder / f"{key}.npz") as log:
                    forces = np.asarray(log["forces"])
            else:
                continue
            axis.plot(mean_fz(forces), linewidth=1.0, label=f"{controller}, {route}",
                      linestyle="-" if "follow" in key else "--")
        if reference is not None:
            axis.plot(reference, color="grey", linewidth=1.0, label="MPC, flat sheet")
        axis.set_title(name, fontsize=9)
        axis.set_xlabel("step (5 Hz)")
        axis.grid(alpha=0.3)
    axes[0][0].set_ylabel("F^ave_z [sensor unit]")
    axes[0][0].legend(fontsize=7)
    return save_figure(figure, path, dpi=100)


# --------------------------------------------------------------------------------------------------
# Over replicas: ranges and the aims
# --------------------------------------------------------------------------------------------------


def _range(values: Sequence[Any]) -> dict[str, Any]:
    """min, max, mean of the numbers among ``values`` (None left out) and every replica's value."""
    numbers = [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)
               and math.isfinite(v)]
    if not numbers:
        return {"min": None, "max": None, "mean": None, "per_replica": list(values)}
    return {"min": min(numbers), "max": max(numbers), "mean": sum(numbers) / len(numbers),
            "per_replica": list(values)}


def _fmt(value: Any, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}g}"


def curved_aims(section: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The aims judged on one replica's figures (``run_curved_study``'s result): the fit on every wiped
    shape, and the surface-following MPC's contact and E_ave against the flat sheet; the flat-plane
    path's failures (lost contact or a safety stop) are counted."""
    shapes = section.get("shapes", {})
    reference = section.get("reference") or {}
    flat_e_ave = reference.get("e_ave")
    aims = []
    fit_parts, fit_ok = [], True
    for name, entry in shapes.items():
        fit = entry["fit"]
        fit_ok &= fit["height_max_mm"] < HEIGHT_ERROR_MAX_MM and fit["normal_max_deg"] < NORMAL_ERROR_MAX_DEG
        fit_parts.append(f"{name}: {fit['height_max_mm']:.2f} mm, {fit['normal_max_deg']:.2f}°")
    aims.append({"key": "fit", "aim": "the point-cloud fit meets its error aims on the path",
                 "rule": f"height error < {HEIGHT_ERROR_MAX_MM:g} mm and normal error < "
                         f"{NORMAL_ERROR_MAX_DEG:g}° (largest on the path) on every shape",
                 "measured": "; ".join(fit_parts), "holds": bool(fit_ok)})
    mpc = {n: e["runs"].get("mpc_follow") for n, e in shapes.items()}
    if all(isinstance(r, Mapping) for r in mpc.values()):
        ok = all(r["contact_share"] >= CONTACT_SHARE_MIN and not r["stopped"] for r in mpc.values())
        aims.append({"key": "contact", "aim": "the surface-following MPC keeps contact with no safety stop",
                     "rule": f"contact share ≥ {CONTACT_SHARE_MIN:.0%} and no safety stop on every shape",
                     "measured": "; ".join(f"{n}: {r['contact_share']:.1%}"
                                           + (f", stopped: {r['stopped']}" if r["stopped"] else "")
                                           for n, r in mpc.items()), "holds": bool(ok)})
        ratios = {n: r["e_ave"] / flat_e_ave if flat_e_ave else None for n, r in mpc.items()}
        aims.append({"key": "e_ave", "aim": "the surface-following MPC's task-1 E_ave is close to its "
                                            "flat-sheet value",
                     "rule": f"E_ave ≤ {E_AVE_RATIO_MAX:g} x the flat sheet's (MPC task 1, same seed) "
                             "on every shape",
                     "measured": f"flat sheet {_fmt(flat_e_ave, 4)}; " + "; ".join(
                         f"{n}: {_fmt(r['e_ave'], 4)} ({_fmt(ratios[n], 3)}x)" for n, r in mpc.items()),
                     "holds": bool(all(v is not None and v <= E_AVE_RATIO_MAX for v in ratios.values()))})
    flat_runs = [(n, k, e["runs"][k]) for n, e in shapes.items() for k in ("basic_flat_path", "mpc_flat_path")
                 if k in e["runs"]]
    failures = [(n, k) for n, k, r in flat_runs if r["contact_share"] < CONTACT_SHARE_MIN or r["stopped"]]
    aims.append({"key": "flat_path_fails", "aim": "the flat-plane path on the same sheets loses contact or "
                                                  "trips a safety limit (how often)",
                 "rule": f"at least one flat-plane run with contact share < {CONTACT_SHARE_MIN:.0%} or a "
                         "safety stop",
                 "measured": f"{len(failures)} of {len(flat_runs)} flat-plane runs"
                             + (": " + ", ".join(f"{n} {k}" for n, k in failures) if failures else ""),
                 "holds": bool(failures), "failures": len(failures), "runs": len(flat_runs)})
    return aims


def pool_curved(sections: Sequence[Mapping[str, Any] | None]) -> dict[str, Any]:
    """The replicas' curved-surface figures (each :func:`run_curved_study`'s result) pooled: per shape and
    run, the range (min, max, mean, each replica's value) of every figure, the count of safety stops;
    each replica's aims and the aims over replicas. An aim holds over the replicas when it holds on every
    replica's seed (the aims are stated "on every seed"); the flat-plane path's failures are counted over
    all replicas' runs and that aim holds when there is at least one. Without figures in any replica:
    ``{"reason": ...}``."""
    indexed = [(r, s) for r, s in enumerate(sections)
               if isinstance(s, Mapping) and isinstance(s.get("shapes"), Mapping)]
    present = [s for _, s in indexed]
    if not present:
        reasons = [s.get("reason") for s in sections if isinstance(s, Mapping) and s.get("reason")]
        return {"reason": str(reasons[0]) if reasons else "the curved stage did not run"}
    names = list(present[0]["shapes"])
    def pooled_runs(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        return {**{m: _range([r.get(m) for r in runs]) for m in FIGURE_METRICS if m in runs[0]},
                "stopped": sum(1 for r in runs if r.get("stopped")), "runs": len(runs)}

    shapes: dict[str, Any] = {}
    for name in names:
        entries = [s["shapes"].get(name) or {} for s in present]
        fit = {m: _range([(e.get("fit") or {}).get(m) for e in entries]) for m in FIT_METRICS}
        runs = {}
        for key in RUN_KEYS:
            per = [(e.get("runs") or {}).get(key) for e in entries]
            if all(isinstance(r, Mapping) for r in per):
                runs[key] = pooled_runs(per)
        shapes[name] = {"fit": fit, "runs": runs}
    references = [s.get("reference") for s in present]
    reference = pooled_runs(references) if all(isinstance(r, Mapping) for r in references) else None
    per_replica = [curved_aims(s) for s in present]
    aims = []
    for i, first in enumerate(per_replica[0]):
        verdicts = [replica[i]["holds"] for replica in per_replica]
        aim = {k: first[k] for k in ("key", "aim", "rule")}
        if first["key"] == "flat_path_fails":
            failures = sum(r[i]["failures"] for r in per_replica)
            runs = sum(r[i]["runs"] for r in per_replica)
            aim.update(measured=f"{failures} of {runs} flat-plane runs over {len(present)} replicas",
                       holds=failures > 0, rule=first["rule"] + ", over every replica's runs")
        else:
            aim.update(measured=f"holds on {sum(verdicts)} of {len(present)} seeds",
                       holds=all(verdicts), rule=first["rule"] + ", on every replica's seed")
        aim.update(holds_in=sum(verdicts),
                   per_replica=[{"replica": r, "measured": replica[i]["measured"],
                                 "holds": replica[i]["holds"]}
                                for (r, _), replica in zip(indexed, per_replica, strict=True)])
        aims.append(aim)
    return {"replicas": len(present), "seeds": [s.get("seed") for s in present], "shapes": shapes,
            "reference": reference, "aims": aims}
