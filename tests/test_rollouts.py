"""Tests for mboa.service.optimizer.rollouts: the model-based prior mean m(D, theta) of eq. 11, Monte-Carlo
rollouts of the learned linear models, vectorized over thetas, with common random numbers and early exit."""

from __future__ import annotations

import numpy as np
import pytest

from mboa.client.features import FeatureSet
from mboa.client.policies import Policy
from mboa.client.schema import (
    REWARD_SOURCES,
    TERMINATION_SOURCES,
    TRANSITION_SOURCES,
    PolicySpec,
    TerminationRule,
)
from mboa.service.optimizer.models import LinearModel
from mboa.service.optimizer.rollouts import (
    CommonRandomNumbers,
    Termination,
    draw_common_random_numbers,
    model_mean,
)

BIG = 1e300


def _model(
    transition: list[str], W, reward: list[str], w_r, state_size: int = 1, action_size: int = 1
) -> LinearModel:
    return LinearModel(
        transition_features=FeatureSet(transition, state_size, action_size, TRANSITION_SOURCES),
        reward_features=FeatureSet(reward, state_size, action_size, REWARD_SOURCES),
        transition_weights=np.asarray(W, dtype=float),
        reward_weights=np.asarray(w_r, dtype=float),
        transition_residual_std=np.zeros(state_size),
        reward_residual_std=0.0,
        n_transitions=0,
    )


def _policy_1d(gain: float, noise_std: float = 0.0) -> Policy:
    return Policy(
        PolicySpec(
            family="linear_gaussian",
            observation_size=1,
            features=["s[0]"],
            gain=gain,
            action_low=[-BIG],
            action_high=[BIG],
            noise_std=noise_std,
        )
    )


def _termination(rules: list[TerminationRule], state_size: int = 1, action_size: int = 1) -> Termination:
    features = FeatureSet(
        [f for r in rules for f in r.features], state_size, action_size, TERMINATION_SOURCES
    )
    return Termination.from_rules(features, rules)


NO_TERMINATION = _termination([])


def _draws(policy: Policy, pool, n: int, horizon: int, seed: int) -> CommonRandomNumbers:
    return draw_common_random_numbers(
        np.random.default_rng(seed), np.asarray(pool, float), policy, n, horizon
    )


# ---------------------------------------------------------------------------------------------------------
# Closed forms for a 1-D linear system: s' = s + a with a = g theta s + sigma z,
# so s' = c s + sigma z where c = 1 + g theta.


def test_deterministic_linear_system_matches_the_geometric_sum() -> None:
    g, s0, T = 0.8, 1.5, 12
    model = _model(["a[0]"], [[1.0]], ["s'[0]"], [1.0])
    policy = _policy_1d(g)
    draws = _draws(policy, [[s0]], n=3, horizon=T, seed=0)
    thetas = np.array([[-1.0], [-0.6], [-0.25], [0.0], [0.3], [0.9]])
    means = model_mean(thetas, model, policy, NO_TERMINATION, draws)
    assert means.shape == (len(thetas),), f"model_mean shape {means.shape}, expected ({len(thetas)},)"
    for theta, m in zip(thetas[:, 0], means, strict=True):
        c = 1 + g * theta
        expected = s0 * sum(c**t for t in range(1, T + 1))
        assert m == pytest.approx(expected, rel=1e-10, abs=1e-12), (
            f"theta={theta}: m = {m}, closed form {expected}"
        )


def test_rollouts_from_given_starts_match_the_geometric_sum_from_each_start() -> None:
    # m(D, theta_i | s_0,i): every rollout of theta_i starts at starts[i], whatever the drawn initial states.
    g, T = 0.8, 12
    model = _model(["a[0]"], [[1.0]], ["s'[0]"], [1.0])
    policy = _policy_1d(g)
    draws = _draws(policy, [[5.0], [-3.0]], n=4, horizon=T, seed=0)
    thetas = np.array([[-1.0], [-0.25], [0.3]])
    starts = np.array([[1.5], [-0.7], [0.2]])
    means = model_mean(thetas, model, policy, NO_TERMINATION, draws, starts=starts)
    for theta, s0, m in zip(thetas[:, 0], starts[:, 0], means, strict=True):
        c = 1 + g * theta
        assert m == pytest.approx(s0 * sum(c**t for t in range(1, T + 1)), rel=1e-10, abs=1e-12)
    with pytest.raises(ValueError, match="starts must be"):
        model_mean(thetas, model, policy, NO_TERMINATION, draws, starts=starts[:2])


