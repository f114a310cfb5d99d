"""The compiled rollout kernel: m(D, theta) of eq. 11 for a whole batch of thetas in one pass.

``rollouts.model_mean_numpy`` runs the four steps of eq. 11 (start states, the policy against the learned
transition model of eq. 18, the reward model, the termination rules) as numpy operations on the whole batch,
one time step at a time: about thirty small numpy calls per step, whose fixed cost (not their arithmetic)
was most of an MBOA ask. This module runs the same computation as one compiled loop (numba): each simulated
episode is stepped to its end in a few scratch arrays, with no Python in between.

Nothing a client sends becomes code. Every feature set of the study is compiled once per ask into tables
that the one fixed kernel interprets:

* the policy's features phi(s) (eq. 19 and the logistic family);
* the four linear combinations of a step, its *stages*: 0, the change of state w . f(s, a) (eq. 18);
  1, the reward w_r . g(s, a, s') (eq. 18); 2, the termination rules' values at the state reached; 3, the
  rules' reward features there.

A stage's features that are linear in u = [s, a, s', 1] (the constant and the plain terms, ds = s' - s)
are folded into one dense matrix, a few multiply-adds per output; the others (|t|, products of two or three
terms, sin and cos of a scaled term) are rows of the tables

* ``terms`` (n, 3): source (0 s, 1 a, 2 s', 3 ds), index, function (0 id, 1 sin, 2 cos), with ``scales``:
  a term is function(scale * source[index]);
* ``features`` (m, 4): kind (the vocabulary's KIND_CONSTANT, KIND_TERM, KIND_ABS, KIND_PRODUCT) and up to
  three term positions (-1 where absent), and ``weights`` (m, K).

So whatever the feature vocabulary holds, it is in the fast path; a new kind of feature is a new branch of
the kernel. The kernel is checked against ``rollouts.model_mean_numpy``, the numpy implementation kept as
its reference (tests/test_rollout_kernel.py: equal to 1e-9 on the four tasks' presets; they differ only by
the rounding of sums taken in another order).

The kernel is one function on purpose: numba reference-counts every array passed to a helper, and inside the
time loop that cost more than the arithmetic. It releases the GIL (``nogil``), so a server's other threads
run while an ask simulates, and it is compiled on first use and cached on disk next to this module
(``cache=True``), so only the first process on a machine pays the compilation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from mboa.client.features import KIND_ABS, KIND_CONSTANT, KIND_PRODUCT, KIND_TERM, FeatureSet

_SOURCE = {"s": 0, "a": 1, "s'": 2, "ds": 3}
_FUNCTION = {"id": 0, "sin": 1, "cos": 2}
_GAUSSIAN, _LOGISTIC = 0, 1
N_STAGES = 4  # change of state, reward, rule values, rule rewards

assert (KIND_CONSTANT, KIND_TERM, KIND_ABS, KIND_PRODUCT) == (0, 1, 2, 3)  # the kernel's branches


class _Tables:
    """Builds the term and feature tables of one or several feature sets (positions are global)."""

    def __init__(self) -> None:
        self.terms: list[tuple[int, int, int]] = []
        self.scales: list[float] = []
        self.features: list[list[int]] = []
        self.weights: list[np.ndarray] = []
        self._position: dict[tuple, int] = {}

    def term(self, term, key: int) -> int:
        """The position of ``term`` (shared within one set ``key``: a stage reads its own terms only)."""
        if (key, term) not in self._position:
            self._position[(key, term)] = len(self.terms)
            self.terms.append((_SOURCE[term.source], term.index, _FUNCTION[term.function]))
            self.scales.append(float(term.scale))
        return self._position[(key, term)]

    def feature(self, feature, key: int, weights: np.ndarray | None = None) -> None:
        factors = [self.term(t, key) for t in feature.factors]
        self.features.append([feature.kind] + factors + [-1] * (3 - len(factors)))
        if weights is not None:
            self.weights.append(weights)

    def arrays(self, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        weights = np.zeros((len(self.features), width))
        for row, w in enumerate(self.weights):
            weights[row, : len(w)] = w
        return (
            np.array(self.terms, dtype=np.int64).reshape(-1, 3),
            np.array(self.scales, dtype=float),
            np.array(self.features, dtype=np.int64).reshape(-1, 4),
            weights,
        )


@dataclass(frozen=True)
class StepProgram:
    """The four linear combinations of a step (the stages) as the kernel's tables.

    ``term_start`` and ``feature_start`` (N_STAGES + 1,) delimit each stage's rows of the tables;
    ``linear`` (N_STAGES, 2S + A + 1, K) is each stage's dense linear part over u = [s, a, s', 1];
    ``uses`` (N_STAGES, 3) whether it reads s, a, s'; ``outputs`` (N_STAGES,) its number of outputs K_c.
    """

    terms: np.ndarray
    scales: np.ndarray
    features: np.ndarray
    weights: np.ndarray
    term_start: np.ndarray
    feature_start: np.ndarray
    linear: np.ndarray
    uses: np.ndarray
    outputs: np.ndarray

    @classmethod
    def compile(
        cls,
        stages: list[tuple[FeatureSet | None, np.ndarray | None, int]],
        state_size: int,
        action_size: int,
    ) -> StepProgram:
        """``stages``: (feature set, weights (n_features,) or (n_features, K), K) for each stage in order; a
        stage without features (None) has K outputs that are always 0."""
        width = max(1, max(k for _, _, k in stages))
        offsets = {"s": 0, "a": state_size, "s'": state_size + action_size}
        linear = np.zeros((N_STAGES, 2 * state_size + action_size + 1, width))
        tables = _Tables()
        term_start, feature_start = [0], [0]
        for stage, (feature_set, weights, outputs) in enumerate(stages):
            features = [] if feature_set is None else feature_set.features
            if features:
                weights = np.asarray(weights, dtype=float).reshape(len(features), outputs)
            for row, feature in enumerate(features):
                w = weights[row]
                if feature.kind == KIND_CONSTANT:
                    linear[stage, -1, :outputs] += w
                elif feature.kind == KIND_TERM and feature.terms[0].function == "id":
                    term = feature.terms[0]
                    if term.source == "ds":
                        linear[stage, offsets["s'"] + term.index, :outputs] += w
                        linear[stage, offsets["s"] + term.index, :outputs] -= w
                    else:
                        linear[stage, offsets[term.source] + term.index, :outputs] += w
                else:
                    tables.feature(feature, stage, w)
            term_start.append(len(tables.terms))
            feature_start.append(len(tables.features))
        blocks = (
            slice(0, state_size),
            slice(state_size, state_size + action_size),
            slice(-1 - state_size, -1),
        )
        uses = np.array([[np.any(linear[c, b]) for b in blocks] for c in range(N_STAGES)], dtype=np.int64)
        terms, scales, features, weights = tables.arrays(width)
        return cls(
            terms,
            scales,
            features,
            weights,
            np.array(term_start, dtype=np.int64),
            np.array(feature_start, dtype=np.int64),
            linear,
            uses,
            np.array([k for _, _, k in stages], dtype=np.int64),
        )


@numba.njit(cache=True, nogil=True)
def _floor_mod(value, period):  # pragma: no cover - compiled
    """numpy's float ``mod`` (the sign of the divisor), as models.wrap uses it."""
    remainder = np.fmod(value, period)
    if remainder != 0.0:
        if (period < 0.0) != (remainder < 0.0):
            remainder += period
    else:
        remainder = np.copysign(0.0, period)
    return remainder


