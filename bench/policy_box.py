"""How much of the search box [-1, 1]^d is already a good policy: thetas drawn uniformly, one episode each,
all stepped together on the task's vectorized simulator.

A measure of how hard a task's preset makes it for a method that searches the box blindly (BOA's first
episodes, random search): on cart-pole, the share of thetas that balance the pole for the whole horizon.

    python -m mboa.bench.policy_box [--task cartpole] [--thetas 4000] [--seed 0] [--write FILE]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from tqdm import tqdm

from mboa.bench.results import write_result


def box_returns(task_name: str, n_thetas: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(returns, lengths) of one episode for each of ``n_thetas`` thetas uniform in [-1, 1]^d."""
    from mboa.client.policies import Policy
    from mboa.sims import get_task

    task = get_task(task_name)
    spec = task.preset(name=task_name, algorithm="boa", seed=seed)
    policy = Policy(spec.policy)
    rng = np.random.default_rng([seed, 11])
    thetas = rng.uniform(-1.0, 1.0, (n_thetas, policy.n_params))
    batch = task.make_env.batch_class(batch=n_thetas)
    states = batch.reset(rng)
    returns, lengths = np.zeros(n_thetas), np.zeros(n_thetas, dtype=int)
    # A bar of the batch's time steps on stderr, only on a terminal (disable=None); it stops short of the
    # horizon when every episode has ended.
    steps = tqdm(range(batch.horizon), desc=f"{task_name}: {n_thetas} episodes", unit="step", disable=None)
    for _ in steps:
        running = ~batch.ended
        if not running.any():
            break
        actions = policy.act(thetas, states, policy.draw_noise(rng, (n_thetas,)))
        states, rewards, _, _ = batch.step(actions)
        returns += rewards
        lengths += running
    steps.close()
    return returns, lengths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="cartpole")
    parser.add_argument("--thetas", type=int, default=4000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    returns, lengths = box_returns(args.task, args.thetas, args.seed)
    horizon = int(lengths.max())
    full = lengths >= horizon
    quantiles = np.quantile(returns, [0.5, 0.9, 0.99])
    lines = [
        "| task | thetas | share lasting the longest length | expected episodes of blind search to the first such "
        "| return: median / 90% / 99% quantile / best |",
        "|---|---|---|---|---|",
        f"| {args.task} ({horizon} steps) | {args.thetas} | {full.mean():.2%} | "
        f"{1 / full.mean() if full.any() else float('inf'):.0f} | "
        + " / ".join(f"{q:.1f}" for q in quantiles)
        + f" / {returns.max():.1f} |",
    ]
    text = "\n".join(lines)
    print(text)
    if args.write:
        context = "Thetas uniform in [-1, 1]^d, one episode each, the task's BOA preset policy (its noise included)."
        write_result(
            args.write,
            "How much of the search box is a good policy",
            "mboa.bench.policy_box",
            argv,
            text,
            context,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
