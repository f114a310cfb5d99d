"""DYNA-Q planning with MBOA's learned linear models against planning with the task's own physics: whether
what limits DYNA-Q on a task is its model or its CMAC Q-function (docs/results/paper.md, cart-pole).

    python -m mboa.bench.dynaq_model [--task cartpole] [--seeds 30] [--episodes 50] [--write FILE]
"""

from __future__ import annotations

import argparse
import sys
import time

from tqdm import tqdm

from mboa.bench.results import print_above, write_result

EPISODES_SHOWN = (5, 10, 25, 50)


def main(argv: list[str] | None = None) -> int:
    from mboa.bench.baselines import dynaq
    from mboa.bench.paper import confidence_band

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="cartpole")
    parser.add_argument("--seeds", type=int, default=30)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    shown = [k for k in EPISODES_SHOWN if k <= args.episodes]
    lines = [
        "| planning model | "
        + " | ".join(f"mean return at {k} (95% CI)" for k in shown)
        + " | best return of any episode | seconds |",
        "|---|" + "---|" * (len(shown) + 2),
    ]
    # A bar of planning models on stderr, only on a terminal; the table's lines are printed above it.
    bar = tqdm(("learned", "simulator"), desc=f"DYNA-Q on {args.task}", unit="model", disable=None)
    for model in bar:
        started = time.perf_counter()
        returns = dynaq.run(args.task, list(range(args.seeds)), args.episodes, params={"model": model})
        seconds = time.perf_counter() - started
        mean, half = confidence_band(returns)
        cells = [f"{mean[k - 1]:.1f} (+-{half[k - 1]:.1f})" for k in shown]
        lines.append(f"| {model} | " + " | ".join(cells) + f" | {returns.max():.1f} | {seconds:.0f} |")
        print_above(bar, lines[-1], flush=True)
    bar.close()
    text = "\n".join(lines)
    context = (
        f"DYNA-Q with its TUNED parameters on {args.task}, seeds 0-{args.seeds - 1} stepped together (the seeds of "
        "mboa bench paper, in one chunk), 200 000 planning updates after each trial from states of the run's "
        "dictionary; 'learned' plans with MBOA's linear models of the trial's data, 'simulator' with the task's "
        "physics."
    )
    if args.write:
        write_result(
            args.write,
            "DYNA-Q: learned model against the simulator",
            "mboa.bench.dynaq_model",
            argv,
            text,
            context,
        )
    print(context)
    return 0


if __name__ == "__main__":
    sys.exit(main())