# The kernel steps a block of episodes ("slots") together, and every operation below loops over the slots:
# the table lookups and branches are paid once per block and step, not once per episode and step, and the
# inner loops are plain arithmetic on contiguous rows. Arrays of shape (quantity, slot).


@numba.njit(cache=True, nogil=True, inline="always")
def _terms_into(terms, scales, first, last, now, action, reached, n, values):  # pragma: no cover - compiled
    """values[j, :n] = function(scale * source[index]) for the table's terms first..last-1."""
    for j in range(first, last):
        source, index, function, scale = terms[j, 0], terms[j, 1], terms[j, 2], scales[j]
        if source == 0:
            for b in range(n):
                values[j, b] = now[index, b]
        elif source == 1:
            for b in range(n):
                values[j, b] = action[index, b]
        elif source == 2:
            for b in range(n):
                values[j, b] = reached[index, b]
        else:
            for b in range(n):
                values[j, b] = reached[index, b] - now[index, b]
        if function == 1:
            for b in range(n):
                values[j, b] = np.sin(values[j, b] * scale)
        elif function == 2:
            for b in range(n):
                values[j, b] = np.cos(values[j, b] * scale)


@numba.njit(cache=True, nogil=True, inline="always")
def _feature_into(features, f, term_values, n, out, row):  # pragma: no cover - compiled
    """out[row, :n] = feature f of the table: 1, t, |t|, t * t' or t * t' * t''."""
    kind, first, second, third = features[f, 0], features[f, 1], features[f, 2], features[f, 3]
    if kind == 0:
        for b in range(n):
            out[row, b] = 1.0
    elif kind == 1:
        for b in range(n):
            out[row, b] = term_values[first, b]
    elif kind == 2:
        for b in range(n):
            out[row, b] = abs(term_values[first, b])
    elif third < 0:
        for b in range(n):
            out[row, b] = term_values[first, b] * term_values[second, b]
    else:
        for b in range(n):
            out[row, b] = term_values[first, b] * term_values[second, b] * term_values[third, b]


