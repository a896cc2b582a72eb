"""``ttnpb recognize``: online surface recognition while the arm moves at random on a surface, and
``ttnpb recognize --study``: the measured-recognition table, and ``ttnpb fit-pb``: the PB of a new
recording, fitted offline (:func:`ttnpb.model.recognition.fit_pb`).

torch is imported only when the command runs, so ``ttnpb --help`` stays quick.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ttnpb.commands.common import (
    add_backend_arguments,
    add_executor_arguments,
    check_output_file,
    executor_from_args,
    output_file_argument,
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
from ttnpb.errors import TTNPBError
from ttnpb.files import StreamedLines, atomic_write_text

# hybrid's refinement centres and radii, the change detector's null PBs and what confirms its alarms
# (ttnpb.model.recognition's REFINE_CENTERS, REFINE_RADII, CHANGE_NULLS and CHANGE_CONFIRMS, which import
# torch; a test checks that they agree)
REFINE_CENTER_CHOICES = ("window", "buffer", "run")
REFINE_RADIUS_CHOICES = ("held_out", "scatter")
CHANGE_NULL_CHOICES = ("estimate", "center")  # ttnpb.model.recognition.CHANGE_NULLS
CHANGE_CONFIRM_CHOICES = ("none", "disc")  # ttnpb.model.recognition.CHANGE_CONFIRMS
# the estimator settings that only hybrid reads, those of the change detector (encoder and hybrid) and
# those of the paper's gradient update (paper and hybrid; only recognize has them)
HYBRID_FLAGS = ("refine_center", "refine_radius_from")
DETECTOR_FLAGS = ("change_null", "confirm_change")
UPDATE_FLAGS = ("lr", "momentum")

# the flags that not every mode reads: {mode that reads it: its default there}, for a single run
# ("single"), --study ("study") and --compare ("compare")
MODE_FLAGS = {
    "surface": {"single": "thin_cardboard"}, "seed": {"single": 0}, "change_to": {"single": None},
    "change_at": {"single": None}, "estimator": {"single": None, "study": None},
    "sigma": {"single": "large", "study": "large"},
    "surfaces": {"study": "desk,foam,cardboard,thin_cardboard"},
    "seeds": {"study": 5, "compare": 5}, "change": {"study": "desk:foam", "compare": "desk:foam"},
    "constant_steps": {"compare": 300}, "unseen_steps": {"compare": None},
    "unseen": {"compare": "thin_cardboard"}, "estimators": {"compare": "paper,encoder,hybrid"},
}


def add_estimator_arguments(parser: argparse.ArgumentParser) -> None:
    """--estimator and --encoder (shared by recognize and control)."""
    parser.add_argument("--estimator", choices=("paper", "encoder", "hybrid"), default=None,
                        help="online PB estimator: the paper's gradient update from p = 0, the encoder "
                        "alone, or the encoder refined by the update (both with the change detector); "
                        "default: hybrid when the model has an encoder beside it, else paper")
    parser.add_argument("--encoder", type=Path, default=None,
                        help="encoder file from ttnpb train-encoder (default: beside --model)")
    parser.add_argument("--refine-center", choices=REFINE_CENTER_CHOICES, default=None,
                        help="hybrid: centre of the disc its refined PB is kept in: the mean of the "
                        "encoder's window PBs over the buffer (buffer, the default), its PB of the newest "
                        "window (window) or the mean of all its window PBs since the last alarm (run); see "
                        "docs/recognition.md")
    parser.add_argument("--refine-radius-from", choices=REFINE_RADIUS_CHOICES, default=None,
                        help="hybrid: size of that disc: 2 x the encoder's held-out RMSE (held_out, the "
                        "default), or at least 2 x the RMS scatter of the window PBs it reads when they "
                        "scatter more (scatter); see docs/recognition.md")
    parser.add_argument("--change-null", choices=CHANGE_NULL_CHOICES, default=None,
                        help="encoder and hybrid: the PB the change detector's no-change prediction uses: "
                        "the current estimate (estimate, the default) or the centre of hybrid's disc, "
                        "where --refine-center places it (center); see docs/recognition.md")
    parser.add_argument("--confirm-change", choices=CHANGE_CONFIRM_CHOICES, default=None,
                        help="encoder and hybrid: what an alarm of the change detector must show to count "
                        "as a change of surface: a PB outside the disc of 2 x the encoder's held-out RMSE "
                        "around its window PBs' mean (disc, the default; an alarm inside it restarts the "
                        "estimate from that mean and keeps the buffer), or nothing more (none); see "
                        "docs/recognition.md")


def refuse_unread_estimator_settings(args: argparse.Namespace, estimators, what: str) -> None:
    """Refuse hybrid's disc flags where no estimator of ``estimators`` is hybrid, the change detector's
    where none is encoder or hybrid (the paper's update has neither), and the update's learning rate and
    momentum where none is paper or hybrid (the encoder alone runs no update). A named ``--encoder`` that
    is not a file is refused first, and ``--encoder`` itself where no estimator reads an encoder."""
    encoder = getattr(args, "encoder", None)
    if encoder is not None and not Path(encoder).is_file():
        raise TTNPBError(f"--encoder {encoder}: no such file (an encoder from ttnpb train-encoder)")
    names = {e.strip() for e in estimators}
    if "hybrid" not in names:
        refuse_unread(args, what, *HYBRID_FLAGS)
    if not names & {"encoder", "hybrid"}:
        refuse_unread(args, what, "encoder", *DETECTOR_FLAGS)
    if not names & {"paper", "hybrid"}:
        refuse_unread(args, what, *UPDATE_FLAGS)


def refuse_settings_the_estimator_does_not_read(args: argparse.Namespace, mode: str) -> None:
    """Refuse the estimator settings that the estimator of ``mode`` (e.g. "a run") does not read: the
    one ``--estimator`` names, or else the model's default (``estimator_name``: hybrid when an encoder lies
    beside the model). It opens no file, so a bad flag is named before a missing encoder."""
    from ttnpb.experiments.control import estimator_name

    named = estimator_name(args.model, args.estimator, args.encoder)
    refuse_unread_estimator_settings(args, [named], f"{mode} with the {named} estimator")


def recognition_config_from_args(args: argparse.Namespace):
    """The online estimator's settings from --refine-center, --refine-radius-from, --change-null,
    --confirm-change (and --lr/--momentum where the command has them); the defaults for what is not
    given."""
    import dataclasses

    from ttnpb.model.recognition import RecognitionConfig

    options = (("lr", getattr(args, "lr", None)), ("momentum", getattr(args, "momentum", None)),
               ("refine_center", args.refine_center), ("refine_radius_from", args.refine_radius_from),
               ("change_null", getattr(args, "change_null", None)),
               ("confirm_change", getattr(args, "confirm_change", None)))
    return dataclasses.replace(RecognitionConfig(), **{k: v for k, v in options if v is not None})


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "recognize", help="recognise the surface online from the PB (random motion as in collection)",
        description="Move the pad at random (the data-collection random walk) on --surface while the PB "
        "estimator updates the model's parametric bias from the last 30 steps (weights frozen). Writes "
        "the PB trajectory over the trained PB map (pb_trajectory.png, in the PCA plane of the trained "
        "PBs) and pb_trajectory.csv with the nearest trained surface at each step (a row per step as the "
        "run goes; recognition.json says \"stopped\": \"recording\" until the run ends). With --study: the "
        "measured-recognition table over several surfaces and seeds, and a change of surface mid-run.")
    parser.add_argument("--model", type=Path, required=True, help="model file from ttnpb train")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--surface", default=None,
                        help="preset name or surface YAML (simulator), default thin_cardboard")
    parser.add_argument("--steps", type=int, default=200, help="control steps (5 Hz), default 200")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the random walk and sensor noise (default 0)")
    parser.add_argument("--sigma", choices=("large", "small"), default=None,
                        help="random-walk step sizes (σ_θ, σ_z): large (10, 30) or small (3, 10)")
    parser.add_argument("--change-to", default=None, metavar="SURFACE",
                        help="swap the simulated surface to this one after --change-at steps")
    parser.add_argument("--change-at", type=int, default=None, metavar="STEP",
                        help="with --change-to: the step after which the surface changes, from 1 to "
                        "--steps - 1 (default: half of --steps)")
    parser.add_argument("--lr", type=float, default=None, help="PB learning rate (default 0.003)")
    parser.add_argument("--momentum", type=float, default=None, help="PB momentum (default 0.9)")
    add_estimator_arguments(parser)
    compare = parser.add_argument_group("the comparison of estimators (--compare)")
    compare.add_argument("--compare", action="store_true",
                         help="paper vs encoder vs hybrid over --seeds: steps to switch for --change, false "
                         "alarms and final distance over --constant-steps on each trained surface, and "
                         "the same runs on --unseen")
    compare.add_argument("--constant-steps", type=int, default=None,
                         help="steps of each run on a trained surface for --compare (default 300)")
    compare.add_argument("--unseen-steps", type=int, default=None,
                         help="steps of each run on an --unseen surface (default: --constant-steps)")
    compare.add_argument("--unseen", default=None,
                         help="comma-separated surfaces without a trained PB for --compare (names or YAML "
                         "files; 'none' for none), default thin_cardboard")
    compare.add_argument("--estimators", default=None,
                         help="comma-separated estimators for --compare (default paper,encoder,hybrid)")
    study = parser.add_argument_group("the measured-recognition table (--study)")
    study.add_argument("--study", action="store_true",
                       help="run the table: each of --surfaces over --seeds seeds, plus --change")
    study.add_argument("--surfaces", default=None,
                       help="comma-separated surfaces for --study (default "
                       "desk,foam,cardboard,thin_cardboard)")
    study.add_argument("--seeds", type=int, default=None,
                       help="seeds per surface for --study, of each run for --compare (default 5)")
    study.add_argument("--change", default=None, metavar="FROM:TO",
                       help="change of surface for --study and --compare ('none' to skip), default "
                       "desk:foam")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_arguments(parser)
    add_executor_arguments(parser, workers_help="--study, --compare: processes running the runs in "
                           "parallel")
    parser.set_defaults(func=run)

    fit = subparsers.add_parser(
        "fit-pb", help="fit a PB to a new recording and name its nearest trained surface",
        description="Fit one parametric bias to each recording in DATA with the model's weights frozen "
        "(L-BFGS on the one-step force MSE over the whole recording, from p = 0 and from each trained "
        "surface's PB), and print it with its nearest trained surface, the distances to all of them and "
        "its coordinates on the PB map (PC1 from low to high friction, PC2 from rigid to soft), beside "
        "the trained surfaces' positions. DATA: a dataset file from ttnpb collect (every trial, or "
        "--trial) or a log.npz written by ttnpb control or ttnpb sim.")
    fit.add_argument("data", type=Path, metavar="DATA", help="HDF5 dataset (.h5) or a run's log.npz")
    fit.add_argument("--model", type=Path, required=True, help="model file from ttnpb train")
    fit.add_argument("--trial", action="append", default=None, metavar="NAME",
                     help="fit only this trial of a dataset (repeatable)")
    fit.add_argument("--out", type=output_file_argument("fits.json"), default=None, metavar="JSON",
                     help="also write the fits here")
    fit.set_defaults(func=run_fit_pb)


def check_comparison_settings(args: argparse.Namespace) -> None:
    """Refuse --compare's bad settings all at once, before the model loads, in one line that names each
    one with its flag and what it must be: every name of --estimators that is not an estimator or that it
    names twice (or a list that names none), --steps, --seeds and --workers below 1, --constant-steps and
    --unseen-steps of no more than the approach's steps (whose alarms are not counted), and a --change that
    is not FROM:TO."""
    from ttnpb.experiments.recognition import APPROACH_STEPS, RecognitionError
    from ttnpb.model.recognition import ESTIMATORS

    problems = []
    names = [s.strip() for s in args.estimators.split(",") if s.strip()]
    if not names:
        problems.append(f"--estimators {args.estimators!r} names no estimator ({', '.join(ESTIMATORS)})")
    problems += [f"{name!r} is not an estimator ({', '.join(ESTIMATORS)})"
                 for name in dict.fromkeys(names) if name not in ESTIMATORS]
    problems += [f"{name!r} is named {names.count(name)} times (each estimator runs once)"
                 for name in dict.fromkeys(names) if names.count(name) > 1]
    for flag, value in (("--steps", args.steps), ("--seeds", args.seeds), ("--workers", args.workers)):
        if value < 1:
            problems.append(f"{flag} {value}: expected at least 1")
    for flag, value in (("--constant-steps", args.constant_steps), ("--unseen-steps", args.unseen_steps)):
        if value is not None and value <= APPROACH_STEPS:
            problems.append(f"{flag} {value}: expected more than {APPROACH_STEPS} (a run's first "
                            f"{APPROACH_STEPS} steps, the approach, count no alarms)")
    if args.change.lower() != "none":
        source, sep, target = args.change.partition(":")
        if not sep or not source or not target:
            problems.append(f"--change {args.change!r}: expected FROM:TO, e.g. desk:foam")
    if problems:
        raise RecognitionError(f"--compare: {'; '.join(problems)}")


def run(args: argparse.Namespace) -> int:
    from ttnpb.execution import pin_torch_to_one_thread
    from ttnpb.experiments import recognition as experiment
    from ttnpb.model.checkpoint import load_model

    if args.steps < 1 and not args.compare:  # --compare lists it with its other settings
        raise experiment.RecognitionError(f"--steps = {args.steps}: expected at least 1")
    pin_torch_to_one_thread()  # the estimator's batches are small: one thread is fastest, as in reproduce
    config = recognition_config_from_args(args)
    wipe_config = wipe_config_from_args(args)
    if args.compare and args.study:
        raise experiment.RecognitionError("--compare and --study: choose one")
    if args.compare:
        settle_mode_flags(args, "compare", "--compare (it runs the estimators of --estimators on the same "
                          "runs)", MODE_FLAGS)
        check_comparison_settings(args)
        refuse_unread_estimator_settings(args, args.estimators.split(","), f"--compare of {args.estimators}")
    elif args.study:
        settle_mode_flags(args, "study", "--study (it runs each of --surfaces over --seeds seeds)",
                          MODE_FLAGS)
        refuse_unread_estimator_settings(args, [args.estimator or "paper"],
                                         f"--study with the {args.estimator or 'paper'} estimator")
    else:
        mode = "a single run (without --study or --compare)"
        settle_mode_flags(args, "single", mode, MODE_FLAGS)
        refuse_parallel_flags(args, mode)
    change = None
    if args.change is not None and args.change.lower() != "none":
        source, sep, target = args.change.partition(":")
        if not sep or not source or not target:
            raise experiment.RecognitionError(f"--change {args.change!r}: expected FROM:TO, e.g. desk:foam")
        change = (source, target)
    if args.compare:
        require_simulator(args, "--compare")
        refuse_unread(args, "--compare (it runs the simulator's default parameters and wiping settings "
                      "on flat surfaces)", "config", "sim_config", "wipe_config", "shape")
        if args.ray is not None:
            raise experiment.RecognitionError("--ray: --compare runs its runs in --workers local processes "
                                              "and does not read it; drop it")
        unseen = () if args.unseen.lower() == "none" else tuple(
            s.strip() for s in args.unseen.split(",") if s.strip())
        estimators = tuple(s.strip() for s in args.estimators.split(",") if s.strip())
        metrics = experiment.compare_estimators(
            args.model, args.out, encoder_path=args.encoder, estimators=estimators, seeds=args.seeds,
            change=change, change_at=args.steps, change_steps=args.steps, constant_steps=args.constant_steps,
            unseen_steps=args.unseen_steps, unseen_surfaces=unseen, workers=args.workers,
            progress=not args.no_progress, recognition=config)
        print(experiment.format_comparison_table(metrics))
        print(f"wrote {args.out / 'comparison.json'}, {args.out / 'comparison.png'}")
        return 0
    if args.study:
        if change is not None:  # the surfaces as references: a YAML surface keeps its declared name
            change = (surface_from_args(args, change[0]), surface_from_args(args, change[1]))
        surfaces = tuple(surface_from_args(args, s.strip()) for s in args.surfaces.split(",") if s.strip())
        require_simulator(args, "--study")
        refuse_unread(args, "--study (it runs on flat surfaces)", "shape")
        sim_config = sim_config_from_args(args)
        with executor_from_args(args) as executor:
            results = experiment.run_recognition_study(
                args.model, args.out, surfaces=surfaces, seeds=args.seeds, steps=args.steps, change=change,
                change_steps=args.steps, recognition=config, sigma=args.sigma, wipe_config=wipe_config,
                sim_config=sim_config, progress=not args.no_progress, executor=executor,
                estimator=args.estimator or "paper", encoder_path=args.encoder)
        print(experiment.format_recognition_table(results))
        print(f"wrote {args.out / 'recognition.json'}, {args.out / 'pb_trajectories.png'}")
        return 0

    from ttnpb.experiments.control import resolve_estimator
    from ttnpb.experiments.evaluation import pb_pca, project_pbs
    from ttnpb.model.recognition import make_estimator

    refuse_settings_the_estimator_does_not_read(args, "a run")
    surface = surface_from_args(args)
    change_to = None if args.change_to is None else surface_from_args(args, args.change_to)
    change_at = None
    if change_to is None:
        refuse_unread(args, "a run without --change-to (no surface to change to)", "change_at")
    else:  # checked here, before the model loads, with the flag's name
        given = args.change_at is not None
        change_at = args.change_at if given else args.steps // 2
        experiment.check_change_step(change_at, args.steps,
                                     "--change-at" if given else "--change-at (by default half of --steps)")
    model = load_model(args.model)
    estimator, encoder = resolve_estimator(args.model, model, args.estimator, args.encoder)
    # before the robot connects: the estimator's first update would load compiled kernels mid-run
    make_estimator(estimator, model.network, encoder, config).prepare()
    robot = robot_from_args(args, surface=surface)
    args.out.mkdir(parents=True, exist_ok=True)
    # recognition.json says "recording" until the run has ended (a killed run leaves it so)
    started = {"surface": surface.name, "seed": args.seed, "steps": None, "estimator": estimator}
    if change_to is not None:
        started["change"] = {"to": change_to.name, "at": int(change_at)}
    mean, components = pb_pca(model)

    def stream_step(record, pb, nearest) -> None:
        pc = project_pbs(pb, mean, components)
        trajectory.write(experiment.trajectory_row(record.step, pb, pc, nearest))

    bar = experiment._progress_bar(args.steps, f"recognize on {surface.name}", not args.no_progress)
    # pb_trajectory.csv is written row by row as the steps come (a killed run keeps them); at the end it is
    # rewritten whole from the run, as write_trajectory_csv writes it
    with (recording_summary(args.out / "recognition.json", started), robot,
          StreamedLines(args.out / "pb_trajectory.csv", experiment.TRAJECTORY_HEADER) as trajectory):
        run_ = experiment.run_recognition(
            model, surface, args.steps, args.seed, change_to=change_to,
            change_at=change_at, recognition=config, sigma=args.sigma,
            wipe_config=wipe_config, robot=robot, progress=bar.update, estimator=estimator, encoder=encoder,
            on_step=stream_step)
    bar.close()
    experiment.write_trajectory_csv(model, run_, args.out / "pb_trajectory.csv")
    experiment.plot_pb_trajectories(model, [run_], args.out / "pb_trajectory.png",
                                    title=f"Online PB on {run_.surface} ({len(run_.nearest)} steps)")
    summary = {"surface": run_.surface, "seed": args.seed, "steps": len(run_.nearest),
               "final_pb": run_.final_pb.tolist(), "nearest": run_.final_nearest,
               "distances": run_.distances, "stopped": run_.stopped, "estimator": estimator,
               "alarms": run_.alarms, "recentred": run_.recentred}
    if run_.change is not None:
        experiment.plot_surface_change(model, run_, args.out / "surface_change.png")
        summary["change"] = {**run_.change, "steps_to_switch": run_.steps_to_switch()}
    atomic_write_text(args.out / "recognition.json", json.dumps(summary, indent=2))
    distances = ", ".join(f"{k} {v:.3f}" for k, v in sorted(run_.distances.items(), key=lambda kv: kv[1]))
    fired = f"; change detector fired at steps {run_.alarms}" if run_.alarms else ""
    if run_.recentred:  # alarms whose new PB stayed within the encoder's error (--confirm-change disc)
        fired += f"; alarms set aside as the same surface at steps {run_.recentred}"
    print(f"estimator {estimator}{fired}")
    print(f"{run_.surface}: final PB ({run_.final_pb[0]:.3f}, {run_.final_pb[1]:.3f}), nearest "
          f"{run_.final_nearest}; distances {distances}")
    if run_.change is not None:
        print(f"change to {run_.change['to']} at step {run_.change['at']}: nearest after "
              f"{summary['change']['steps_to_switch']} steps")
    if run_.stopped:
        print(f"stopped early: {run_.stopped}")
    print(f"wrote {args.out / 'pb_trajectory.png'}, {args.out / 'pb_trajectory.csv'}")
    return 1 if run_.stopped else 0


def _recordings(path: Path, trials: list[str] | None) -> list[tuple[str, str | None, object]]:
    """(name, recorded surface or None, recording) of each recording in ``path``."""
    from ttnpb.array_files import load_arrays
    from ttnpb.model.recognition import PBFitError

    if not path.is_file():
        raise PBFitError(f"{path}: no such file")
    if path.suffix == ".npz":
        if trials:
            raise PBFitError(f"--trial selects trials of a dataset; {path} is one run's log")
        try:
            log = load_arrays(path)
        except OSError as err:
            raise PBFitError(f"{path}: cannot read the log ({err.strerror or err})") from None
        except ValueError as err:
            raise PBFitError(f"{path}: not a run's log.npz ({err})") from None
        surface = None
        if "attrs" in log:  # control's log: its attributes as JSON
            try:
                attrs = json.loads(str(log["attrs"]))
            except ValueError:
                attrs = None
            if not isinstance(attrs, dict):
                raise PBFitError(f"{path}: not a run's log.npz (its attrs are not a JSON object)")
            surface = attrs.get("surface")
        elif "surface" in log:  # sim's log
            surface = str(log["surface"])
        return [(path.stem, surface, log)]
    from ttnpb.data.dataset import read_trials

    found = read_trials(path)
    if trials:
        missing = sorted(set(trials) - {t.name for t in found})
        if missing:
            raise PBFitError(_missing_trials_message(path, missing, [t.name for t in found]))
        found = [t for t in found if t.name in trials]
    return [(t.name, t.surface, t) for t in found]


def _missing_trials_message(path: Path, missing: list[str], recorded: list[str]) -> str:
    """Why the --trial names ``missing`` are not among the ``recorded`` trials of the dataset ``path``
    (those with steps, which ``read_trials`` returns): not in the file at all, or in it with no step
    recorded yet (pending: its collection has not reached it; or a trial whose collection stopped before
    its first step), with what to do about it and the trials that can be fitted instead."""
    from ttnpb.data.dataset import (
        STATUS_INTERRUPTED,
        STATUS_PENDING,
        STATUS_RECORDING,
        STATUS_STOPPED,
        summarize,
    )

    status = {row.name: row.status for row in summarize(path)}
    absent = [name for name in missing if name not in status]
    unrecorded = [name for name in missing if name in status]
    parts = [f"no trial {', '.join(absent)}"] if absent else []
    if not unrecorded:
        return f"{path}: {parts[0]}; it has {', '.join(recorded) if recorded else 'no recorded trial'}"
    for name in unrecorded:
        if status[name] == STATUS_PENDING:
            parts.append(f"trial {name} is pending: its collection has not recorded it yet")
        else:
            parts.append(f"trial {name} has no recorded step (status {status[name]})")
    unfinished = (STATUS_PENDING, STATUS_RECORDING, STATUS_INTERRUPTED)
    finished = [name for name in recorded if status.get(name) not in unfinished]
    in_part = [name for name in recorded if status.get(name) in unfinished]
    choice = ", ".join(finished) if finished else "none yet"
    if in_part:
        choice += f" (recorded in part: {', '.join(in_part)})"
    resumable = [name for name in unrecorded if not status[name].startswith(STATUS_STOPPED)]
    if not resumable:  # the safety layer ended them before their first step: a resume skips them
        return f"{path}: {'; '.join(parts)}; pick a finished trial: {choice}"
    them = "it" if len(resumable) == 1 else "them"
    return (f"{path}: {'; '.join(parts)}; resume the collection (ttnpb collect --resume, with the options "
            f"it was collected with) to record {them}, or pick a finished trial: {choice}")


def _partial_trial(recording) -> str | None:
    """What part of a dataset trial was recorded, when its collection did not finish it (interrupted, or
    stopped on a safety limit): its PB is fitted on those steps, and the printout and the JSON say so. None
    for a complete trial or a run's log."""
    from ttnpb.data.dataset import STATUS_COMPLETE
    from ttnpb.data.trial import Trial

    if not isinstance(recording, Trial) or recording.attrs.get("status") == STATUS_COMPLETE:
        return None
    return (f"a partial trial: {len(recording)} of its {recording.attrs.get('steps_requested', '?')} steps "
            f"recorded (status {recording.attrs.get('status')!r})")


