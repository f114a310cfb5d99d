"""LearnModel(D): the linear transition and reward models of eq. 18, fitted by ridge least squares.

Transition, one linear model per state dimension, predicting the change of state (docs/design.md section 5):

    s_t,i = s_{t-1},i + w_i . f(s_{t-1}, a_{t-1})                                   (eq. 18)

Reward, one linear model on features of the state, the action and the next state:

    r_t = w_r . g(s_{t-1}, a_{t-1}, s_t)                                           (eq. 18)

The paper's LearnModel is "standard linear regression"; we add an optional ridge term for the first
episodes, when there are fewer transitions than features. The reward model is fitted only on steps that
did not end the episode by a termination rule (their reward is the rule's, not the model's), and the
horizon reward is taken off the last step of an episode that reached the horizon.

A study may declare angles and limits among the state dimensions (``StateSpace``, from ``model.periodic`` and
``model.bounds``). The change of an angle is fitted wrapped into [-period/2, period/2): a step from just
below +pi to just above -pi is the small step it is, not a jump of -2 pi that the linear model of eq. 18
cannot express. The rollouts (rollouts.py) put every model step back into the declared state space
(``StateSpace.project``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mboa.client.features import FeatureSet, LinearCombination


@dataclass(frozen=True)
class EpisodeData:
    """One stored episode as arrays: states (T+1, S), actions (T, A), rewards (T,), and how it ended."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool


def wrap(values: np.ndarray, low: np.ndarray, period: np.ndarray) -> np.ndarray:
    """values wrapped into [low, low + period), element-wise (low and period broadcast against values).

    ``low + mod(values - low, period)``; the two rounding cases where that lands on ``low + period`` (a value an
    ulp below ``low``, or one whose sum rounds up) are the angle ``low``.
    """
    offset = np.mod(values - low, period)
    wrapped = low + np.where(offset >= period, 0.0, offset)
    return np.where(wrapped >= low + period, low, wrapped)


