"""BOA's simple regret on Hartmann-6 with and without the local polish of the acquisition (polish.py).

BOA in-process (``Optimizer`` ask/tell, no server) maximizes minus the standard Hartmann-6 function, whose
maximum is 3.32237, over [-1, 1]^6 mapped onto [0, 1]^6 (u = (theta + 1) / 2). The return told is exact (no
noise). The simple regret after ``--trials`` trials is 3.32237 minus the best return told; medians and
interquartile ranges over ``--seeds`` seeds (the spec's seed), polish on and off, the same seeds for both.
Then the ask time the polish adds: BOA on Hartmann-6 told ``n`` random thetas, the median of a few warm asks
(the data version kept, so the GP fit is not in it) with the polish and without.

Run with one BLAS thread (``OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from tqdm import tqdm

from mboa.bench.peers import hartmann6
from mboa.bench.results import print_above, write_result
from mboa.client.schema import StudySpec
from mboa.service.optimizer import Optimizer

HARTMANN6_MAX = 3.32237


def hartmann6_return(theta: np.ndarray) -> np.ndarray:
    """Minus the standard Hartmann-6 function at u = (theta + 1) / 2, for thetas (k, 6) in [-1, 1]^6."""
    return -hartmann6((np.atleast_2d(theta) + 1.0) / 2.0)


def spec(seed: int, polish: bool, kernel: str = "se", n_random: int = 1, budget: int = 400) -> StudySpec:
    """A BOA study of a 6-parameter black box: a linear policy's shape with 6 parameters, no model."""
    return StudySpec.model_validate(
        {
            "name": f"hartmann6-{seed}",
            "algorithm": "boa",
            "seed": seed,
            "policy": {
                "family": "linear_gaussian",
                "observation_size": 6,
                "features": [f"s[{i}]" for i in range(6)],
                "action_low": [-1.0],
                "action_high": [1.0],
            },
            "gp": {"kernel": kernel},
            "acquisition": {"budget": budget, "polish": polish},
            "initial_design": {"n_random": n_random},
        }
    )


def regret(seed: int, polish: bool, trials: int, **spec_args) -> float:
    """3.32237 minus the best return of a BOA study of ``trials`` trials."""
    optimizer = Optimizer(spec(seed, polish, **spec_args))
    best = -np.inf
    for _ in range(trials):
        suggestion = optimizer.ask()
        value = float(hartmann6_return(suggestion.theta)[0])
        optimizer.tell(suggestion.key, value)
        best = max(best, value)
    return HARTMANN6_MAX - best


def ask_seconds(n: int, polish: bool, repeats: int) -> float:
    """The median time of a warm BOA ask (data version kept) on Hartmann-6 told n random thetas."""
    optimizer = Optimizer(spec(0, polish, n_random=n))
    for _ in range(n):
        suggestion = optimizer.ask()
        optimizer.tell(suggestion.key, float(hartmann6_return(suggestion.theta)[0]))
    optimizer.abandon(optimizer.ask().key, requeue=False)  # builds the data version and its base search
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        suggestion = optimizer.ask()
        times.append(time.perf_counter() - started)
        optimizer.abandon(suggestion.key, requeue=False)
    return float(np.median(times))


def quartiles(values: list[float]) -> str:
    q1, q2, q3 = np.percentile(values, [25, 50, 75])
    return f"{q2:.2e} | {q1:.2e} - {q3:.2e}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--trials", type=int, default=60)
    parser.add_argument("--kernels", default="se,se_ard", help="comma-separated gp.kernel values")
    parser.add_argument("--sizes", default="50,200", help="n of the ask-time measurement")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    load = os.getloadavg()
    started = time.perf_counter()
    table = [
        f"| gp.kernel | polish | regret after {args.trials} trials: median | IQR | per seed |",
        "|---|---|---|---|---|",
    ]
    kernels = args.kernels.split(",")
    sizes = [int(size) for size in args.sizes.split(",") if size]
    # A bar of runs (kernels x polish x seeds studies, then sizes x polish ask timings) on stderr, only on a
    # terminal (disable=None), advanced between the runs; the tables' lines are printed above it.
    bar = tqdm(
        total=len(kernels) * 2 * args.seeds + len(sizes) * 2,
        desc="BOA on Hartmann-6",
        unit="run",
        disable=None,
    )
    for kernel in kernels:
        for polish in (False, True):
            bar.set_postfix_str(f"{kernel}, polish {'on' if polish else 'off'}", refresh=False)
            regrets = []
            for seed in range(args.seeds):
                regrets.append(regret(seed, polish, args.trials, kernel=kernel))
                bar.update()
            per_seed = " ".join(f"{r:.1e}" for r in regrets)
            table.append(f"| {kernel} | {'on' if polish else 'off'} | {quartiles(regrets)} | {per_seed} |")
            print_above(bar, table[-1], flush=True)
    timing = ["| n | ask, polish off [ms] | ask, polish on [ms] | added [ms] |", "|---|---|---|---|"]
    for n in sizes:
        bar.set_postfix_str(f"ask time at n {n}", refresh=False)
        off = ask_seconds(n, False, args.repeats)
        bar.update()
        on = ask_seconds(n, True, args.repeats)
        bar.update()
        timing.append(f"| {n} | {off * 1e3:.1f} | {on * 1e3:.1f} | {(on - off) * 1e3:.1f} |")
        print_above(bar, timing[-1], flush=True)
    bar.close()
    blas = ", ".join(f"{v}={os.environ.get(v, 'unset')}" for v in BLAS_VARIABLES)
    context = (
        f"BOA in-process on Hartmann-6 (maximum {HARTMANN6_MAX}, [-1, 1]^6 mapped onto [0, 1]^6, exact "
        f"returns), acquisition budget 400, initial design 1 random theta, seeds 0-{args.seeds - 1}; the "
        f"polish at its defaults (3 starts, twice the budget: at most 800 points per ask). {blas}. Machine: "
        f"{os.cpu_count()} cores; load average (1, 5, 15 min) at the start {load[0]:.2f}, {load[1]:.2f}, "
        f"{load[2]:.2f}, at the end " + ", ".join(f"{v:.2f}" for v in os.getloadavg()) + f"; "
        f"{time.perf_counter() - started:.0f} s in all."
    )
    timing_context = (
        f"The ask time the polish adds: BOA (gp.kernel se, budget 400) on Hartmann-6 told n random thetas, "
        f"the median of {args.repeats} warm asks (the data version and its base search kept, each ask "
        f"abandoned again, so each is the ask's own 10% DIRECT search and, with the polish, the polish)."
    )
    if args.write:
        write_result(
            args.write,
            "The local polish of the acquisition: regret on Hartmann-6 and ask time",
            "mboa.bench.polish_regret",
            argv,
            context,
            "\n".join(table),
            timing_context,
            "\n".join(timing),
        )
    return 0


BLAS_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

if __name__ == "__main__":
    sys.exit(main())
