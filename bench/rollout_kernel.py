"""The model rollouts of eq. 11 in one MBOA ask, computed by each implementation: why the compiled kernel.

A real MBOA cart-pole study (the preset) is run for ``n`` trials; one cold ask is then made and every call
it makes to ``model_mean`` (the stored thetas, each DIRECT batch, the polish) is recorded with its
arguments. Those same calls are replayed, in one process with BLAS pinned to one thread, by

* the compiled kernel as the optimizer runs it (rollout_kernel.py, 64 episodes stepped together), and the
  same with all of the ask's thetas from the drawn start states in one call (what batching DIRECT's
  iterations would give it: the call count hardly matters to the kernel);
* the same kernel stepping one episode at a time (1 slot): the table lookups paid at every step of every
  episode, which is what a per-episode compiled loop costs;
* the numpy implementation (rollouts.model_mean_numpy), call by call, as the optimizer ran before the kernel;
* the numpy implementation with all of the ask's thetas in one call (what batching DIRECT's iterations
  could at best give the numpy form, ignoring that DIRECT cannot know its later points in advance);

and a plain numpy matrix product of the same number of rows as the simulated steps (the transition model's
product alone, (rows x features) @ (features x state)), the arithmetic floor of a vectorized step. The
one-call rows leave out the calls from the stored trials' own first states, so they do slightly less work.

    python -m mboa.bench.rollout_kernel [--sizes 50,200] [--repeats 3] [--write docs/results/rollout_kernel.md]
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402
from tqdm import tqdm  # noqa: E402

import mboa.service.optimizer.mboa as mboa_module  # noqa: E402
from mboa.bench.ask_latency import study_history  # noqa: E402
from mboa.bench.results import print_above, write_result  # noqa: E402
from mboa.service.optimizer import Optimizer  # noqa: E402
from mboa.service.optimizer.rollouts import compiled_kernel, model_mean_numpy  # noqa: E402
from mboa.sims.cartpole import preset  # noqa: E402


def recorded_calls(history, n: int, seed: int) -> list[tuple]:
    """The arguments of every model_mean call of one cold ask at n trials."""
    calls = []
    original = mboa_module.model_mean

    def record(*args, **kwargs):
        calls.append((args, kwargs))
        return original(*args, **kwargs)

    mboa_module.model_mean = record
    try:
        optimizer = Optimizer(preset(name="bench", seed=seed))
        for theta, ret, episode in history[:n]:
            optimizer.observe(theta, ret, episode)
        optimizer.ask(key=10_000)
    finally:
        mboa_module.model_mean = original
    return calls


def _rows(args, kwargs):
    thetas, model, policy, termination, draws = args[:5]
    horizon_reward = args[5] if len(args) > 5 else kwargs.get("horizon_reward", 0.0)
    starts = args[6] if len(args) > 6 else kwargs.get("starts")
    M, N = len(thetas), draws.n_rollouts
    row_starts = np.tile(draws.initial_states, (M, 1)) if starts is None else np.repeat(starts, N, axis=0)
    return thetas, model, policy, termination, draws, horizon_reward, starts, row_starts


def replay(calls, repeats: int) -> dict[str, float]:
    """Seconds (median of ``repeats``) of each implementation over all the calls, and the steps simulated."""
    prepared = [_rows(*call) for call in calls]
    kernels = [compiled_kernel(p[1], p[2], p[3]) for p in prepared]
    pairs = list(zip(kernels, prepared, strict=True))
    steps = sum(k.episode_returns(p[0], p[7], p[4].policy_noise, p[5])[1] for k, p in pairs)

    def kernel(slots):
        for k, p in pairs:
            k.episode_returns(p[0], p[7], p[4].policy_noise, p[5], slots)

    def numpy_per_call():
        for p in prepared:
            model_mean_numpy(p[0], p[1], p[2], p[3], p[4], p[5], p[6])

    plain = [p for p in prepared if p[6] is None]  # the calls from the drawn initial states (DIRECT, polish)
    everything = np.vstack([p[0] for p in plain])

    def numpy_one_call():
        p = plain[0]
        model_mean_numpy(everything, p[1], p[2], p[3], p[4], p[5])

    everything_starts = np.tile(plain[0][4].initial_states, (len(everything), 1))

    def kernel_one_call():
        p, k = plain[0], kernels[prepared.index(plain[0])]
        k.episode_returns(everything, everything_starts, p[4].policy_noise, p[5])

    model = prepared[0][1]
    features = np.random.default_rng(0).normal(size=(steps, len(model.transition_features)))
    weights = model.transition_weights.T.copy()
    timings = {}
    for name, run in (
        ("kernel, 64 slots (as the optimizer runs it)", lambda: kernel(64)),
        ("kernel, all thetas of the ask in one call", kernel_one_call),
        ("kernel, 1 slot (one episode at a time)", lambda: kernel(1)),
        ("numpy, call by call (before the kernel)", numpy_per_call),
        ("numpy, all thetas of the ask in one call", numpy_one_call),
        ("numpy matrix product alone, rows = steps simulated", lambda: features @ weights),
    ):
        seconds = []
        for _ in range(repeats):
            started = time.perf_counter()
            run()
            seconds.append(time.perf_counter() - started)
        timings[name] = float(np.median(seconds))
    timings["steps"] = steps
    timings["thetas"] = int(sum(len(p[0]) for p in prepared))
    timings["calls"] = len(prepared)
    return timings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="50,200")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    threadpool_limits(1)
    load_before, started = os.getloadavg(), time.perf_counter()
    sizes = [int(s) for s in args.sizes.split(",")]
    # Bars on stderr, only on a terminal (disable=None): the study's history, then the sizes replayed (the
    # tables are printed above the bar).
    with tqdm(total=max(sizes), desc="MBOA cart-pole history", unit="trial", disable=None) as bar:
        history = study_history(max(sizes), args.seed, bar)
    sections = []
    bar = tqdm(sizes, desc="one ask's rollouts, replayed", unit="size", disable=None)
    for n in bar:
        timings = replay(recorded_calls(history, n, args.seed), args.repeats)
        steps, base = timings.pop("steps"), timings["kernel, 64 slots (as the optimizer runs it)"]
        thetas, calls = timings.pop("thetas"), timings.pop("calls")
        lines = [
            f"### {n} stored trials: {calls} calls, {thetas} thetas, {steps:,} simulated steps",
            "",
            "| implementation | seconds | steps per second | / kernel |",
            "|---|---|---|---|",
        ]
        for name, seconds in timings.items():
            lines.append(f"| {name} | {seconds:.4f} | {steps / seconds:,.0f} | {seconds / base:.2f}x |")
        sections.append("\n".join(lines))
        print_above(bar, sections[-1], flush=True)
    bar.close()
    context = (
        "One process, BLAS pinned to one thread; medians of the repeats. The calls are those of one cold ask "
        "of a real MBOA cart-pole study (preset: horizon 1000, 6 rollouts, DIRECT budget 400).\n"
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy "
        f"{np.__version__}; load average before {load_before[0]:.2f}, after {os.getloadavg()[0]:.2f}; wall time "
        f"{time.perf_counter() - started:.0f} s."
    )
    print(context)
    if args.write:
        write_result(
            args.write,
            "The model rollouts of one MBOA ask, by implementation",
            "mboa.bench.rollout_kernel",
            argv,
            *sections,
            context,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
