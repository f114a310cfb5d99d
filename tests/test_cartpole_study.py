"""Behaviour on the paper's cart-pole (section 4.2): MBOA balances within a few episodes, BOA does worse.

Asserts episodes and returns, never seconds.
"""

from __future__ import annotations

import numpy as np

from tests.conftest import run_studies

SEEDS = range(5)
EPISODES = 10


def test_mboa_balances_the_pole_within_ten_episodes_and_boa_does_worse():
    runs = [("cartpole", EPISODES, seed, algorithm) for algorithm in ("mboa", "boa") for seed in SEEDS]
    records = dict(zip([(run[3], run[2]) for run in runs], run_studies(runs), strict=True))
    mboa = {seed: records["mboa", seed] for seed in SEEDS}
    boa = {seed: records["boa", seed] for seed in SEEDS}
    balanced = [seed for seed, record in mboa.items() if max(record.lengths) >= 1000]
    lengths = {seed: record.lengths for seed, record in mboa.items()}
    assert len(balanced) >= 4, f"MBOA lasted 1000 steps in only {len(balanced)} of 5 seeds: {lengths}"
    mboa_mean = np.mean([np.mean(r.returns) for r in mboa.values()])
    boa_mean = np.mean([np.mean(r.returns) for r in boa.values()])
    assert boa_mean < mboa_mean, f"BOA's mean return {boa_mean:.0f} is not below MBOA's {mboa_mean:.0f}"
    # The learned model of cart-pole is accurate, so the fitted beta should trust it (paper, 4.2).
    betas = [b for r in mboa.values() for b in r.beta[3:] if b is not None]
    assert np.median(betas) > 0.5, f"beta stays low on cart-pole: {betas}"