def test_rollouts_from_given_starts_share_the_common_policy_noise() -> None:
    model = _model(["s[0]", "a[0]"], [[-0.1, 0.5]], ["s[0]^2"], [-1.0])
    policy = _policy_1d(0.7, noise_std=0.3)
    draws = _draws(policy, [[2.0], [-1.0], [0.5]], n=6, horizon=25, seed=1)
    thetas = np.array([[-0.8], [0.1], [0.6]])
    starts = np.array([[1.5], [-0.7], [0.2]])
    together = model_mean(thetas, model, policy, NO_TERMINATION, draws, starts=starts)
    for i in range(len(thetas)):
        there = CommonRandomNumbers(np.repeat(starts[i : i + 1], 6, axis=0), draws.policy_noise)
        assert together[i] == model_mean(thetas[i], model, policy, NO_TERMINATION, there)[0]


def test_horizon_reward_is_added_once_per_episode_that_reaches_the_horizon() -> None:
    g, s0, T = 0.5, 2.0, 5
    model = _model(["a[0]"], [[1.0]], ["s'[0]"], [1.0])
    policy = _policy_1d(g)
    draws = _draws(policy, [[s0]], n=2, horizon=T, seed=0)
    theta = 0.4
    c = 1 + g * theta
    expected = s0 * sum(c**t for t in range(1, T + 1)) + 3.25
    m = model_mean(np.array([[theta]]), model, policy, NO_TERMINATION, draws, horizon_reward=3.25)[0]
    assert m == pytest.approx(expected, rel=1e-12), (
        f"m = {m}, expected geometric sum + horizon reward {expected}"
    )


def test_noisy_linear_system_second_moment_matches_closed_form() -> None:
    g, sigma, T, N = 1.0, 0.5, 5, 20_000
    pool = np.array([[1.0], [-2.0]])
    model = _model(["a[0]"], [[1.0]], ["s'[0]*s'[0]"], [1.0])
    policy = _policy_1d(g, noise_std=sigma)
    draws = _draws(policy, pool, n=N, horizon=T, seed=1)
    assert draws.policy_noise.shape == (T, N, 1), f"noise shape {draws.policy_noise.shape}"
    thetas = np.array([[-0.5], [0.2]])
    means = model_mean(thetas, model, policy, NO_TERMINATION, draws)
    for theta, m in zip(thetas[:, 0], means, strict=True):
        c = 1 + g * theta
        # Independent per-rollout returns from the same random numbers.
        s = draws.initial_states[:, 0].copy()
        returns = np.zeros(N)
        for t in range(T):
            s = c * s + sigma * draws.policy_noise[t, :, 0]
            returns += s**2
        assert m == pytest.approx(returns.mean(), rel=1e-10), (
            f"theta={theta}: m = {m}, rollouts give {returns.mean()}"
        )
        # Closed form: v_{t+1} = c^2 v_t + sigma^2, v_0 = E[s_0^2] over the uniformly resampled pool.
        v, expected = float(np.mean(pool[:, 0] ** 2)), 0.0
        for _ in range(T):
            v = c**2 * v + sigma**2
            expected += v
        se = returns.std(ddof=1) / np.sqrt(N)
        assert abs(m - expected) < 4 * se, f"theta={theta}: m = {m}, E[return] = {expected}, 4 SE = {4 * se}"


# ---------------------------------------------------------------------------------------------------------
# Termination rules.


def _drift(step: float) -> LinearModel:
    """s' = s + step, reward 1 per step."""
    return _model(["1"], [[step]], ["1"], [1.0])


