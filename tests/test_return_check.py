"""Tests for check_return_matches (client/schema.py): a told return must be the sum of its trajectory's
rewards, the last reward holding the horizon reward, to a tolerance that every float32 summation passes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mboa.client.policies import Policy
from mboa.client.schema import FLOAT32_UNIT_ROUNDOFF, check_return_matches, return_tolerance
from mboa.client.worker import run_episode
from mboa.sims.cartpole import HORIZON_REWARD, CartPoleEnv, preset

# A theta that keeps the pole up for the whole 1000 steps of the preset (an LQR-like gain on all four
# variables), and one that drops it within a few dozen steps.
BALANCING = np.array([0.4, 0.6, 1.0, 0.6])
FAILING = np.array([0.0, 0.0, -1.0, 0.0])


def cartpole_episode(theta: np.ndarray, seed: int = 0, horizon: int = 1000):
    spec = preset()
    return run_episode(
        CartPoleEnv(horizon=horizon), Policy(spec.policy), theta, np.random.default_rng(seed), horizon
    )


def float32_recursive_sum(rewards: np.ndarray) -> float:
    """The return a float32 worker computes: rewards rounded to float32, added one after another in a
    float32 accumulator (np.cumsum is sequential, unlike np.sum's pairwise summation)."""
    return float(np.cumsum(np.asarray(rewards, dtype=np.float32), dtype=np.float32)[-1])


def test_the_workers_own_returns_pass_on_episodes_that_fail_and_that_reach_the_horizon() -> None:
    for theta in (BALANCING, FAILING):
        for seed in range(3):
            value, trajectory = cartpole_episode(theta, seed)
            check_return_matches(value, np.asarray(trajectory.rewards), horizon_reward=HORIZON_REWARD)


def test_the_balancing_episode_reaches_the_horizon_with_the_horizon_reward_in_its_last_reward() -> None:
    value, trajectory = cartpole_episode(BALANCING)
    assert len(trajectory.rewards) == 1000 and not trajectory.terminated
    assert trajectory.rewards[-1] > HORIZON_REWARD  # the shaping reward of the last step plus 100
    assert value == pytest.approx(math.fsum(trajectory.rewards), abs=1e-9)


def test_exact_sums_pass_in_any_order_and_with_math_fsum() -> None:
    rng = np.random.default_rng(1)
    rewards = rng.normal(0.0, 10.0, 5000)
    for value in (math.fsum(rewards), float(np.sum(rewards)), sum(rewards), sum(rewards[::-1])):
        check_return_matches(value, rewards)


@pytest.mark.parametrize("steps", [1, 200, 1000, 10_000, 100_000])
@pytest.mark.parametrize("reward", [0.01, -0.1, 29.37, -16.2736, 1.0])
def test_float32_rewards_summed_in_a_float32_accumulator_pass(steps: int, reward: float) -> None:
    """Constant rewards are the worst case of recursive summation: every addition rounds the same way."""
    rewards64 = np.full(steps, reward)
    rewards32 = rewards64.astype(np.float32).astype(float)
    value = float32_recursive_sum(rewards64)
    check_return_matches(value, rewards32)  # the trajectory holds the float32 rewards
    check_return_matches(value, rewards64)  # or the worker's float64 rewards, rounded only in its sum
    check_return_matches(float(np.sum(rewards64.astype(np.float32))), rewards64)  # pairwise float32


@pytest.mark.parametrize("steps,low,high", [(200, -16.3, 0.0), (1000, 20.0, 30.0), (10_000, -1.0, 1.0)])
def test_random_float32_rewards_summed_in_float32_pass(steps: int, low: float, high: float) -> None:
    rng = np.random.default_rng(steps)
    for _ in range(20):
        rewards = rng.uniform(low, high, steps)
        check_return_matches(float32_recursive_sum(rewards), rewards)
        check_return_matches(float(np.float32(math.fsum(rewards))), rewards)  # the return sent as float32


def test_cartpole_returns_summed_in_float32_pass() -> None:
    for theta in (BALANCING, FAILING):
        _, trajectory = cartpole_episode(theta, seed=4)
        check_return_matches(float32_recursive_sum(trajectory.rewards), np.asarray(trajectory.rewards))


def test_the_tolerance_is_gamma_t_plus_1_of_float32_times_the_sum_of_absolute_rewards() -> None:
    rewards = np.array([3.0, -4.0, 5.0])
    u = FLOAT32_UNIT_ROUNDOFF
    assert return_tolerance(rewards) == pytest.approx(4 * u / (1 - 4 * u) * 12.0 + 1e-9, rel=1e-12)
    assert return_tolerance(np.array([1e-6, -1e-6])) == pytest.approx(3 * u / (1 - 3 * u) + 1e-9, rel=1e-12)
    # Cart-pole's 1000 steps of about 30: about 1.8, so one step's reward or the horizon bonus is outside.
    assert 1.7 < return_tolerance(np.full(1000, 30.0)) < 1.9


def test_all_zero_rewards_take_a_return_of_minus_zero_or_a_tiny_one() -> None:
    for value in (0.0, -0.0, 1e-12, -5e-10):
        check_return_matches(value, np.zeros(50))
    with pytest.raises(ValueError, match="does not match"):
        check_return_matches(1e-3, np.zeros(50))


def test_a_return_without_the_horizon_reward_the_rewards_hold_is_refused_with_both_numbers() -> None:
    value, trajectory = cartpole_episode(BALANCING)
    rewards = np.asarray(trajectory.rewards)
    with pytest.raises(ValueError) as raised:
        check_return_matches(value - HORIZON_REWARD, rewards, horizon_reward=HORIZON_REWARD)
    message = str(raised.value)
    assert f"{value - HORIZON_REWARD:.17g}" in message and f"{float(np.sum(rewards)):.17g}" in message
    assert "1000 rewards" in message and "difference -100" in message
    assert "the last reward holds everything the last step earned, the horizon reward included" in message
    assert "minus the horizon reward (100): the rewards hold it, so the return must include it" in message


def test_a_horizon_reward_added_to_the_return_only_is_refused_saying_where_it_goes() -> None:
    value, trajectory = cartpole_episode(BALANCING)
    rewards = np.asarray(trajectory.rewards).copy()
    rewards[-1] -= HORIZON_REWARD  # the worker left it out of the trajectory but added it to the return
    with pytest.raises(ValueError, match=r"is the horizon reward \(100\): add it to the last reward"):
        check_return_matches(value, rewards, horizon_reward=HORIZON_REWARD)


@pytest.mark.parametrize(
    "wrong",
    [
        lambda r: float(np.sum(r * 0.99 ** np.arange(len(r)))),  # discounted
        lambda r: float(np.mean(r)),  # a mean
        lambda r: float(np.sum(r[:-1])),  # the last reward left out
        lambda r: float(np.sum(r[1:])),  # the first one left out
        lambda r: -float(np.sum(r)),  # a cost instead of a return
    ],
)
def test_returns_that_are_not_the_sum_of_the_rewards_are_refused(wrong) -> None:
    for seed in (2, 3):  # 1000 steps: the last reward holds the horizon bonus (a failing step's reward is 0)
        _, trajectory = cartpole_episode(BALANCING, seed=seed)
        rewards = np.asarray(trajectory.rewards)
        with pytest.raises(ValueError, match="does not match the sum of the trajectory's"):
            check_return_matches(wrong(rewards), rewards)


def test_without_a_horizon_reward_the_message_gives_no_hint() -> None:
    with pytest.raises(ValueError) as raised:
        check_return_matches(10.0, np.array([1.0, 2.0]))
    assert "difference 7" in str(raised.value) and "The difference is" not in str(raised.value)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_return_that_is_not_finite_is_refused(value: float) -> None:
    with pytest.raises(ValueError, match="return: must be a finite number"):
        check_return_matches(value, np.array([1.0, 2.0]))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_reward_that_is_not_finite_is_refused_naming_its_index(bad: float) -> None:
    with pytest.raises(ValueError, match=r"trajectory.rewards\[1\]: must be a finite number"):
        check_return_matches(3.0, np.array([1.0, bad, 2.0]))


def test_rewards_whose_sum_overflows_are_refused() -> None:
    with pytest.raises(ValueError, match="their sum is not a finite number"):
        check_return_matches(1e308, np.array([1e308, 1e308]))