def run_fit_pb(args: argparse.Namespace) -> int:
    from ttnpb.execution import pin_torch_to_one_thread
    from ttnpb.experiments.evaluation import pb_pca, project_pbs, surface_positions
    from ttnpb.model.checkpoint import load_model
    from ttnpb.model.recognition import PBFitError, fit_pb

    pin_torch_to_one_thread()
    if args.out is not None:
        check_output_file("--out", args.out, args.data, args.model)
    recordings = _recordings(args.data, args.trial)  # a bad file fails before the model loads
    model = load_model(args.model)
    mean, components = pb_pca(model)
    positions = surface_positions(model, mean, components)
    print("trained surfaces on the PB map (PC1: low -> high friction, PC2: rigid -> soft): "
          + ", ".join(f"{s} ({p[0]:+.3f}, {p[1]:+.3f})" for s, p in positions.items()))
    fits = []
    for name, surface, recording in recordings:
        try:
            fit = fit_pb(model, recording)
        except PBFitError as err:  # say which file (and which trial of it) the message is about
            where = str(args.data) if args.data.suffix == ".npz" else f"{args.data}, trial {name}"
            raise PBFitError(f"{where}: {err}") from None
        pc = project_pbs(fit.pb, mean, components)
        fits.append({"recording": name, "recorded_surface": surface, "pb": fit.pb.tolist(),
                     "pc": pc.tolist(), "nearest": fit.nearest, "distances": fit.distances,
                     "loss": fit.loss, "loss_at_zero": fit.loss_at_zero, "transitions": fit.transitions,
                     "at_bound": fit.at_bound})
        partial = _partial_trial(recording)
        if partial:
            fits[-1]["partial"] = partial
        recorded = f" (recorded on {surface})" if surface else ""
        print(f"{name}{recorded}: PB ({fit.pb[0]:.4f}, {fit.pb[1]:.4f}), PC ({pc[0]:+.3f}, {pc[1]:+.3f}), "
              f"nearest {fit.nearest}; loss {fit.loss:.4g} (p = 0: {fit.loss_at_zero:.4g}) over "
              f"{fit.transitions} transitions"
              + ("; at the edge of the box around the trained PBs" if fit.at_bound else "")
              + (f"; {partial}" if partial else ""))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        payload = {"model": str(args.model), "data": str(args.data),
                   "surface_positions": {s: p.tolist() for s, p in positions.items()}, "fits": fits}
        args.out.write_text(json.dumps(payload, indent=2))
        print(f"wrote {args.out}")
    return 0