@pytest.mark.parametrize(
    ("step", "rules", "horizon", "horizon_reward", "expected"),
    [
        (1.0, [TerminationRule(feature="s[0]", above=5.5, reward=10.0)], 20, 0.0, 5 * 1 + 10.0),
        (-1.0, [TerminationRule(feature="s[0]", below=-2.5, reward=-7.0)], 20, 0.0, 2 * 1 - 7.0),
        (1.0, [TerminationRule(feature="|s[0]|", above=3.5, reward=0.0)], 20, 100.0, 3 * 1 + 0.0),
        # The horizon comes before the rule: T rewards and the horizon reward.
        (1.0, [TerminationRule(feature="s[0]", above=5.5, reward=10.0)], 4, 3.5, 4 * 1 + 3.5),
        # The rule fires on the last step: the episode ended by termination, so no horizon reward.
        (1.0, [TerminationRule(feature="s[0]", above=5.5, reward=10.0)], 6, 3.5, 5 * 1 + 10.0),
        # Two rules: the one that fires first in time.
        (
            1.0,
            [
                TerminationRule(feature="s[0]", above=5.5, reward=10.0),
                TerminationRule(feature="s[0]", above=3.5, reward=20.0),
            ],
            20,
            0.0,
            3 * 1 + 20.0,
        ),
        # Two rules that fire on the same step: the reward of the first rule in the list.
        (
            1.0,
            [
                TerminationRule(feature="s[0]", above=2.5, reward=10.0),
                TerminationRule(feature="s[0]", above=2.7, reward=20.0),
            ],
            20,
            0.0,
            2 * 1 + 10.0,
        ),
    ],
    ids=["above", "below", "abs-feature", "horizon-first", "fires-on-last-step", "earlier-rule", "same-step"],
)
def test_termination_rules_end_the_episode_with_their_reward(
    step, rules, horizon, horizon_reward, expected
) -> None:
    policy = _policy_1d(1.0)
    draws = _draws(policy, [[0.0]], n=4, horizon=horizon, seed=2)
    thetas = np.array([[0.0], [0.7], [-0.3]])  # the drift ignores the action
    means = model_mean(
        thetas, _drift(step), policy, _termination(rules), draws, horizon_reward=horizon_reward
    )
    np.testing.assert_allclose(means, expected, rtol=0, atol=1e-12, err_msg="wrong return with termination")


def test_termination_from_rules_thresholds() -> None:
    rules = [
        TerminationRule(feature="s[0]", above=1.0, reward=2.0),
        TerminationRule(feature="|s[1]|", below=0.5, reward=-3.0),
    ]
    term = _termination(rules, state_size=2)
    np.testing.assert_array_equal(
        term.above, [1.0, np.inf], err_msg="above: +inf where there is no upper bound"
    )
    np.testing.assert_array_equal(
        term.below, [-np.inf, 0.5], err_msg="below: -inf where there is no lower bound"
    )
    ended, reward = term.check(np.array([[2.0, 1.0], [0.0, 0.1], [0.0, 1.0], [3.0, 0.0]]))
    np.testing.assert_array_equal(ended, [True, True, False, True], err_msg="which states end the episode")
    np.testing.assert_array_equal(
        reward[ended], [2.0, -3.0, 2.0], err_msg="reward of the first rule that fired"
    )


def test_diverging_model_gives_finite_returns() -> None:
    # s' = s (1 + 1e100): overflows to inf after a few steps; reward s'[0] and s'[0]*s'[0].
    policy = _policy_1d(1.0, noise_std=0.1)
    draws = _draws(policy, [[1.0], [-1.0]], n=8, horizon=10, seed=3)
    thetas = np.array([[0.0], [0.5], [-1.0]])
    for reward in (["s'[0]"], ["s'[0]*s'[0]"], ["1", "ds[0]"]):
        model = _model(["s[0]"], [[1e100]], reward, [1.0] * len(reward))
        with np.errstate(over="ignore", invalid="ignore"):
            means = model_mean(thetas, model, policy, NO_TERMINATION, draws, horizon_reward=5.0)
        assert np.all(np.isfinite(means)), f"reward {reward}: diverging model gives non-finite means {means}"


def test_rollout_ends_when_the_state_stops_being_finite() -> None:
    # model_mean's documented behaviour: "A simulated episode whose state or reward stops being finite (a
    # diverging linear model) ends there with no further reward." Here the reward is constant (1 per step),
    # so only the state diverges: s_t = 1e100^t, finite for t = 1, 2, 3 and inf from t = 4 on. The episode
    # must end at step 4 with return 3 and without the horizon reward (it did not reach the horizon).
    policy = _policy_1d(1.0)
    draws = _draws(policy, [[1.0]], n=2, horizon=10, seed=4)
    model = _model(["s[0]"], [[1e100]], ["1"], [1.0])
    with np.errstate(over="ignore", invalid="ignore"):
        means = model_mean(
            np.array([[0.0], [0.5]]), model, policy, NO_TERMINATION, draws, horizon_reward=100.0
        )
    np.testing.assert_allclose(
        means,
        3.0,
        rtol=0,
        atol=1e-12,
        err_msg="an episode whose state became inf kept collecting reward (and the horizon reward)",
    )


