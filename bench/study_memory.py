"""What an open study holds in the server's memory per complete trial, measured in-process (tracemalloc).

Studies on a real SQLite file, asked and told through ``Studies`` as the transports do (every ask with a
request id, every tell with its trajectory); nothing is retired. For each kind of study: the traced bytes
the ``--trials`` complete trials added (after a first study's one-off allocations), divided by their
number. A BOA study holds its thetas, returns and request ids; an MBOA study also keeps every episode,
which its models are learned from, so its memory per trial is the episode's arrays.

    python -m mboa.bench.study_memory --write docs/results/study_memory.md
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import sys
import tempfile
import tracemalloc
from pathlib import Path

import numpy as np

MODULE = "mboa.bench.study_memory"


def boa_spec(name: str, trials: int):
    from mboa.sims.cartpole import preset

    return preset(
        name=name, algorithm="boa", model=None, initial_design={"n_random": trials}, max_trials=trials
    )


def mboa_spec(name: str, trials: int):
    from mboa.sims.cartpole import preset

    # Inside the initial design, so that the asks are random thetas and no model is fitted: what is measured
    # is what the study keeps, not what an ask computes.
    return preset(name=name, initial_design={"n_random": trials}, max_trials=trials)


def held_per_trial(make_spec, trials: int, steps: int) -> float:
    from mboa.bench.soak import random_trajectory
    from mboa.service.store import open_store
    from mboa.service.studies import Studies

    with tempfile.TemporaryDirectory(prefix="mboa-memory-") as tmp:
        studies = Studies(open_store(f"sqlite:///{Path(tmp) / 'm.db'}"), prefetch=False)
        trajectory = random_trajectory(steps, 0)
        value = float(np.sum(trajectory.arrays()[2]))  # the return: its rewards' sum

        def complete(name: str, n: int) -> None:
            studies.create(make_spec(name, n))
            for k in range(n):
                trial = studies.ask(name, request_id=f"{name}-{k:032x}")
                studies.tell(name, trial.id, value, trajectory, secret=json.loads(trial.info_json)["secret"])

        try:
            complete("warm", 50)
            gc.collect()
            tracemalloc.start()
            start = tracemalloc.get_traced_memory()[0]
            complete("measured", trials)
            gc.collect()
            held = tracemalloc.get_traced_memory()[0] - start
            tracemalloc.stop()
        finally:
            studies.close()
    return held / trials


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m {MODULE}", description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=1000, help="complete trials of the measured study")
    parser.add_argument("--steps", type=int, default=50, help="steps of every told episode")
    parser.add_argument("--write", metavar="FILE", help="write the table to this Markdown file")
    args = parser.parse_args(argv)
    from mboa.bench.soak import git_commit

    rows = []
    for kind, make_spec in (
        ("BOA (se kernel, no model)", boa_spec),
        ("MBOA (the cart-pole preset)", mboa_spec),
    ):
        per_trial = held_per_trial(make_spec, args.trials, args.steps)
        rows.append(f"| {kind} | {args.trials} | {args.steps} | {per_trial:.0f} |")
        print(rows[-1], flush=True)
    episode_bytes = 8 * ((args.steps + 1) * 4 + args.steps * 1 + args.steps)
    table = "\n".join(
        [
            "| study (cart-pole's shapes: 4 parameters, 4 state variables, 1 action) | complete trials | "
            "steps an episode | bytes held per complete trial |",
            "|---|---|---|---|",
            *rows,
        ]
    )
    notes = (
        f"An episode of {args.steps} steps is {episode_bytes} bytes of float64 arrays (states, actions, rewards). "
        "What the rest is: the request ids' index (16 bytes an id, and the last 256 in a dict), the "
        "optimizer's columns (grown by doubling) and, for MBOA, each episode's array objects.\n\n"
        f"Machine: {platform.machine()}, Python {platform.python_version()}; commit {git_commit()}."
    )
    if args.write:
        from mboa.bench.results import write_result

        write_result(args.write, "Memory an open study holds per complete trial", MODULE, argv, table, notes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