@numba.njit(cache=True, nogil=True, inline="always")
def _add_scaled(out, stage, k, weight, values, row, n):  # pragma: no cover - compiled
    """out[stage, k, :n] += weight * values[row, :n]"""
    if weight != 0.0:
        for b in range(n):
            out[stage, k, b] += weight * values[row, b]


# Only arrays and indices are passed below, never tuples or slices: numba reference-counts each tuple
# member and each view it creates, and at every step of a nearly empty block that cost more than the work.
@numba.njit(cache=True, nogil=True, inline="always")
def _stage(
    stage, terms, scales, features, weights, term_start, feature_start, linear, uses, outputs,
    now, action, reached, n, term_values, feature_values, out,
):  # fmt: skip  # pragma: no cover - compiled
    """out[stage, k, :n] = the stage's linear combination k (StepProgram) of s = now, a = action, s' = reached."""
    state_size, action_size = now.shape[0], action.shape[0]
    last_row = linear.shape[1] - 1
    for k in range(outputs[stage]):
        constant = linear[stage, last_row, k]
        for b in range(n):
            out[stage, k, b] = constant
        if uses[stage, 0]:
            for i in range(state_size):
                _add_scaled(out, stage, k, linear[stage, i, k], now, i, n)
        if uses[stage, 1]:
            for i in range(action_size):
                _add_scaled(out, stage, k, linear[stage, state_size + i, k], action, i, n)
        if uses[stage, 2]:
            for i in range(state_size):
                _add_scaled(out, stage, k, linear[stage, state_size + action_size + i, k], reached, i, n)
    _terms_into(terms, scales, term_start[stage], term_start[stage + 1], now, action, reached, n, term_values)
    for f in range(feature_start[stage], feature_start[stage + 1]):
        _feature_into(features, f, term_values, n, feature_values, 0)
        for k in range(outputs[stage]):
            _add_scaled(out, stage, k, weights[f, k], feature_values, 0, n)


@numba.njit(cache=True, nogil=True, inline="always")
def _project(
    states, n, periodic, periodic_low, periods, bounded, low, high, stop_at_low, stop_at_high, stopped
):  # pragma: no cover - compiled
    """StateSpace.project of states[:, :n] in place: wrap the angles, clip the limits, apply the stops."""
    for p in range(periodic.shape[0]):
        i, start, period = periodic[p], periodic_low[p], periods[p]
        for b in range(n):
            offset = _floor_mod(states[i, b] - start, period)
            wrapped = start + (0.0 if offset >= period else offset)
            states[i, b] = start if wrapped >= start + period else wrapped
    if bounded.shape[0] == 0:
        return
    with_stops = stop_at_low.any() or stop_at_high.any()
    if with_stops:
        for j in range(states.shape[0]):
            for b in range(n):
                stopped[j, b] = False
    for c in range(bounded.shape[0]):
        i = bounded[c]
        for b in range(n):
            if states[i, b] < low[c]:
                states[i, b] = low[c]
                if with_stops:
                    for j in range(states.shape[0]):
                        stopped[j, b] |= stop_at_low[c, j] > 0.0
            elif states[i, b] > high[c]:
                states[i, b] = high[c]
                if with_stops:
                    for j in range(states.shape[0]):
                        stopped[j, b] |= stop_at_high[c, j] > 0.0
    if with_stops:
        for j in range(states.shape[0]):
            for b in range(n):
                if stopped[j, b]:
                    states[j, b] = 0.0


