"""The model-based prior mean m(D, theta) of eq. 11: Monte-Carlo rollouts of the learned models.

    m(D_1:n, theta) = (1/N) sum_j R(xi_j),   xi_j simulated with the learned models          (eq. 11)

following the paper's four steps: sample initial states (from the observed initial states), simulate the
policy against the learned transition model until a termination rule fires or the horizon is reached,
score the steps with the learned reward model, and average.

Two implementations of the same computation: ``model_mean``, the compiled kernel of rollout_kernel.py that
the optimizer uses (one pass over all M x N simulated episodes of a batch, no Python per step), and
``model_mean_numpy``, the numpy form it is tested against, vectorized over the whole batch (one numpy
step for all M x N simulated episodes).

Common random numbers: every theta sees the same N initial states and the same policy noise, so within one
ask m is a deterministic, smooth-as-possible function of theta and the differences between thetas are not
drowned in Monte-Carlo noise. Early exit: finished episodes are dropped from the working arrays (the
kernel gives their slot to the next episode), and the loop stops when none is left.

When the study declares a state space (``model.periodic``, ``model.bounds``; ``StateSpace`` in models.py),
every state of a rollout is put into it (``StateSpace.project``: angles wrapped into [low, low + period),
the default range being [-period/2, period/2), limits clipped, stops applied), the initial states too; the
reward model, the termination rules and the policy see the projected state, so a rollout never leaves the
declared box. Without one, the rollouts are exactly those above (bit for bit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mboa.client.features import FeatureSet, LinearCombination
from mboa.client.policies import Policy
from mboa.service.optimizer.models import LinearModel

if TYPE_CHECKING:
    from mboa.service.optimizer.rollout_kernel import RolloutKernel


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
    """Termination rules: the episode ends when a rule's value > above or < below; that step's reward.

    A rule's value is a weighted sum of features: ``features(s') @ weights`` with one column per rule. The
    reward of the step a rule ends is ``rewards[rule]``, plus ``reward_features(s') @ reward_weights[:, rule]``
    when the rules have reward features (``TerminationRule.reward_features``).
    """

    features: FeatureSet
    weights: np.ndarray  # (n_features, R)
    above: np.ndarray  # (R,), +inf where the rule has no upper threshold
    below: np.ndarray  # (R,), -inf where the rule has no lower threshold
    rewards: np.ndarray  # (R,) the constant part of each rule's reward
    reward_features: FeatureSet | None = None
    reward_weights: np.ndarray | None = None  # (n_reward_features, R)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_values", LinearCombination(self.features, self.weights))
        object.__setattr__(self, "_any_below", bool(np.isfinite(self.below).any()))
        with_features = self.reward_features is not None and len(self.reward_features) > 0
        object.__setattr__(
            self,
            "_reward_sums",
            LinearCombination(self.reward_features, self.reward_weights) if with_features else None,
        )

    @classmethod
    def from_rules(
        cls, features: FeatureSet, rules, reward_features: FeatureSet | None = None
    ) -> Termination:
        """``features`` holds every rule's features, rule after rule, as ``compile_model_features`` builds it;
        ``reward_features`` every rule's reward features, as ``compile_termination_reward_features`` does."""
        rules = list(rules)
        weights = np.zeros((len(features), len(rules)))
        row = 0
        for column, rule in enumerate(rules):
            for weight in rule.feature_weights:
                weights[row, column] = weight
                row += 1
        if row != len(features):
            raise ValueError(f"the rules have {row} features, the feature set {len(features)}")
        above = np.array([np.inf if r.above is None else r.above for r in rules], dtype=float)
        below = np.array([-np.inf if r.below is None else r.below for r in rules], dtype=float)
        rewards = np.array([r.reward for r in rules], dtype=float)
        n_reward_features = sum(len(r.reward_features) for r in rules)
        if n_reward_features == 0:
            return cls(features, weights, above, below, rewards)
        if reward_features is None or len(reward_features) != n_reward_features:
            raise ValueError(
                f"the rules have {n_reward_features} reward features, the feature set "
                f"{0 if reward_features is None else len(reward_features)}"
            )
        reward_weights = np.zeros((n_reward_features, len(rules)))
        row = 0
        for column, rule in enumerate(rules):
            for weight in rule.reward_weights:
                reward_weights[row, column] = weight
                row += 1
        return cls(features, weights, above, below, rewards, reward_features, reward_weights)

    def check(self, next_states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ended, reward of the first rule that fired) for a batch of reached states."""
        ended, fired = self._fired(next_states)
        if not len(self.rewards):
            return ended, np.zeros(len(ended))
        return ended, self.end_rewards(next_states, fired)

    def end_rewards(self, next_states: np.ndarray, fired: np.ndarray) -> np.ndarray:
        """The reward of the first rule that fired in each row (rows where none fired get rule 0's)."""
        first = np.argmax(fired, axis=-1)
        if self._reward_sums is None:
            return self.rewards[first]
        sums = self._reward_sums(s=next_states)  # (n, R): every rule's feature sum at the reached state
        return self.rewards[first] + np.take_along_axis(sums, first[:, None], axis=-1)[:, 0]

    def _fired(self, next_states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(self.rewards) == 0:
            nothing = np.zeros(next_states.shape[0], dtype=bool)
            return nothing, nothing[:, None]
        values = self._values(s=next_states)
        fired = values > self.above
        if self._any_below:
            fired |= values < self.below
        ended = fired[:, 0].copy()
        for rule in range(1, fired.shape[1]):  # a few rules: column ORs beat a reduction on small batches
            ended |= fired[:, rule]
        return ended, fired


def model_mean(
    thetas: np.ndarray,
    model: LinearModel,
    policy: Policy,
    termination: Termination,
    draws: CommonRandomNumbers,
    horizon_reward: float = 0.0,
    starts: np.ndarray | None = None,
    kernel: RolloutKernel | None = None,
) -> np.ndarray:
    """m(D, theta) of eq. 11 for every row of ``thetas`` (M, d); returns (M,).

    With ``starts`` (M, S), every rollout of ``thetas[i]`` starts from ``starts[i]`` instead of the drawn
    initial states (the policy noise is still the common one): the model's expected return of theta from
    that one state, m(D, theta | s_0).

    A simulated episode whose state or reward stops being finite (a diverging linear model) ends there
    with no further reward.

    Computed by the compiled kernel (rollout_kernel.py); ``kernel`` is the model, policy and termination
    compiled by ``RolloutKernel.compile`` (by default the one ``compiled_kernel`` keeps with the model, so
    that the calls of one ask compile it once).
    """
    thetas, starts = _checked(thetas, draws, starts)
    if kernel is None:
        kernel = compiled_kernel(model, policy, termination)
    M, N = thetas.shape[0], draws.n_rollouts
    row_starts = np.tile(draws.initial_states, (M, 1)) if starts is None else np.repeat(starts, N, axis=0)
    returns, _ = kernel.episode_returns(thetas, row_starts, draws.policy_noise, horizon_reward)
    return returns.reshape(M, N).mean(axis=1)


def compiled_kernel(model: LinearModel, policy: Policy, termination: Termination) -> RolloutKernel:
    """The rollout kernel of (model, policy, termination), compiled on first use and kept with the model."""
    cached = model.__dict__.get("_kernel")
    if cached is not None and cached[0] is policy and cached[1] is termination:
        return cached[2]
    from mboa.service.optimizer.rollout_kernel import RolloutKernel  # numba is imported on first use only

    kernel = RolloutKernel.compile(model, policy, termination)
    object.__setattr__(model, "_kernel", (policy, termination, kernel))  # a frozen dataclass's cache
    return kernel


def model_mean_numpy(
    thetas: np.ndarray,
    model: LinearModel,
    policy: Policy,
    termination: Termination,
    draws: CommonRandomNumbers,
    horizon_reward: float = 0.0,
    starts: np.ndarray | None = None,
) -> np.ndarray:
    """``model_mean`` as numpy operations on the whole batch, one time step at a time: the reference the
    compiled kernel is tested against (and the form the module docstring describes step by step)."""
    thetas, starts = _checked(thetas, draws, starts)
    with np.errstate(over="ignore", invalid="ignore"):
        return _model_mean(thetas, model, policy, termination, draws, horizon_reward, starts)


def _checked(thetas, draws, starts) -> tuple[np.ndarray, np.ndarray | None]:
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    if starts is not None:
        starts = np.atleast_2d(np.asarray(starts, dtype=float))
        if starts.shape != (thetas.shape[0], draws.initial_states.shape[1]):
            raise ValueError(f"starts must be {(thetas.shape[0], draws.initial_states.shape[1])}")
    return thetas, starts


def _model_mean(thetas, model, policy, termination, draws, horizon_reward, starts=None) -> np.ndarray:
    M, N = thetas.shape[0], draws.n_rollouts
    returns = np.zeros(M * N)
    active = np.arange(M * N)  # rows still running, as indices into returns
    rollout = np.tile(np.arange(N), M)  # which common-random-number stream each row uses
    theta_rows = np.repeat(thetas, N, axis=0)
    linear = policy.linear_form(theta_rows)  # the policy as weights . s + bias, when its features allow
    states = draws.initial_states[rollout] if starts is None else np.repeat(starts, N, axis=0)
    running_return = np.zeros(M * N)
    last_step = draws.horizon - 1
    state_space = model.state_space
    if state_space is not None:
        states = state_space.project(states)
    state_ones = np.ones(states.shape[-1])
    for t in range(draws.horizon):
        noise = draws.policy_noise[t][rollout]
        if linear is None:
            actions = policy.act(theta_rows, states, noise)
        else:
            actions = policy.act_linear(linear[0], linear[1], states, noise)
        next_states = model.next_state(states, actions)
        if state_space is not None:
            next_states = state_space.project(next_states)
        rewards = model.reward(states, actions, next_states)
        ended, fired = termination._fired(next_states)
        diverged = ~np.isfinite(rewards + next_states @ state_ones)
        any_diverged, any_ended = diverged.any(), ended.any()
        if any_ended or any_diverged:
            end_reward = termination.end_rewards(next_states, fired) if any_ended else 0.0
            if any_diverged:
                ended = ended | diverged
                end_reward = np.where(diverged, 0.0, end_reward)
            rewards = np.where(ended, end_reward, rewards)
        running_return += rewards
        if t == last_step:
            running_return[~ended] += horizon_reward
            break
        if any_ended or any_diverged:
            returns[active[ended]] = running_return[ended]
            keep = ~ended
            active, rollout, theta_rows = active[keep], rollout[keep], theta_rows[keep]
            if linear is not None:
                linear = (linear[0][keep], linear[1][keep])
            states, running_return = next_states[keep], running_return[keep]
            if len(active) == 0:
                break
        else:
            states = next_states
    returns[active] = running_return
    return returns.reshape(M, N).mean(axis=1)
