"""What the optimizer's one-BLAS-thread limit (service/optimizer/blas.py) is worth to a program that uses
``Optimizer`` in its own process without pinning BLAS: BOA's cold ask at n completed trials with the caller's
BLAS at its default (OpenBLAS: one thread per core) against the same ask under the limit, side by side in
one run. Unlike the other benchmarks this one leaves the BLAS variables alone: the unpinned caller is the
point. Each ask is cold (the data version's GP fit included); medians of ``--repeats``.

    python -m mboa.bench.blas_threads [--sizes 25,50,100,200] [--repeats 5] [--write docs/results/blas_threads.md]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

import numpy as np
from threadpoolctl import threadpool_info
from tqdm import tqdm

import mboa.service.optimizer.mboa as optimizer_module
from mboa.bench.results import print_above, write_result
from mboa.service.optimizer import Optimizer
from mboa.sims.cartpole import preset

LIMITED = optimizer_module.one_blas_thread


def cold_ask_seconds(n: int, repeats: int, limited: bool) -> float:
    """The median time of a cold BOA ask (cart-pole's policy shape, acquisition budget 200) at n trials."""
    optimizer_module.one_blas_thread = LIMITED if limited else contextlib.nullcontext
    try:
        spec = preset(
            name="blas", algorithm="boa", acquisition={"budget": 200}, initial_design={"n_random": n}
        )
        optimizer, rng = Optimizer(spec), np.random.default_rng(0)
        for _ in range(n):
            suggestion = optimizer.ask()
            optimizer.tell(suggestion.key, float(rng.normal()))
        times = []
        for _ in range(repeats):
            optimizer._data = None  # cold: the data version (its GP fit) is computed again
            started = time.perf_counter()
            suggestion = optimizer.ask()
            times.append(time.perf_counter() - started)
            optimizer.abandon(suggestion.key, requeue=False)
        return float(np.median(times))
    finally:
        optimizer_module.one_blas_thread = LIMITED


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="25,50,100,200")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    threads = sorted({pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"})
    load = os.getloadavg()
    lines = [
        "| n | caller's BLAS threads: ask [s] | limited to one: ask [s] | ratio |",
        "|---|---|---|---|",
    ]
    cold_ask_seconds(10, 1, True)  # warm-up: imports, first allocations
    sizes = [int(size) for size in args.sizes.split(",")]
    # A bar of sizes on stderr, only on a terminal (disable=None); the table's lines are printed above it.
    bar = tqdm(sizes, desc="BOA cold asks, caller's BLAS and one thread", unit="size", disable=None)
    for n in bar:
        free, limited = cold_ask_seconds(n, args.repeats, False), cold_ask_seconds(n, args.repeats, True)
        lines.append(f"| {n} | {free:.3f} | {limited:.3f} | {free / limited:.1f}x |")
        print_above(bar, lines[-1], flush=True)
    bar.close()
    context = (
        f"BOA cold asks in one process; the caller's BLAS threads {threads} (not pinned); medians of "
        f"{args.repeats}. Machine: {os.cpu_count()} cores; load average (1, 5, 15 min) at the start "
        f"{load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f}, at the end "
        + ", ".join(f"{v:.2f}" for v in os.getloadavg())
        + "."
    )
    if args.write:
        write_result(
            args.write, "One BLAS thread per ask", "mboa.bench.blas_threads", argv, context, "\n".join(lines)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
