"""Whether ``torch.compile`` speeds up the planner's rollout: the MPC's batch-4 rollout of the folded TTNPB
(``FoldedTTNPB.rollout_from`` without a gradient, what each line-search iteration evaluates) run eagerly
(the folded network's PyTorch code, ``FoldedTTNPB(network, compiled=False)``), compiled by Inductor, and
compiled with Inductor's ``freezing`` (weights as constants, pre-packed for oneDNN), on one core; and, as
the control loop runs it, as the numba kernel of :mod:`ttnpb.model.kernels`.

    taskset -c 0 .venv/bin/python benchmarks/bench_compile.py [--model runs/demo/replica0/model/ttnpb.pt]
        [--calls 2000] [--smoke]

Prints the eager rollout's median time [µs] and the numba kernel's, timed in turn with it; then, for each
Inductor way, the median time of one rollout
and that of the eager rollout timed in turn with it (rounds of 50 calls each, so both see the same drift of
the machine), their ratio, the compilation's wall time [s] (Inductor keeps a cache on disk: a later run
compiles faster) and the largest difference of the predicted forces from the eager ones. Without --model
the paper-size TTNPB with random weights is used (the cost does not depend on the weights). Inductor
generates and compiles C++ at the first call, so it needs a C++ compiler; without one the script says so
and times the eager rollout alone. Measured figures and why the control loop does not
compile: benchmarks/README.md (Control step).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from ttnpb.model.checkpoint import ModelFileError, load_model
from ttnpb.model.folded import FoldedTTNPB
from ttnpb.model.network import TTNPB, NetworkConfig

BATCH = 4  # the line search's candidates per iteration (the planner's 5 step sizes, γ = 0 known)


def _medians_us(ways: dict[str, Callable[[], object]], calls: int) -> dict[str, float]:
    """Median wall time of one call of each way [µs]: ``calls`` calls each, in rounds of 50 calls per way
    in turn, so that every way sees the same drift of the machine; 20 untimed calls each first (numba
    and Inductor compile at the first). Runs in inference mode."""
    times: dict[str, list[float]] = {name: [] for name in ways}
    with torch.inference_mode():
        for way in ways.values():
            for _ in range(20):
                way()
        while len(times[next(iter(ways))]) < calls:
            for name, way in ways.items():
                for _ in range(min(50, calls)):
                    started = time.perf_counter()
                    way()
                    times[name].append(time.perf_counter() - started)
    return {name: statistics.median(values) * 1e6 for name, values in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=None, help="model file (default: random paper-size TTNPB)")
    parser.add_argument("--calls", type=int, default=2000, help="timed rollouts per way")
    parser.add_argument("--horizon", type=int, default=4, help="rollout steps (the paper's N_step = 4)")
    parser.add_argument("--smoke", action="store_true", help="a small network, one step, few calls")
    args = parser.parse_args()
    if args.calls < 1 or args.horizon < 1:
        parser.error(f"--calls {args.calls}, --horizon {args.horizon}: expected at least 1 each")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    if args.smoke:
        network = TTNPB(NetworkConfig(encoder_units=(16, 8), lstm_units=8, decoder_units=(16,))).eval()
        args.calls, args.horizon = 20, 1
    else:
        try:
            network = load_model(args.model).network if args.model else TTNPB(NetworkConfig()).eval()
        except ModelFileError as error:
            parser.error(str(error))
    folded, kernel_folded = FoldedTTNPB(network, compiled=False), FoldedTTNPB(network)
    forces = torch.randn(1, network.config.n_force) * 50.0  # (1, 72) F_t [sensor unit]
    position = torch.randn(1, network.config.x_width)  # (1, N_x)
    start = folded.start(forces, position, torch.zeros(1, network.config.n_pb))
    kernel_start = kernel_folded.start(forces, position, torch.zeros(1, network.config.n_pb))
    inputs = torch.randn(BATCH, args.horizon, network.config.n_input)  # (B, H, 3)

    def eager(u: torch.Tensor) -> torch.Tensor:  # (B, H, 3) -> (B, H, 72)
        return folded.rollout_from(start, u)[0]

    def kernel(u: torch.Tensor) -> torch.Tensor:  # the same, as the numba kernel
        return kernel_folded.rollout_from(kernel_start, u)[0]

    with torch.inference_mode():
        reference = eager(inputs)
        kernel_difference = float((kernel(inputs) - reference).abs().max())  # compiles it at the first call
    print(f"torch {torch.__version__}, 1 thread, batch {BATCH}, horizon {args.horizon}")
    medians = _medians_us({"eager": lambda: eager(inputs), "kernel": lambda: kernel(inputs)}, args.calls)
    print(f"eager rollout: median {medians['eager']:.1f} µs; numba kernel (ttnpb.model.kernels, the control "
          f"loop's): median {medians['kernel']:.1f} µs, eager / kernel "
          f"{medians['eager'] / medians['kernel']:.2f}x, largest difference of the forces from eager "
          f"{kernel_difference:.2g}")
    from torch._inductor import cpp_builder

    try:
        cpp_builder.get_cpp_compiler()
    except Exception as error:  # noqa: BLE001 - any reason Inductor cannot build C++
        print(f"compiled rollouts skipped: no C++ compiler for Inductor ({error})")
        return
    import torch._inductor.config as inductor_config

    for name, freezing in (("compiled", False), ("compiled, freezing", True)):
        torch._dynamo.reset()  # one compiled version of the rollout at a time
        inductor_config.freezing = freezing
        compiled = torch.compile(eager, dynamic=False, fullgraph=True)
        started = time.perf_counter()
        with torch.inference_mode():
            result = compiled(inputs)  # the compilation happens here
        seconds = time.perf_counter() - started
        difference = float((result - reference).abs().max())
        medians = _medians_us({"eager": lambda: eager(inputs), name: lambda f=compiled: f(inputs)},  # in turn
                              args.calls)
        print(f"{name} rollout: median {medians[name]:.1f} µs against eager's {medians['eager']:.1f} µs in "
              f"turn, eager / {name} {medians['eager'] / medians[name]:.2f}x; compiled in {seconds:.1f} s; "
              f"largest difference of the forces from eager {difference:.2g}")
    inductor_config.freezing = False


if __name__ == "__main__":
    main()
