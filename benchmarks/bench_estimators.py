"""The time of one Adaptive control step with each online PB estimator, on one core.

    python benchmarks/bench_estimators.py --model runs/demo/replica0/model/ttnpb.pt [--encoder FILE]
        [--steps 100] [--refine-center window] [--refine-radius-from scatter] [--breakdown] [--smoke]

Three MPC policies (task 1, the paper's planner settings) run on the same random observations, step by step
in turn so that all see the same machine state: Adaptive with the paper's update (``paper``), with the
encoder refined by the update (``hybrid``) and with the encoder alone (``encoder``). Each step is timed as a
whole (the estimator's work on the new transition, the LSTM state advance and the MPC). Prints the median
and p90 [ms] of each and the ratio of each median to ``paper``'s. The first ``--warmup`` steps (the
estimators' buffers filling; the paper's update starts after N_thre = 10) are not timed, so the figures are
those of the steady state, where the buffer is full. With --refine-center or --refine-radius-from a fourth
policy, ``hybrid*``, runs the hybrid with those settings (``RecognitionConfig``) beside the default one.
With --breakdown, where the hybrid's step goes beyond the paper's, twice: its parts timed inside the
timed steps (each part's calls wrapped in a clock, in the paper's policy too: the estimator's whole work on
the new transition, the paper's update, the change detector's batched prediction, the encoder's embedding
of the new transition and its two PBs from the embeddings kept, the projection onto the disc, and the
rest; medians over the steps), and the same parts timed alone
on its final buffer (medians of repeated calls). Alone, a part runs with its data and code in the caches;
inside the step the planner's work runs between the calls and each part costs more (docs/recognition.md).
Without --model the paper-size TTNPB and the encoder have random weights (the cost does not depend on the
weights). Measured figures: docs/recognition.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from ttnpb.model.checkpoint import load_model
from ttnpb.model.encoder import EncoderConfig, FittedEncoder, PBEncoder, load_encoder_for
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.recognition import REFINE_CENTERS, REFINE_RADII, RecognitionConfig, make_estimator
from ttnpb.planning.mpc import MPCPolicy
from ttnpb.planning.tasks import load_task
from ttnpb.robot.base import Observation, PoseTarget


def _observation(rng: np.random.Generator) -> Observation:
    return Observation(forces=rng.normal(150.0, 40.0, size=(24, 3)), joint_angles=np.zeros(6),
                       hand_position=np.array([190.0, rng.uniform(-40, 40), -8.0]), joint_targets=np.zeros(6),
                       pose_target=PoseTarget(190.0, 0.0, -8.0), time=0.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="model file with its encoder beside it (default: "
                        "random paper-size TTNPB and encoder)")
    parser.add_argument("--encoder", default=None, help="encoder file (default: beside the model)")
    parser.add_argument("--steps", type=int, default=100, help="timed steps per estimator")
    parser.add_argument("--warmup", type=int, default=35, help="untimed first steps (buffer filling)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--refine-center", choices=REFINE_CENTERS, default=None,
                        help="also time hybrid with this refinement centre (as hybrid*)")
    parser.add_argument("--refine-radius-from", choices=REFINE_RADII, default=None,
                        help="also time hybrid with this refinement radius (as hybrid*)")
    parser.add_argument("--breakdown", action="store_true",
                        help="also time the hybrid estimator's parts alone (see the module docstring)")
    parser.add_argument("--smoke", action="store_true", help="a few steps only (checks that it runs)")
    args = parser.parse_args()
    if args.smoke:
        args.steps, args.warmup, args.breakdown = 3, 12, True
    torch.set_num_threads(args.threads)
    if args.model is None:
        torch.manual_seed(0)
        network = TTNPB(NetworkConfig()).eval()
        # a nominal held-out RMSE sizes hybrid's refinement radius (the cost does not depend on it)
        encoder = FittedEncoder(PBEncoder(EncoderConfig()).eval(), network, torch.zeros(1, 2),
                                {"validation_rmse": 0.05})
    else:
        model = load_model(args.model)
        network = model.network
        encoder = load_encoder_for(args.model, model, args.encoder)
    task = load_task(1)
    names: tuple[str, ...] = ("paper", "hybrid", "encoder")
    # each policy its own (shallow) copy of the encoder: a clock on one policy's passes times only those
    policies = {name: MPCPolicy(network, task, estimator=make_estimator(name, network,
                                                                        dataclasses.replace(encoder)))
                for name in names}
    clocks = {name: StepClock() for name in ("paper", "hybrid")} if args.breakdown else {}
    if args.breakdown:
        _clock_parts(policies["paper"].estimator, policies["hybrid"].estimator, clocks)
    if args.refine_center or args.refine_radius_from:
        default = RecognitionConfig()
        settings = RecognitionConfig(refine_center=args.refine_center or default.refine_center,
                                     refine_radius_from=args.refine_radius_from or default.refine_radius_from)
        names += ("hybrid*",)
        policies["hybrid*"] = MPCPolicy(network, task, estimator=make_estimator("hybrid", network, encoder,
                                                                                 settings))
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {name: [] for name in names}
    for step in range(args.warmup + args.steps):
        obs = _observation(rng)
        for name, policy in policies.items():
            if hasattr(policy.estimator, "detector"):  # a change every step would keep the buffer short
                policy.estimator.detector.reset()
            started = time.perf_counter()
            policy(step, obs)
            if step >= args.warmup:
                times[name].append(1e3 * (time.perf_counter() - started))
            if name in clocks:
                clocks[name].end_step(keep=step >= args.warmup)
    reference = float(np.median(times["paper"]))
    for name in names:
        ms = np.asarray(times[name])
        print(f"{name:<8} median {np.median(ms):6.2f} ms  p90 {np.percentile(ms, 90):6.2f} ms  "
              f"ratio to paper {np.median(ms) / reference:.3f}")
    if args.breakdown:
        for name, clock in clocks.items():
            for part, ms in clock.medians().items():
                print(f"{name} in its step: {part:<44} median {ms:6.3f} ms")
        repeats = 3 if args.smoke else 100
        for part, ms in hybrid_parts(policies["hybrid"].estimator, repeats).items():
            print(f"hybrid part: {part:<52} median {ms:6.3f} ms")


ESTIMATOR_STEP = "the estimator's work on the new transition"  # the whole of add_transition


class StepClock:
    """Time [ms] that named parts take within each step of one policy: :meth:`wrap` puts a clock around a
    method of an object the step reaches (an instance attribute in front of the class's method, so every
    call the step makes goes through it), and :meth:`end_step` closes the step's totals."""

    def __init__(self) -> None:
        self._current: dict[str, float] = {}
        self.steps: list[dict[str, float]] = []  # per kept step: part -> ms

    def wrap(self, owner, method: str, part: str) -> None:
        original = getattr(owner, method)

        def timed(*args, **kwargs):
            started = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                self._current[part] = self._current.get(part, 0.0) + 1e3 * (time.perf_counter() - started)

        setattr(owner, method, timed)

    def end_step(self, keep: bool) -> None:
        if keep:
            self.steps.append(self._current)
        self._current = {}

    def medians(self) -> dict[str, float]:
        """Median over the kept steps of each part's time (0 in a step that did not call it), and of the
        estimator's work less its timed parts (``the rest``)."""
        parts = list(dict.fromkeys(part for step in self.steps for part in step))
        table = np.array([[step.get(part, 0.0) for part in parts] for step in self.steps])  # (steps, parts)
        medians = dict(zip(parts, np.median(table, axis=0).tolist(), strict=True))
        if ESTIMATOR_STEP in parts and len(parts) > 1:
            whole = table[:, parts.index(ESTIMATOR_STEP)]  # (steps,)
            timed_parts = table.sum(axis=1) - whole  # (steps,) the parts within it
            medians["the rest"] = float(np.median(whole - timed_parts))
        return medians