@numba.njit(cache=True, nogil=True)
def _episode_returns(
    thetas, starts, noise, policy, policy_tables, program, rules, space, with_space, horizon_reward, n_slots
):  # pragma: no cover - compiled
    """The return of every simulated episode, and the number of steps simulated.

    Row r runs thetas[r // N] from starts[r] (already in the state space) with the noise noise[:, r % N];
    each time step is steps 2-3 of eq. 11. A slot whose episode ends takes the next row.
    """
    family, gain, noise_std, inverse_scale, action_low, action_high = policy
    policy_terms, policy_scales, policy_features = policy_tables
    above, below, rule_rewards, with_rule_rewards = rules
    terms, scales, features, weights, term_start, feature_start, linear, uses, outputs = program
    periodic, periodic_low, periods, bounded, low, high, stop_at_low, stop_at_high = space
    horizon, n_rollouts, action_size = noise.shape
    n_rows, state_size = starts.shape
    n_params = thetas.shape[1]
    n_phi = policy_features.shape[0]
    n_rules = above.shape[0]
    n_slots = max(1, min(n_slots, n_rows))
    width = max(1, linear.shape[2])
    now, reached = np.empty((state_size, n_slots)), np.empty((state_size, n_slots))
    scaled, action = np.empty((state_size, n_slots)), np.empty((action_size, n_slots))
    phi = np.empty((max(n_phi, 1), n_slots))
    term_values = np.empty((max(terms.shape[0], policy_terms.shape[0], 1), n_slots))
    feature_values = np.empty((1, n_slots))
    out = np.empty((4, width, n_slots))
    stopped = np.empty((state_size, n_slots), dtype=np.bool_)
    theta = np.empty((n_params, n_slots))
    row_of, t_of = np.empty(n_slots, dtype=np.int64), np.empty(n_slots, dtype=np.int64)
    total, first = np.empty(n_slots), np.empty(n_slots, dtype=np.int64)
    returns = np.empty(n_rows)
    n_active, next_row, steps = n_slots, n_slots, 0
    for b in range(n_slots):
        row_of[b], t_of[b], total[b] = b, 0, 0.0
        for i in range(state_size):
            now[i, b] = starts[b, i]
        for c in range(n_params):
            theta[c, b] = thetas[b // n_rollouts, c]
    while n_active > 0:
        n = n_active
        steps += n
        # The policy: phi(s / observation_scale), then gain * theta_k . phi per action (eq. 19).
        for i in range(state_size):
            for b in range(n):
                scaled[i, b] = now[i, b] * inverse_scale[i]
        _terms_into(
            policy_terms, policy_scales, 0, policy_terms.shape[0], scaled, action, scaled, n, term_values
        )
        for f in range(n_phi):
            _feature_into(policy_features, f, term_values, n, phi, f)
        for k in range(action_size):
            for b in range(n):
                action[k, b] = 0.0
            for j in range(n_phi):
                c = k * n_phi + j
                for b in range(n):
                    action[k, b] += theta[c, b] * phi[j, b]
            for b in range(n):
                value = gain * action[k, b]
                draw = noise[t_of[b], row_of[b] % n_rollouts, k]
                if family == 0:  # linear Gaussian: clip(mean + noise_std * eps, low, high)
                    value = value + noise_std * draw
                    if value < action_low[k]:
                        value = action_low[k]
                    if value > action_high[k]:
                        value = action_high[k]
                    action[k, b] = value
                else:  # logistic: high with probability sigmoid(activation)
                    action[k, b] = (
                        action_high[k] if draw < 0.5 + 0.5 * np.tanh(0.5 * value) else action_low[k]
                    )
        # Stage 0, the learned transition model (eq. 18): s' = s + w . f(s, a), then the state space.
        _stage(  # the program's arrays one by one: see above
            0, terms, scales, features, weights, term_start, feature_start, linear, uses, outputs,
            now, action, now, n, term_values, feature_values, out,
        )  # fmt: skip
        for i in range(state_size):
            for b in range(n):
                reached[i, b] = now[i, b] + out[0, i, b]
        if with_space:
            _project(
                reached,
                n,
                periodic,
                periodic_low,
                periods,
                bounded,
                low,
                high,
                stop_at_low,
                stop_at_high,
                stopped,
            )
        # Stage 1, the learned reward model (eq. 18): r = w_r . g(s, a, s').
        _stage(  # the program's arrays one by one: see above
            1, terms, scales, features, weights, term_start, feature_start, linear, uses, outputs,
            now, action, reached, n, term_values, feature_values, out,
        )  # fmt: skip
        # Stage 2, the termination rules at the state reached; stage 3, their reward features there.
        any_fired = False
        for b in range(n):
            first[b] = -1
        if n_rules > 0:
            _stage(  # the program's arrays one by one: see above
                2, terms, scales, features, weights, term_start, feature_start, linear, uses, outputs,
                reached, action, reached, n, term_values, feature_values, out,
            )  # fmt: skip
            for rule in range(n_rules - 1, -1, -1):  # the first rule that fires is the one that counts
                for b in range(n):
                    if out[2, rule, b] > above[rule] or out[2, rule, b] < below[rule]:
                        first[b] = rule
                        any_fired = True
            if any_fired and with_rule_rewards:
                _stage(  # the program's arrays one by one: see above
                    3, terms, scales, features, weights, term_start, feature_start, linear, uses, outputs,
                    reached, action, reached, n, term_values, feature_values, out,
                )  # fmt: skip
        # Each slot's step: the reward, the end of its episode, and the next row for a slot that ended.
        for b in range(n - 1, -1, -1):
            step_reward = out[1, 0, b]
            check = step_reward  # a diverging model (state or reward no longer finite) ends with no reward
            for i in range(state_size):
                check += reached[i, b]
            ended = True
            if not np.isfinite(check):
                step_reward = 0.0
            elif first[b] >= 0:
                step_reward = rule_rewards[first[b]] + (out[3, first[b], b] if with_rule_rewards else 0.0)
            else:
                ended = False
            total[b] += step_reward
            t_of[b] += 1
            if not ended and t_of[b] < horizon:
                for i in range(state_size):
                    now[i, b] = reached[i, b]
                continue
            if not ended:
                total[b] += horizon_reward
            returns[row_of[b]] = total[b]
            if next_row < n_rows:  # the slot takes the next episode
                row_of[b], t_of[b], total[b] = next_row, 0, 0.0
                for i in range(state_size):
                    now[i, b] = starts[next_row, i]
                for c in range(n_params):
                    theta[c, b] = thetas[next_row // n_rollouts, c]
                next_row += 1
            else:  # no episode left: the last active slot (its step done, as b runs down) moves here
                last = n_active - 1
                if b != last:
                    row_of[b], t_of[b], total[b] = row_of[last], t_of[last], total[last]
                    for i in range(state_size):
                        now[i, b] = now[i, last]
                    for c in range(n_params):
                        theta[c, b] = theta[c, last]
                n_active -= 1
    return returns, steps


#: Episodes stepped together: enough for the inner loops to run long, few enough to stay in the L1 cache.
SLOTS = 64


@dataclass(frozen=True)
class RolloutKernel:
    """The models, the policy and the termination rules of one ask, compiled for :func:`_episode_returns`."""

    policy: tuple
    policy_tables: tuple
    program: tuple
    rules: tuple
    space: tuple
    state_space: object  # models.StateSpace or None: also applied to the start states, before the kernel

    @classmethod
    def compile(cls, model, policy, termination) -> RolloutKernel:
        """From a ``LinearModel``, a ``Policy`` and a ``Termination`` (rollouts.py)."""
        gaussian = policy.family == "linear_gaussian"
        policy_tables = _Tables()
        for feature in policy.features.features:
            policy_tables.feature(feature, 0)
        state_size = len(model.transition_weights)
        n_rules = len(termination.rewards)
        program = StepProgram.compile(
            [
                (model.transition_features, model.transition_weights.T, state_size),
                (model.reward_features, model.reward_weights, 1),
                (
                    termination.features if n_rules else None,
                    termination.weights if n_rules else None,
                    n_rules,
                ),
                (termination.reward_features, termination.reward_weights, n_rules),
            ],
            state_size,
            policy.action_size,
        )
        with_rule_rewards = bool(n_rules and termination.reward_features and len(termination.reward_features))
        space = model.state_space
        if space is None:
            no_int, no_float, no_stops = np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, state_size))
            space_arrays = (no_int, no_float, no_float, no_int, no_float, no_float, no_stops, no_stops)
        else:
            space_arrays = (
                np.ascontiguousarray(space.periodic_dimensions, dtype=np.int64),
                np.ascontiguousarray(space.periodic_low, dtype=float),
                np.ascontiguousarray(space.periods, dtype=float),
                np.ascontiguousarray(space.bounded_dimensions, dtype=np.int64),
                np.ascontiguousarray(space.low, dtype=float),
                np.ascontiguousarray(space.high, dtype=float),
                np.ascontiguousarray(space.stop_at_low, dtype=float),
                np.ascontiguousarray(space.stop_at_high, dtype=float),
            )
        return cls(
            policy=(
                _GAUSSIAN if gaussian else _LOGISTIC,
                float(policy.gain),
                float(policy.noise_std) if gaussian else 0.0,
                np.ascontiguousarray(policy.inverse_scale, dtype=float),
                np.ascontiguousarray(np.atleast_1d(policy.low), dtype=float),
                np.ascontiguousarray(np.atleast_1d(policy.high), dtype=float),
            ),
            policy_tables=policy_tables.arrays(1)[:3],
            program=(
                program.terms,
                program.scales,
                program.features,
                program.weights,
                program.term_start,
                program.feature_start,
                program.linear,
                program.uses,
                program.outputs,
            ),
            rules=(
                np.ascontiguousarray(termination.above, dtype=float).reshape(n_rules),
                np.ascontiguousarray(termination.below, dtype=float).reshape(n_rules),
                np.ascontiguousarray(termination.rewards, dtype=float).reshape(n_rules),
                with_rule_rewards,
            ),
            space=space_arrays,
            state_space=space,
        )

    def episode_returns(
        self,
        thetas: np.ndarray,
        starts: np.ndarray,
        noise: np.ndarray,
        horizon_reward: float,
        slots: int = SLOTS,
    ) -> tuple[np.ndarray, int]:
        """(returns (M * N,), steps simulated) of the M x N episodes: thetas (M, d), one start state per
        episode (M * N, S), theta-major, and the common policy noise (T, N, A); ``slots`` episodes at a time."""
        if self.state_space is not None:
            starts = self.state_space.project(starts)
        returns, steps = _episode_returns(
            np.ascontiguousarray(thetas, dtype=float),
            np.ascontiguousarray(starts, dtype=float),
            np.ascontiguousarray(noise, dtype=float),
            self.policy,
            self.policy_tables,
            self.program,
            self.rules,
            self.space,
            self.state_space is not None,
            float(horizon_reward),
            int(slots),
        )
        return returns, int(steps)


def warm_up() -> None:
    """Compile the kernel (or load it from numba's cache) now, on a one-step problem, rather than in the
    first ask: the Dockerfile and the test suite call it."""
    from mboa.client.policies import Policy
    from mboa.client.schema import REWARD_SOURCES, TERMINATION_SOURCES, TRANSITION_SOURCES, PolicySpec
    from mboa.service.optimizer.models import LinearModel
    from mboa.service.optimizer.rollouts import Termination

    policy = Policy(
        PolicySpec(
            family="linear_gaussian",
            observation_size=1,
            features=["s[0]"],
            action_low=[-1.0],
            action_high=[1.0],
        )
    )
    model = LinearModel(
        FeatureSet(["s[0]", "a[0]"], 1, 1, TRANSITION_SOURCES),
        FeatureSet(["1"], 1, 1, REWARD_SOURCES),
        np.zeros((1, 2)),
        np.ones(1),
        np.zeros(1),
        0.0,
        0,
    )
    termination = Termination.from_rules(FeatureSet([], 1, 1, TERMINATION_SOURCES), [])
    RolloutKernel.compile(model, policy, termination).episode_returns(
        np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1, 1)), 0.0
    )