# ---------------------------------------------------------------------------------------------------------
# Common random numbers, early exit, and a slow reference simulation.

SCALE = np.array([1.0, 2.0])
GAIN, SIGMA, LOW, HIGH = 2.0, 0.2, -1.0, 1.0
# s0' = s0 + 0.1 s1 + 0.02;  s1' = s1 + 0.2 s0 + 0.3 a - 0.01  (an unstable, inverted-pendulum-like system)
W2 = np.array([[0.0, 0.1, 0.0, 0.02], [0.2, 0.0, 0.3, -0.01]])
W_R2 = np.array([1.0, -0.5, -0.1])  # r = 1 - 0.5 s0'^2 - 0.1 |a|
RULES2 = [
    TerminationRule(feature="s[0]", above=1.5, reward=-5.0),
    TerminationRule(feature="s[0]", below=-1.5, reward=-6.0),
    TerminationRule(feature="|s[1]|", above=2.0, reward=-3.0),
]
HORIZON2, HORIZON_REWARD2 = 30, 4.0
POOL2 = np.array([[0.1, 0.0], [-0.2, 0.1], [0.3, -0.2], [0.0, 0.05]])


def _system2() -> tuple[LinearModel, Policy, Termination]:
    model = _model(["s[0]", "s[1]", "a[0]", "1"], W2, ["1", "s'[0]*s'[0]", "|a[0]|"], W_R2, state_size=2)
    policy = Policy(
        PolicySpec(
            family="linear_gaussian",
            observation_size=2,
            observation_scale=SCALE.tolist(),
            features=["s[0]", "s[1]"],
            gain=GAIN,
            action_low=[LOW],
            action_high=[HIGH],
            noise_std=SIGMA,
        )
    )
    return model, policy, _termination(RULES2, state_size=2)


def _reference_return(theta: np.ndarray, s0: np.ndarray, noise: np.ndarray) -> tuple[float, bool]:
    """One rollout, step by step, written independently of the module: (return, terminated)."""
    s = s0.astype(float).copy()
    total = 0.0
    for t in range(HORIZON2):
        x = s / SCALE
        a = min(max(GAIN * (theta[0] * x[0] + theta[1] * x[1]) + SIGMA * noise[t], LOW), HIGH)
        n = np.array(
            [
                s[0] + W2[0, 0] * s[0] + W2[0, 1] * s[1] + W2[0, 2] * a + W2[0, 3],
                s[1] + W2[1, 0] * s[0] + W2[1, 1] * s[1] + W2[1, 2] * a + W2[1, 3],
            ]
        )
        r = W_R2[0] + W_R2[1] * n[0] * n[0] + W_R2[2] * abs(a)
        if n[0] > 1.5:
            return total - 5.0, True
        if n[0] < -1.5:
            return total - 6.0, True
        if abs(n[1]) > 2.0:
            return total - 3.0, True
        total += r
        s = n
    return total + HORIZON_REWARD2, False


def _reference_mean(theta: np.ndarray, draws: CommonRandomNumbers) -> tuple[float, int]:
    results = [
        _reference_return(theta, draws.initial_states[j], draws.policy_noise[:, j, 0])
        for j in range(draws.n_rollouts)
    ]
    return float(np.mean([r for r, _ in results])), sum(ended for _, ended in results)


THETAS2 = np.array([[-1.0, -1.0], [-0.6, -0.9], [0.0, 0.0], [0.5, -0.3], [-0.3, 0.4], [1.0, 1.0]])


def test_model_mean_equals_a_slow_reference_simulation() -> None:
    model, policy, termination = _system2()
    draws = _draws(policy, POOL2, n=40, horizon=HORIZON2, seed=5)
    means = model_mean(THETAS2, model, policy, termination, draws, horizon_reward=HORIZON_REWARD2)
    n_terminated = 0
    for theta, m in zip(THETAS2, means, strict=True):
        expected, ended = _reference_mean(theta, draws)
        n_terminated += ended
        assert m == pytest.approx(expected, rel=1e-10, abs=1e-10), (
            f"theta={theta}: m = {m}, reference {expected}"
        )
    total = len(THETAS2) * draws.n_rollouts
    assert 0 < n_terminated < total, f"test data: {n_terminated}/{total} rollouts terminated; need a mix"