@dataclass(frozen=True)
class StateSpace:
    """The declared state space of a study's model: angles (wrapped) and limits (clipped, with stops).

    ``project`` is applied to every state a model rollout reaches (eq. 11 through eq. 18), in this order:
    each periodic dimension is wrapped into [low, low + period); each bounded dimension is clipped into
    [low, high]; then every dimension a stop lists is set to 0 where its bounded dimension was clipped at
    that side (mountain car's left wall: the position clipped at -1.2 sets the velocity to 0).
    """

    periodic_dimensions: np.ndarray  # (P,) int
    periodic_low: np.ndarray  # (P,) start of each range
    periods: np.ndarray  # (P,)
    bounded_dimensions: np.ndarray  # (B,) int
    low: np.ndarray  # (B,), -inf where there is no lower bound
    high: np.ndarray  # (B,), +inf where there is no upper bound
    stop_at_low: np.ndarray  # (B, S) 1.0 where clipping bound b at its low sets dimension i to 0
    stop_at_high: np.ndarray  # (B, S)

    @classmethod
    def from_model_spec(cls, model_spec, state_size: int) -> StateSpace | None:
        """The state space of ``model_spec`` (a ``ModelSpec``), or None when it declares neither angles nor
        bounds (then the rollouts and the fit are exactly those of eq. 11 and eq. 18 without it)."""
        if not model_spec.periodic and not model_spec.bounds:
            return None
        model_spec.check_state_size(state_size)
        stops = np.zeros((2, len(model_spec.bounds), state_size))
        for b, bound in enumerate(model_spec.bounds):
            stops[0, b, list(bound.stop_at_low)] = 1.0
            stops[1, b, list(bound.stop_at_high)] = 1.0
        return cls(
            periodic_dimensions=np.array([p.dimension for p in model_spec.periodic], dtype=int),
            periodic_low=np.array([p.range_low for p in model_spec.periodic], dtype=float),
            periods=np.array([p.period for p in model_spec.periodic], dtype=float),
            bounded_dimensions=np.array([b.dimension for b in model_spec.bounds], dtype=int),
            low=np.array([-np.inf if b.low is None else b.low for b in model_spec.bounds], dtype=float),
            high=np.array([np.inf if b.high is None else b.high for b in model_spec.bounds], dtype=float),
            stop_at_low=stops[0],
            stop_at_high=stops[1],
        )

    def wrap_change(self, change: np.ndarray) -> np.ndarray:
        """The change of state (..., S) with each periodic dimension wrapped into [-period/2, period/2)."""
        if not len(self.periodic_dimensions):
            return change
        change = change.copy()
        change[..., self.periodic_dimensions] = wrap(
            change[..., self.periodic_dimensions], -0.5 * self.periods, self.periods
        )
        return change

    def project(self, states: np.ndarray) -> np.ndarray:
        """States (..., S) put into the declared state space: wrapped, clipped, stopped (a new array)."""
        states = states.copy()
        if len(self.periodic_dimensions):
            states[..., self.periodic_dimensions] = wrap(
                states[..., self.periodic_dimensions], self.periodic_low, self.periods
            )
        if len(self.bounded_dimensions):
            values = states[..., self.bounded_dimensions]
            below, above = values < self.low, values > self.high
            states[..., self.bounded_dimensions] = np.minimum(np.maximum(values, self.low), self.high)
            if self.stop_at_low.any() or self.stop_at_high.any():
                stopped = (below @ self.stop_at_low + above @ self.stop_at_high) > 0
                states = np.where(stopped, 0.0, states)
        return states

    def at_bound(self, states: np.ndarray) -> np.ndarray:
        """Whether each state (..., S) has a bounded dimension on its bound, shape (...,): where the
        environment clipped (its clip lands on the bound exactly; a relative 1e-12 allows for a worker's
        rounding)."""
        if not len(self.bounded_dimensions):
            return np.zeros(states.shape[:-1], dtype=bool)
        values = states[..., self.bounded_dimensions]
        with np.errstate(invalid="ignore"):  # an absent bound is infinite: never reached
            tolerance = 1e-12 * np.maximum(1.0, np.abs(np.where(np.isfinite(self.low), self.low, 0.0)))
            low = values <= self.low + tolerance
            tolerance = 1e-12 * np.maximum(1.0, np.abs(np.where(np.isfinite(self.high), self.high, 0.0)))
            high = values >= self.high - tolerance
        return np.any(low | high, axis=-1)

    def contains(self, states: np.ndarray) -> np.ndarray:
        """Whether each state (..., S) is inside the declared ranges and bounds, shape (...,)."""
        inside = np.ones(states.shape[:-1], dtype=bool)
        if len(self.periodic_dimensions):
            angles = states[..., self.periodic_dimensions]
            inside &= np.all(
                (angles >= self.periodic_low) & (angles < self.periodic_low + self.periods), axis=-1
            )
        if len(self.bounded_dimensions):
            values = states[..., self.bounded_dimensions]
            inside &= np.all((values >= self.low) & (values <= self.high), axis=-1)
        return inside


