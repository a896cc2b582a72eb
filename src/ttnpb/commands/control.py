"""``ttnpb control``: contact control for a task by gradient MPC through the model, and
``ttnpb control --study``: the paper's comparison of Basic, Correct, Wrong (and Adaptive).

torch is imported only when the command runs, so ``ttnpb --help`` stays quick.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ttnpb.commands.common import (
    add_backend_arguments,
    add_executor_arguments,
    executor_from_args,
    recording_summary,
    refuse_parallel_flags,
    refuse_unread,
    require_simulator,
    robot_from_args,
    settle_mode_flags,
    sim_config_from_args,
    surface_from_args,
    wipe_config_from_args,
)
from ttnpb.commands.recognize import (
    DETECTOR_FLAGS,
    HYBRID_FLAGS,
    add_estimator_arguments,
    recognition_config_from_args,
    refuse_settings_the_estimator_does_not_read,
)
from ttnpb.config import check_count
from ttnpb.files import StreamedLines, atomic_write_text

# the flags that only a single run ("single") or only --study ("study") reads: {mode: default there}
MODE_FLAGS = {"task": {"single": "1"}, "pb": {"single": None}, "wrong_surface": {"study": "desk"},
              "tasks": {"study": "1,2,3"}, "controllers": {"study": "basic,correct,wrong,adaptive"},
              "seeds": {"study": 3}}
# the flags that set the online PB estimator: read only where a PB is estimated online
ESTIMATOR_FLAGS = ("estimator", "encoder", *HYBRID_FLAGS, *DETECTOR_FLAGS)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "control", help="control the contact for a task by gradient MPC through the model",
        description="Run the closed loop MPC -> u -> P-controller -> IK -> robot for --task on --surface. "
        "The task is 1, 2, 3 (the paper's: even normal force 200; even shear; force on the right line) "
        "or a dotted import path to your own (package.module:name, see docs/tasks.md). --pb chooses the "
        "parametric bias: a trained surface's name, 'online' (estimated while controlling, from 0), "
        "'x,y', or 'basic' (no MPC: the constant input τ_ref = 0, f_ref_z = 200); by default the PB "
        "trained for --pb-surface, which is --surface's name unless given (a new material can so run "
        "with any trained PB). Writes the per-step "
        "log (log.csv a row per step as the run goes, log.npz), E over time, E_ave and the task's most "
        "important input over time; control.json says \"stopped\": \"recording\" until the run ends. "
        "With --study: the paper's experiment (Basic, Correct, Wrong, Adaptive over seeds).")
    parser.add_argument("--model", type=Path, required=True, help="model file from ttnpb train")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--surface", default="foam",
                        help="the simulated material: preset name or surface YAML (default foam); on "
                             "--backend mycobot, the name of what lies under the pad")
    parser.add_argument("--pb-surface", default=None, metavar="NAME",
                        help="the trained surface whose PB is the Correct one (default: --surface's name)")
    parser.add_argument("--task", default=None, help="1, 2, 3 or package.module:name (default 1)")
    parser.add_argument("--pb", default=None,
                        help="SURFACE | online | x,y | basic (default: the PB of --pb-surface)")
    parser.add_argument("--steps", type=int, default=100, help="control steps (5 Hz), default 100")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the sensor noise (with --study: the first of --seeds seeds)")
    parser.add_argument("--warmup", type=int, default=None,
                        help="steps left out of E_ave (the approach), default 20")
    parser.add_argument("--gamma-max", type=float, default=None,
                        help="largest MPC step size on u scaled to [-1, 1] (default 0.1, the paper's)")
    parser.add_argument("--horizon", type=int, default=None,
                        help="steps the MPC rolls the model out over (default 4, the paper's)")
    parser.add_argument("--iterations", type=int, default=None,
                        help="MPC gradient iterations per control step (default 3, the paper's)")
    parser.add_argument("--smoothing", type=float, default=None,
                        help="weight of the smoothing term on u added to the task's loss (default: the "
                             "task's own, 1 for the paper's tasks)")
    add_estimator_arguments(parser)
    study = parser.add_argument_group("the paper's experiment (--study)")
    study.add_argument("--study", action="store_true", help="compare the controllers over seeds")
    # defaults None: a study flag given to a single run is refused (the defaults: MODE_FLAGS)
    study.add_argument("--wrong-surface", default=None, help="surface whose PB is the Wrong one (desk)")
    study.add_argument("--tasks", default=None, help="comma-separated tasks for --study (1,2,3)")
    study.add_argument("--controllers", default=None,
                       help="comma-separated controllers for --study (basic,correct,wrong,adaptive)")
    study.add_argument("--seeds", type=int, default=None, help="seeds per controller (default 3)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--follow", type=Path, default=None, metavar="SURFACE_NPZ",
                        help="wipe along this fitted surface (from ttnpb scan) instead of the flat plane")
    add_backend_arguments(parser)
    add_executor_arguments(parser, workers_help="--study: processes running the study's runs in parallel")
    parser.set_defaults(func=run)


PLANNER_FLAGS = ("gamma_max", "horizon", "iterations")  # the MPC's settings: unread by Basic


def run(args: argparse.Namespace) -> int:
    from ttnpb.control.loop import prepare_policy
    from ttnpb.execution import pin_torch_to_one_thread
    from ttnpb.experiments import control as experiment
    from ttnpb.experiments.recognition import _progress_bar
    from ttnpb.model.checkpoint import load_model
    from ttnpb.planning.mpc import PlannerConfig
    from ttnpb.planning.policies import ControllerError, make_policy, resolve_pb
    from ttnpb.planning.tasks import load_task

    if args.steps < 1:
        raise ControllerError(f"--steps = {args.steps}: expected at least 1")
    pin_torch_to_one_thread()  # batches of 1 to 5 sequences: one thread is fastest, as in reproduce
    surface = surface_from_args(args)  # an unknown surface fails before the model loads
    warmup = experiment.check_warmup(experiment.WARMUP_STEPS if args.warmup is None else args.warmup,
                                     "--warmup")
    wipe_config = wipe_config_from_args(args)
    given = {name: getattr(args, name) for name in PLANNER_FLAGS if getattr(args, name) is not None}
    for name in ("horizon", "iterations"):  # counts, refused by their flag's name
        if name in given:
            check_count(f"--{name}", given[name], ControllerError)
    planner = PlannerConfig(**given) if given else None  # None: the paper's settings
    if args.smoothing is not None and not args.smoothing >= 0:
        raise ControllerError(f"--smoothing = {args.smoothing}: expected a weight >= 0")
    recognition = recognition_config_from_args(args)

    def task_from(spec: str):
        task = load_task(spec)  # fails early on a bad task
        return task if args.smoothing is None else task.with_smoothing(args.smoothing)

    if args.study and (args.shape is not None or args.follow is not None):
        raise ControllerError("--study runs on flat surfaces; drop --shape/--follow or run "
                                         "single controllers")
    if args.study:
        settle_mode_flags(args, "study", "--study (it runs each of --tasks with each of --controllers)",
                          MODE_FLAGS)
        tasks = [task_from(t.strip()) for t in args.tasks.split(",") if t.strip()]
        controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
        if all(c.lower() in ("basic", "none") for c in controllers):
            refuse_unread(args, f"--study with --controllers {args.controllers} (Basic runs no MPC)",
                          *PLANNER_FLAGS)
        if "adaptive" not in controllers:
            refuse_unread(args, f"--study with --controllers {args.controllers} (no adaptive: no PB is "
                          "estimated online)", *ESTIMATOR_FLAGS)
        else:
            refuse_settings_the_estimator_does_not_read(args, "--study")
        require_simulator(args, "--study")
        sim_config = sim_config_from_args(args)
        with executor_from_args(args) as executor:
            results = experiment.run_control_study(
                args.model, args.out, surface=surface, pb_surface=args.pb_surface,
                wrong_surface=args.wrong_surface, tasks=tasks,
                controllers=controllers, seeds=args.seeds, first_seed=args.seed, steps=args.steps,
                warmup=warmup, planner=planner, recognition=recognition, wipe_config=wipe_config,
                sim_config=sim_config, progress=not args.no_progress, executor=executor,
                estimator=args.estimator, encoder_path=args.encoder)
        print(f"Adaptive's estimator: {results['settings']['estimator']}")
        print(f"E_ave on {surface.name} (mean ± std over {args.seeds} seeds; "
              f"Correct = PB of {results['settings']['pb_surface']}, Wrong = PB of {args.wrong_surface})")
        print(experiment.format_control_table(results))
        print(f"wrote {args.out / 'control.json'}, {args.out / 'e_ave.png'}")
        return 0

    settle_mode_flags(args, "single", "a single run (without --study)", MODE_FLAGS)
    refuse_parallel_flags(args, "a single run (without --study)")
    model = load_model(args.model)
    task = task_from(args.task)
    pb_surface = args.pb_surface or surface.name
    pb_spec = args.pb if args.pb is not None else pb_surface
    # fail before the robot moves (with --pb left out, Correct's error names --pb-surface)
    pb = resolve_pb(model, pb_spec if args.pb is not None else "correct", pb_surface)
    if pb is None:
        refuse_unread(args, "a Basic run (--pb basic runs no MPC)", *PLANNER_FLAGS)
    online = isinstance(pb, str)
    if online:  # the flags first: an estimator that needs an encoder fails on a missing one after them
        refuse_settings_the_estimator_does_not_read(args, "a run")
    else:
        refuse_unread(args, f"a run with the fixed PB {pb_spec} (the estimator is for --pb online)",
                      *ESTIMATOR_FLAGS)
    estimator, encoder = (experiment.resolve_estimator(args.model, model, args.estimator, args.encoder)
                          if online else ("paper", None))
    surface_path = None
    if args.follow is not None:
        from ttnpb.control.surface_path import SurfacePath

        surface_path = SurfacePath.from_file(args.follow)
    # before the robot connects: the MPC's first steps would load its compiled kernels, about a second
    # that a hardware watchdog counts as a missed step and that the skin's reader thread waits through
    prepare_policy(make_policy(model, task, pb, planner, recognition, wipe_config, estimator, encoder))
    robot = robot_from_args(args, surface=surface)
    args.out.mkdir(parents=True, exist_ok=True)
    settings = {"surface": surface.name, "task": task.name, "smoothing": task.smoothing_weight, "pb": pb_spec,
                "estimator": estimator if online else None,
                "planner": None if pb is None else vars(planner or PlannerConfig()),  # None: Basic, no MPC
                "seed": args.seed}
    bar = _progress_bar(args.steps, f"{task.name} on {surface.name}", not args.no_progress)
    # control.json says "recording" until the run has ended (a killed run leaves it so), and log.csv is
    # written row by row as the steps come (a killed run keeps them)
    started = {**settings, "steps": None, "warmup": warmup, "e_ave": None}
    with (recording_summary(args.out / "control.json", started), robot,
          StreamedLines(args.out / "log.csv", log_header()) as log):
        run_ = experiment.run_control(model, surface, task, pb_spec, args.steps, args.seed,
                                      pb_surface=pb_surface, warmup=warmup, planner=planner,
                                      recognition=recognition, wipe_config=wipe_config, robot=robot,
                                      progress=bar.update,
                                      on_step=lambda *step: log.write(step_row(*step)),
                                      surface_path=surface_path, estimator=estimator, encoder=encoder)
    bar.close()
    run_.save(args.out / "log.npz")
    title = f"{task.name} on {run_.surface}, PB {pb_spec}: E_ave {run_.e_ave:.4g}"
    experiment.plot_errors([run_], args.out / "errors.png", title=title)
    experiment.plot_key_input([run_], args.out / "input.png", title=title)
    summary = {**settings, "surface": run_.surface, "steps": len(run_.errors), "warmup": warmup,
               "e_ave": run_.e_ave, "stopped": run_.stopped}
    atomic_write_text(args.out / "control.json", json.dumps(summary, indent=2))
    steps = len(run_.errors)
    averaged = (f"steps {warmup}..{steps - 1}" if steps > warmup  # as ControlRun.e_ave averages them
                else f"all {steps} steps: the run is not longer than the warm-up of {warmup}")
    print(f"{task.name} on {run_.surface} with PB {pb_spec}: E_ave = {run_.e_ave:.4g} (mean of E over "
          f"{averaged})")
    if run_.stopped:
        print(f"stopped early: {run_.stopped}")
    print(f"wrote {args.out / 'log.npz'}, log.csv, errors.png, input.png")
    return 1 if run_.stopped else 0


def log_header() -> str:
    """The header line of log.csv."""
    from ttnpb.planning.tasks import INPUT_NAMES

    return ",".join(["step", "E", *INPUT_NAMES, "x_mm", "y_mm", "z_mm", "mean_fz", "pb_1", "pb_2"])


def log_row(step: int, error: float, u, position, forces, pb) -> str:
    """The line of log.csv for one step: its index, E, u (3,), x (3,) [mm], the mean F_z over the taxels of
    ``forces`` (24, 3) and the PB (2,) the planner used (None: Basic, written as nan)."""
    pb = pb if pb is not None else (float("nan"), float("nan"))
    row = [step, error, *u, *position, forces[:, 2].mean(), *pb]
    return ",".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in row)


def step_row(record, error: float, pb) -> str:
    """:func:`log_row` of a step as ``run_control`` hands it to its ``on_step``: the loop's record, E, PB."""
    return log_row(record.step, error, record.u, record.hand_position, record.forces, pb)