def test_one_theta_alone_equals_its_value_inside_a_batch() -> None:
    model, policy, termination = _system2()
    draws = _draws(policy, POOL2, n=40, horizon=HORIZON2, seed=6)
    batch = model_mean(THETAS2, model, policy, termination, draws, horizon_reward=HORIZON_REWARD2)
    for k, theta in enumerate(THETAS2):
        alone = model_mean(theta, model, policy, termination, draws, horizon_reward=HORIZON_REWARD2)
        assert alone.shape == (1,), f"a single theta of shape (d,) should give shape (1,), got {alone.shape}"
        assert alone[0] == pytest.approx(batch[k], rel=1e-12, abs=1e-12), (
            f"theta {theta}: alone {alone[0]} != in batch {batch[k]} (common random numbers broken)"
        )
    reversed_batch = model_mean(
        THETAS2[::-1], model, policy, termination, draws, horizon_reward=HORIZON_REWARD2
    )
    np.testing.assert_allclose(
        reversed_batch[::-1], batch, rtol=1e-12, atol=1e-12, err_msg="depends on batch order"
    )


def test_repeated_calls_are_identical_and_new_draws_differ() -> None:
    model, policy, termination = _system2()
    draws = _draws(policy, POOL2, n=40, horizon=HORIZON2, seed=7)
    first = model_mean(THETAS2, model, policy, termination, draws, horizon_reward=HORIZON_REWARD2)
    second = model_mean(THETAS2, model, policy, termination, draws, horizon_reward=HORIZON_REWARD2)
    np.testing.assert_array_equal(first, second, err_msg="the same draws give different means")
    again = _draws(policy, POOL2, n=40, horizon=HORIZON2, seed=7)
    np.testing.assert_array_equal(
        model_mean(THETAS2, model, policy, termination, again, horizon_reward=HORIZON_REWARD2),
        first,
        err_msg="the same seed gives different means",
    )
    other = _draws(policy, POOL2, n=40, horizon=HORIZON2, seed=8)
    different = model_mean(THETAS2, model, policy, termination, other, horizon_reward=HORIZON_REWARD2)
    assert np.all(different != first), (
        f"different random numbers gave identical means: {first} vs {different}"
    )


def test_draw_common_random_numbers_resamples_the_observed_initial_states() -> None:
    _, policy, _ = _system2()
    draws = _draws(policy, POOL2, n=400, horizon=7, seed=9)
    assert draws.n_rollouts == 400 and draws.horizon == 7, "n_rollouts / horizon of the draws"
    assert draws.initial_states.shape == (400, 2), f"initial states shape {draws.initial_states.shape}"
    assert draws.policy_noise.shape == (7, 400, 1), f"policy noise shape {draws.policy_noise.shape}"
    rows = {tuple(row) for row in draws.initial_states}
    assert rows == {tuple(row) for row in POOL2}, f"initial states are not (all of) the pool's states: {rows}"


def test_a_rule_on_a_weighted_sum_of_features_ends_the_episode_where_the_sum_crosses() -> None:
    """Two states drift by +1 and +2 per step from 0, so after t steps s = (t, 2t) and the rule's value
    2*s[0] - s[1] + 0.1*s[0]*s[1] = 0.2 t^2 first exceeds 4 at t = 5. Reward 1 on steps 1-4, 7 on step 5."""
    model = _model(["1"], [[1.0], [2.0]], ["1"], [1.0], state_size=2)
    rule = TerminationRule(
        feature=["s[0]", "s[1]", "s[0]*s[1]"], weights=[2.0, -1.0, 0.1], above=4.0, reward=7.0
    )
    termination = _termination([rule], state_size=2)
    policy = Policy(
        PolicySpec(
            family="linear_gaussian",
            observation_size=2,
            features=["s[0]"],
            action_low=[-1.0],
            action_high=[1.0],
        )
    )
    draws = _draws(policy, [[0.0, 0.0]], 1, 20, 0)
    assert model_mean(np.zeros((1, 1)), model, policy, termination, draws)[0] == pytest.approx(11.0)


def test_a_rule_with_a_list_of_features_needs_one_weight_each() -> None:
    with pytest.raises(ValueError, match="one weight per feature"):
        TerminationRule(feature=["s[0]", "s[1]"], weights=[1.0], above=1.0)
