"""The best return MBOA and BOA reach in a few episodes on each of the paper's tasks, per seed.

Each run is the in-process study of ``mboa demo --workers 0`` (the task's preset, the optimizer and the
environment directly), so it is deterministic for a seed.

    python -m mboa.bench.task_returns [--episodes 20] [--seeds 0,1,2] [--write docs/results/task_returns.md]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from tqdm import tqdm

from mboa.bench.demo import run_in_process
from mboa.bench.results import print_above, write_result
from mboa.sims import tasks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--tasks", default=",".join(tasks()))
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    started = time.monotonic()
    lines = [
        f"| task | algorithm | best return in {args.episodes} episodes, per seed {seeds} | mean of the per-seed "
        "best | episode of the best, per seed | mean return of all episodes (the learning curve's level) "
        "| median ask [s] | median beta |",
        "|---|---|---|---|---|---|---|---|",
    ]
    task_names = args.tasks.split(",")
    # A bar of episodes on stderr, only on a terminal (disable=None), advanced after each tell; the table's
    # lines are printed above it.
    bar = tqdm(
        total=len(task_names) * 2 * len(seeds) * args.episodes,
        desc="in-process studies",
        unit="episode",
        disable=None,
    )
    for task in task_names:
        for algorithm in ("mboa", "boa"):
            bar.set_postfix_str(f"{task} {algorithm}", refresh=False)
            records = [
                run_in_process(task, args.episodes, seed, algorithm, lambda _record: bar.update())
                for seed in seeds
            ]
            bests = [r.best for r in records]
            at = [int(np.argmax(r.returns)) + 1 for r in records]
            asks = [
                s
                for r in records
                for s, src in zip(r.ask_seconds, r.sources, strict=True)
                if src == "acquisition"
            ]
            betas = [b for r in records for b in r.beta if b is not None]
            beta = f"{np.median(betas):.2f}" if betas else "-"
            lines.append(
                f"| {task} | {algorithm} | {', '.join(f'{b:.1f}' for b in bests)} | {np.mean(bests):.1f} | "
                f"{', '.join(map(str, at))} | {np.mean([np.mean(r.returns) for r in records]):.1f} | "
                f"{np.median(asks):.3f} | {beta} |"
            )
            print_above(bar, lines[-1], flush=True)
    bar.close()
    text = "\n".join(lines)
    wall = time.monotonic() - started
    context = f"In-process studies (`mboa demo --workers 0`), the tasks' presets; wall {wall:.0f} s."
    print(context)
    if args.write:
        title = "Best return per task in a few episodes"
        write_result(args.write, title, "mboa.bench.task_returns", argv, text, context)
    return 0


if __name__ == "__main__":
    sys.exit(main())