def _clock_parts(paper_estimator, hybrid_estimator, clocks: dict[str, StepClock]) -> None:
    """Clocks on the parts of the paper's and the hybrid's estimator steps (see the module docstring)."""
    clocks["paper"].wrap(paper_estimator, "add_transition", ESTIMATOR_STEP)
    clocks["paper"].wrap(paper_estimator, "update", "the paper's update (3 epochs)")
    hybrid, paper = clocks["hybrid"], hybrid_estimator.paper
    hybrid.wrap(hybrid_estimator, "add_transition", ESTIMATOR_STEP)
    hybrid.wrap(paper, "update", "the paper's update (3 epochs)")
    hybrid.wrap(paper, "newest_errors_for", "detector: prediction for 2 PBs")
    hybrid.wrap(hybrid_estimator.encoder, "embed", "encoder: the new transition's embedding")
    hybrid.wrap(hybrid_estimator.encoder, "pb_of", "encoder: both PBs from the embeddings")
    hybrid.wrap(paper, "limit_to", "projection onto the disc")


def hybrid_parts(estimator, repeats: int) -> dict[str, float]:
    """Median [ms] of each part of a hybrid step, called alone ``repeats`` times on the estimator's buffer
    as it is (the calls leave the buffer as they found it; the update moves the PB, which costs the same)."""
    paper, detector = estimator.paper, estimator.detector_config
    pbs = torch.tensor(np.stack([estimator.pb, estimator.pb]))  # (2, 2): the null and the alternative
    rows, recent, window = detector.rows, detector.recent, estimator.encoder.window
    parts = {
        "the paper's update (3 epochs on the buffer)": paper.update,
        f"detector: prediction for 2 PBs over {rows} steps": lambda: paper.newest_errors_for(pbs, rows),
        "encoder: the newest transition's embedding":
            lambda: estimator.encoder.embed(*(part[None] for part in paper.newest_transition())),
        f"encoder: PB of the newest {recent} from their embeddings (the alternative)":
            lambda: estimator.encoder.pb_of(estimator._newest_embeddings(recent)),
        f"encoder: PB of the newest {window} from their embeddings (the window)":
            lambda: estimator.encoder.pb_of(estimator._newest_embeddings(window)),
        "projection onto the disc":
            lambda: paper.limit_to(estimator.refine_center_pb(), estimator.current_refine_radius()),
    }
    medians = {}
    for name, call in parts.items():
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            call()
            times.append(1e3 * (time.perf_counter() - started))
        medians[name] = float(np.median(times))
    return medians


if __name__ == "__main__":
    main()
