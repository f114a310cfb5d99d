"""The model-based prior mean m(D, theta) of eq. 11: Monte-Carlo rollouts of the learned models.

    m(D_1:n, theta) = (1/N) sum_j R(xi_j),   xi_j simulated with the learned models          (eq. 11)

following the paper's four steps: sample initial states (from the observed initial states), simulate the
policy against the learned transition model until a termination rule fires or the horizon is reached,
score the steps with the learned reward model, and average.

Vectorized over a whole batch of thetas and N rollouts at once (one numpy step for all M x N
simulated episodes). Common random numbers: every theta sees the same N initial states and the same policy
noise, so within one ask m is a deterministic, smooth-as-possible function of theta and the differences
between thetas are not drowned in Monte-Carlo noise. Early exit: finished episodes are dropped from the
working arrays, and the loop stops when none is left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from client.features import FeatureSet
from client.policies import Policy
from service.optimizer.models import LinearModel


@dataclass(frozen=True)
class CommonRandomNumbers:
    """The random numbers shared by every theta of one ask: initial states (N, S), noise (T, N, A)."""

    initial_states: np.ndarray
    policy_noise: np.ndarray

    @property
    def n_rollouts(self) -> int:
        return self.initial_states.shape[0]

    @property
    def horizon(self) -> int:
        return self.policy_noise.shape[0]


def draw_common_random_numbers(
    rng: np.random.Generator, initial_state_pool: np.ndarray, policy: Policy, n_rollouts: int, horizon: int
) -> CommonRandomNumbers:
    """Step 1 of eq. 11: N initial states resampled from the observed ones, and the policy's noise."""
    chosen = rng.integers(0, len(initial_state_pool), size=n_rollouts)
    noise = policy.draw_noise(rng, (horizon, n_rollouts))
    return CommonRandomNumbers(np.asarray(initial_state_pool, dtype=float)[chosen], noise)


@dataclass(frozen=True)
class Termination:
    """Termination rules: the episode ends when feature > above or feature < below; that step's reward."""

    features: FeatureSet
    above: np.ndarray  # (R,), +inf where the rule has no upper threshold
    below: np.ndarray  # (R,), -inf where the rule has no lower threshold
    rewards: np.ndarray  # (R,)

    @classmethod
    def from_rules(cls, features: FeatureSet, rules) -> Termination:
        above = np.array([np.inf if r.above is None else r.above for r in rules], dtype=float)
        below = np.array([-np.inf if r.below is None else r.below for r in rules], dtype=float)
        return cls(features, above, below, np.array([r.reward for r in rules], dtype=float))

    def check(self, next_states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ended, reward of the first rule that fired) for a batch of reached states."""
        if len(self.rewards) == 0:
            return np.zeros(next_states.shape[0], dtype=bool), np.zeros(next_states.shape[0])
        values = self.features(s=next_states)
        fired = (values > self.above) | (values < self.below)
        return fired.any(axis=-1), self.rewards[np.argmax(fired, axis=-1)]


def model_mean(
    thetas: np.ndarray,
    model: LinearModel,
    policy: Policy,
    termination: Termination,
    draws: CommonRandomNumbers,
    horizon_reward: float = 0.0,
) -> np.ndarray:
    """m(D, theta) of eq. 11 for every row of ``thetas`` (M, d); returns (M,).

    A simulated episode whose state or reward stops being finite (a diverging linear model) ends there
    with no further reward.
    """
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    M, N = thetas.shape[0], draws.n_rollouts
    returns = np.zeros(M * N)
    active = np.arange(M * N)  # rows still running, as indices into returns
    rollout = np.tile(np.arange(N), M)  # which common-random-number stream each row uses
    theta_rows = np.repeat(thetas, N, axis=0)
    states = draws.initial_states[rollout]
    running_return = np.zeros(M * N)
    last_step = draws.horizon - 1
    for t in range(draws.horizon):
        actions = policy.act(theta_rows, states, draws.policy_noise[t][rollout])
        next_states = model.next_state(states, actions)
        rewards = model.reward(states, actions, next_states)
        ended, end_reward = termination.check(next_states)
        diverged = ~np.isfinite(rewards)
        if diverged.any():
            ended = ended | diverged
            end_reward = np.where(diverged, 0.0, end_reward)
        rewards = np.where(ended, end_reward, rewards)
        running_return += rewards
        if t == last_step:
            running_return[~ended] += horizon_reward
            break
        if ended.any():
            returns[active[ended]] = running_return[ended]
            keep = ~ended
            active, rollout, theta_rows = active[keep], rollout[keep], theta_rows[keep]
            states, running_return = next_states[keep], running_return[keep]
            if len(active) == 0:
                break
        else:
            states = next_states
    returns[active] = running_return
    return returns.reshape(M, N).mean(axis=1)