@dataclass(frozen=True)
class LinearModel:
    """Fitted weights of eq. 18 and the features they apply to."""

    transition_features: FeatureSet
    reward_features: FeatureSet
    transition_weights: np.ndarray  # (S, n_transition_features): change of state = f @ W.T
    reward_weights: np.ndarray  # (n_reward_features,)
    transition_residual_std: np.ndarray  # (S,) root mean squared one-step error on the training data
    reward_residual_std: float
    n_transitions: int
    state_space: StateSpace | None = None  # angles and limits, applied by the rollouts after each step

    def __post_init__(self) -> None:
        # The weighted sums of eq. 18 compiled once (see LinearCombination): the rollouts' hot path.
        object.__setattr__(
            self, "_change", LinearCombination(self.transition_features, self.transition_weights.T)
        )
        object.__setattr__(self, "_reward", LinearCombination(self.reward_features, self.reward_weights))

    def next_state(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """s' = s + w . f(s, a) for a batch (eq. 18), before the state space's wrap and clip (``project``)."""
        return states + self._change(s=states, a=actions)

    def reward(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        """r = w_r . g(s, a, s') for a batch (eq. 18)."""
        return self._reward(s=states, a=actions, s_next=next_states)


def ridge_least_squares(features: np.ndarray, targets: np.ndarray, ridge: float) -> np.ndarray:
    """argmin_W ||features @ W - targets||^2 + ridge ||W||^2, for one or several target columns.

    Solved as an augmented least-squares problem (better conditioned than the normal equations);
    ``ridge = 0`` is ordinary least squares (minimum-norm when rank deficient).
    """
    n_features = features.shape[1]
    if ridge > 0:
        features = np.vstack([features, np.sqrt(ridge) * np.eye(n_features)])
        pad = np.zeros((n_features,) + targets.shape[1:])
        targets = np.concatenate([targets, pad], axis=0)
    weights, *_ = np.linalg.lstsq(features, targets, rcond=None)
    return weights


def stack_transitions(
    episodes: list[EpisodeData], horizon: int, horizon_reward: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All transitions of all episodes as arrays (s, a, s', r, reward_fit_mask).

    ``reward_fit_mask`` is False on the step that ended an episode by termination. The horizon reward is
    subtracted from the last reward of an episode that reached the horizon.
    """
    states = np.concatenate([e.states[:-1] for e in episodes])
    actions = np.concatenate([e.actions for e in episodes])
    next_states = np.concatenate([e.states[1:] for e in episodes])
    rewards = np.concatenate([e.rewards for e in episodes]).astype(float)
    lengths = np.array([len(e.rewards) for e in episodes])
    last = np.cumsum(lengths) - 1
    terminated = np.array([e.terminated for e in episodes], dtype=bool)
    mask = np.ones(len(rewards), dtype=bool)
    nonempty = lengths > 0
    mask[last[nonempty & terminated]] = False
    reached_horizon = nonempty & ~terminated & (lengths == horizon)
    rewards[last[reached_horizon]] -= horizon_reward
    return states, actions, next_states, rewards, mask


def learn_model(
    episodes: list[EpisodeData],
    transition_features: FeatureSet,
    reward_features: FeatureSet,
    *,
    horizon: int,
    horizon_reward: float = 0.0,
    ridge: float = 1e-6,
    state_space: StateSpace | None = None,
) -> LinearModel:
    """LearnModel(D) of Algorithm 2, step 2: fit eq. 18 to every stored transition.

    With a ``state_space``, the target s' - s of each periodic dimension is wrapped into [-period/2,
    period/2) before the least squares, and the steps that ended on a declared bound are left out of the
    transition fit: the environment clipped them (Pendulum's speed limit, mountain car's wall), so their
    change is not the linear law's, and fitted they would bias every weight toward a weaker system (on
    Pendulum-v1, the sin(theta) weight of the speed's change came out 0.51 where the truth is 0.75). The
    rollouts clip those states again (``StateSpace.project``). When every step ended on a bound, all are
    fitted. Raises ValueError when the episodes hold no transition at all.
    """
    episodes = [e for e in episodes if len(e.rewards) > 0]
    if not episodes:
        raise ValueError("no transitions to learn a model from")
    s, a, s_next, r, reward_mask = stack_transitions(episodes, horizon, horizon_reward)
    f = transition_features(s=s, a=a)
    change = s_next - s  # the target of eq. 18
    fitted_f, fitted_change = f, change
    if state_space is not None:
        change = state_space.wrap_change(change)
        clipped = state_space.at_bound(s_next)
        fitted_f, fitted_change = f, change
        if clipped.any() and not clipped.all():
            fitted_f, fitted_change = f[~clipped], change[~clipped]
    W = ridge_least_squares(fitted_f, fitted_change, ridge).T
    transition_residual = np.sqrt(np.mean((fitted_f @ W.T - fitted_change) ** 2, axis=0))
    if reward_mask.any():
        g = reward_features(s=s[reward_mask], a=a[reward_mask], s_next=s_next[reward_mask])
        w_r = ridge_least_squares(g, r[reward_mask], ridge)
        reward_residual = float(np.sqrt(np.mean((g @ w_r - r[reward_mask]) ** 2)))
    else:
        w_r = np.zeros(len(reward_features))
        reward_residual = 0.0
    return LinearModel(
        transition_features=transition_features,
        reward_features=reward_features,
        transition_weights=W,
        reward_weights=w_r,
        transition_residual_std=transition_residual,
        reward_residual_std=reward_residual,
        n_transitions=len(r),
        state_space=state_space,
    )
