"""Tests for the model diagnostics (service/optimizer/diagnostics.py, ModelDiagnostics in client/schema.py)
and the worker's warning about a low beta (client/worker.py BetaWatch): the reported held-out one-step
errors and the correlation of m(theta) with the returns equal an independent computation (scikit-learn's
Ridge on hand-built feature matrices, numpy.corrcoef, scipy.stats.pearsonr) on the same trajectories."""

from __future__ import annotations

import logging
import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import pearsonr
from sklearn.linear_model import LinearRegression, Ridge

from mboa.client.policies import Policy
from mboa.client.schema import ModelDiagnostics, StudySpec, Trial
from mboa.client.worker import BetaWatch, run_episode, run_worker
from mboa.service.optimizer.diagnostics import (
    episode_folds,
    held_out_returns,
    model_diagnostics,
    model_return_correlation,
    one_step_errors,
)
from mboa.service.optimizer.mboa import Optimizer, episode_from
from mboa.service.optimizer.models import EpisodeData
from mboa.sims.cartpole import HORIZON, HORIZON_REWARD, CartPoleEnv, preset

BALANCING = np.array([0.4, 0.6, 1.0, 0.6])  # lasts the 1000 steps


def cartpole_episodes(n: int, seed: int = 0) -> list[EpisodeData]:
    """n episodes of the cart-pole simulator: every third one balancing to the horizon, the others random
    thetas that fail (terminated) after a few dozen steps."""
    spec = preset()
    rng = np.random.default_rng(seed)
    episodes = []
    for k in range(n):
        theta = BALANCING if k % 3 == 0 else rng.uniform(-1.0, 1.0, 4)
        _, trajectory = run_episode(
            CartPoleEnv(), Policy(spec.policy), theta, np.random.default_rng(k), HORIZON
        )
        episodes.append(episode_from(trajectory))
    return episodes


def cartpole_spec(**model_changes) -> StudySpec:
    spec = preset()
    return spec.model_copy(update={"model": spec.model.model_copy(update=model_changes)})


# -- the independent computation ------------------------------------------------------------------------------
# The preset's features written out by hand: f = (x, x_dot, theta, theta_dot, a, 1), g = (1, |theta'|, |x'|,
# |theta' - theta|).
def cartpole_f(s: np.ndarray, a: np.ndarray) -> np.ndarray:
    return np.column_stack([s[:, 0], s[:, 1], s[:, 2], s[:, 3], a[:, 0], np.ones(len(s))])


def cartpole_g(s: np.ndarray, a: np.ndarray, n: np.ndarray) -> np.ndarray:
    return np.column_stack([np.ones(len(s)), np.abs(n[:, 2]), np.abs(n[:, 0]), np.abs(n[:, 2] - s[:, 2])])


def by_hand(episodes, f, g, ridge: float, horizon: int, horizon_reward: float, folds: int = 5):
    """Held-out RMSEs by K-fold over episodes (episode k in fold k mod K), fitted by scikit-learn."""
    K = min(len(episodes), folds)

    def rows(eps):
        s = np.vstack([e.states[:-1] for e in eps])
        a = np.vstack([e.actions for e in eps])
        n = np.vstack([e.states[1:] for e in eps])
        r, fit_reward = [], []
        for e in eps:
            rewards = e.rewards.astype(float).copy()
            keep = np.ones(len(rewards), dtype=bool)
            if e.terminated:
                keep[-1] = False  # the reward of a termination rule's step is the rule's
            elif len(rewards) == horizon:
                rewards[-1] -= horizon_reward
            r.append(rewards)
            fit_reward.append(keep)
        return s, a, n, np.concatenate(r), np.concatenate(fit_reward)

    def regression():
        return Ridge(alpha=ridge, fit_intercept=False) if ridge > 0 else LinearRegression(fit_intercept=False)

    state_sq, naive_sq, reward_sq, n_steps, n_reward = 0.0, 0.0, 0.0, 0, 0
    for k in range(K):
        train = [e for i, e in enumerate(episodes) if i % K != k]
        test = [e for i, e in enumerate(episodes) if i % K == k]
        s, a, n, r, keep = rows(train)
        transition = regression().fit(f(s, a), n - s)
        reward = regression().fit(g(s[keep], a[keep], n[keep]), r[keep])
        s, a, n, r, keep = rows(test)
        state_sq = state_sq + np.sum((s + transition.predict(f(s, a)) - n) ** 2, axis=0)
        naive_sq = naive_sq + np.sum((s - n) ** 2, axis=0)
        reward_sq += np.sum((reward.predict(g(s[keep], a[keep], n[keep])) - r[keep]) ** 2)
        n_steps += len(s)
        n_reward += int(keep.sum())
    return np.sqrt(state_sq / n_steps), np.sqrt(naive_sq / n_steps), math.sqrt(reward_sq / n_reward)


# -- one-step errors --------------------------------------------------------------------------------------------
def test_the_folds_are_episode_k_mod_k_and_leave_one_out_up_to_five_episodes() -> None:
    assert list(episode_folds(3)) == [0, 1, 2]
    assert list(episode_folds(7)) == [0, 1, 2, 3, 4, 0, 1]
    assert list(episode_folds(7, folds=3)) == [0, 1, 2, 0, 1, 2, 0]


@pytest.mark.parametrize("n_episodes", [2, 3, 7])
def test_cartpole_one_step_errors_equal_scikit_learn_on_the_same_trajectories(n_episodes: int) -> None:
    episodes = cartpole_episodes(n_episodes)
    assert any(e.terminated for e in episodes) and any(len(e.rewards) == HORIZON for e in episodes)
    spec = preset()
    errors = one_step_errors(spec, episodes)
    state, naive, reward = by_hand(episodes, cartpole_f, cartpole_g, 1e-6, HORIZON, HORIZON_REWARD)
    assert errors.n_episodes == n_episodes and errors.folds == min(n_episodes, 5)
    assert errors.n_transitions == sum(len(e.rewards) for e in episodes)
    assert errors.n_reward_steps == sum(len(e.rewards) - e.terminated for e in episodes)
    np.testing.assert_allclose(errors.no_change_rmse, naive, rtol=1e-12)
    # x' = x + tau x_dot and theta' = theta + tau theta_dot are linear in these features (errors near 0 once
    # a fold's training episodes span the state); the other two errors are the Euler step's nonlinearity.
    np.testing.assert_allclose(errors.state_rmse, state, rtol=1e-5, atol=1e-7 * naive.min())
    assert errors.state_rmse[1] > 1e-6 and errors.state_rmse[3] > 1e-5
    assert np.all(errors.state_rmse < 0.5 * errors.no_change_rmse)
    assert errors.reward_rmse == pytest.approx(reward, rel=1e-5)


def test_with_poor_features_and_no_ridge_the_errors_still_equal_scikit_learn() -> None:
    """Every dimension's error large: the comparison is relative throughout."""
    episodes = cartpole_episodes(6, seed=1)
    spec = cartpole_spec(transition_features=("s[2]", "a[0]"), reward_features=("1", "|s'[2]|"), ridge=0.0)
    errors = one_step_errors(spec, episodes)

    def f(s, a):
        return np.column_stack([s[:, 2], a[:, 0]])

    def g(s, a, n):
        return np.column_stack([np.ones(len(s)), np.abs(n[:, 2])])

    state, naive, reward = by_hand(episodes, f, g, 0.0, HORIZON, HORIZON_REWARD)
    np.testing.assert_allclose(errors.state_rmse, state, rtol=1e-8)
    np.testing.assert_allclose(errors.no_change_rmse, naive, rtol=1e-12)
    assert errors.reward_rmse == pytest.approx(reward, rel=1e-8)
    assert errors.reward_rmse > 0.1


# A noiseless linear system in the preset's features: s' = s + W f(s, a), r = w_r . g(s, a, s').
W_LINEAR = np.array(
    [
        [0.00, 0.02, 0.00, 0.00, 0.00, 0.001],
        [-0.01, 0.00, 0.15, 0.00, 0.01, 0.000],
        [0.00, 0.00, 0.00, 0.02, 0.00, -0.002],
        [0.00, 0.00, 0.30, -0.01, -0.02, 0.000],
    ]
)
W_R_LINEAR = np.array([1.0, -3.0, -0.5, -2.0])


def linear_episodes(n: int, steps: int = 60, seed: int = 0) -> list[EpisodeData]:
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n):
        s = [rng.uniform(-0.1, 0.1, 4)]
        actions = rng.uniform(-1.0, 1.0, (steps, 1))
        for a in actions:
            s.append(s[-1] + W_LINEAR @ cartpole_f(s[-1][None], a[None])[0])
        states = np.array(s)
        rewards = cartpole_g(states[:-1], actions, states[1:]) @ W_R_LINEAR
        episodes.append(EpisodeData(states, actions, rewards, False))
    return episodes


def test_a_noiseless_linear_system_has_a_held_out_one_step_error_of_zero() -> None:
    episodes = linear_episodes(6)
    spec = cartpole_spec(termination=(), horizon_reward=0.0, ridge=0.0)
    errors = one_step_errors(spec, episodes)
    _, naive, _ = by_hand(episodes, cartpole_f, cartpole_g, 0.0, HORIZON, 0.0)
    assert np.all(errors.no_change_rmse > 1e-3)
    np.testing.assert_allclose(errors.no_change_rmse, naive, rtol=1e-12)
    assert np.all(errors.state_rmse < 1e-12 * np.maximum(1.0, errors.no_change_rmse))
    assert errors.reward_rmse < 1e-12


TWO_PI = 2 * math.pi


def rotating_episodes(n: int = 6, steps: int = 80, seed: int = 0) -> list[EpisodeData]:
    """theta' = wrap(theta + 0.1 omega), omega' = omega + 0.05 a: the angle crosses the wrap often."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n):
        s = [np.array([rng.uniform(-math.pi, math.pi), rng.uniform(2.0, 6.0)])]
        actions = rng.uniform(-1.0, 1.0, (steps, 1))
        for a in actions:
            angle = (s[-1][0] + 0.1 * s[-1][1] + math.pi) % TWO_PI - math.pi
            s.append(np.array([angle, s[-1][1] + 0.05 * a[0]]))
        states = np.array(s)
        episodes.append(EpisodeData(states, actions, -np.abs(states[1:, 0]), False))
    return episodes


def rotation_spec(periodic: bool) -> StudySpec:
    return StudySpec.model_validate(
        {
            "name": "rotation",
            "policy": {
                "family": "linear_gaussian",
                "observation_size": 2,
                "features": ["s[0]", "s[1]"],
                "action_low": [-1.0],
                "action_high": [1.0],
            },
            "model": {
                "transition_features": ["s[1]", "a[0]"],
                "reward_features": ["1", "|s'[0]|"],
                "horizon": 100,
                "ridge": 0.0,
                "periodic": [{"dimension": 0, "period": TWO_PI}] if periodic else [],
            },
        }
    )


def test_a_periodic_dimension_is_measured_by_the_wrapped_difference() -> None:
    episodes = rotating_episodes()
    crossings = sum(int(np.sum(np.abs(np.diff(e.states[:, 0])) > math.pi)) for e in episodes)
    assert crossings >= 10
    wrapped = one_step_errors(rotation_spec(periodic=True), episodes)
    assert wrapped.state_rmse[0] < 1e-12 and wrapped.state_rmse[1] < 1e-12
    changes = np.concatenate([np.diff(e.states, axis=0) for e in episodes])
    wrapped_change = (changes[:, 0] + math.pi) % TWO_PI - math.pi
    assert wrapped.no_change_rmse[0] == pytest.approx(np.sqrt(np.mean(wrapped_change**2)), rel=1e-12)
    assert wrapped.reward_rmse < 1e-12
    # Undeclared, the 2 pi jumps poison the fit and count as errors.
    raw = one_step_errors(rotation_spec(periodic=False), episodes)
    assert raw.state_rmse[0] > 0.1
    assert raw.no_change_rmse[0] == pytest.approx(np.sqrt(np.mean(changes[:, 0] ** 2)), rel=1e-12)


def test_fewer_than_two_episodes_with_a_step_or_no_model_give_none() -> None:
    episodes = cartpole_episodes(2)
    empty = EpisodeData(episodes[0].states[:1], np.zeros((0, 1)), np.zeros(0), False)
    assert one_step_errors(preset(), episodes[:1]) is None
    assert one_step_errors(preset(), [episodes[0], empty]) is None
    assert one_step_errors(preset(), []) is None
    boa = StudySpec.model_validate({**preset().model_dump(), "algorithm": "boa", "model": None})
    assert one_step_errors(boa, episodes) is None
    with pytest.raises(ValueError, match="folds"):
        one_step_errors(preset(), episodes, folds=1)


# -- correlation --------------------------------------------------------------------------------------------------
def test_the_correlation_equals_numpy_and_scipy() -> None:
    rng = np.random.default_rng(3)
    m = rng.normal(0.0, 1000.0, 12)
    y = 0.7 * m + rng.normal(0.0, 800.0, 12)
    r = model_return_correlation(list(m), list(y))
    assert r == pytest.approx(np.corrcoef(m, y)[0, 1], rel=1e-12)
    assert r == pytest.approx(pearsonr(m, y).statistic, rel=1e-12)


def test_the_correlation_leaves_out_trials_without_m_and_needs_three_varying_pairs() -> None:
    m = [None, 1.0, 2.0, math.nan, 4.0, 3.0]
    y = [9.0, 1.5, 1.0, 7.0, 5.0, 2.0]
    kept_m, kept_y = [1.0, 2.0, 4.0, 3.0], [1.5, 1.0, 5.0, 2.0]
    assert model_return_correlation(m, y) == pytest.approx(pearsonr(kept_m, kept_y).statistic, rel=1e-12)
    assert model_return_correlation([1.0, 2.0], [3.0, 4.0]) is None
    assert model_return_correlation([1.0, None, 2.0], [3.0, 4.0, 5.0]) is None
    assert model_return_correlation([1.0, 1.0, 1.0], [3.0, 4.0, 5.0]) is None
    assert model_return_correlation([1.0, 2.0, 3.0], [4.0, 4.0, 4.0]) is None
    assert model_return_correlation([1.0, 2.0, 3.0], [3.0, 2.0, 1.0]) == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="one of each per trial"):
        model_return_correlation([1.0, 2.0, 3.0], [1.0, 2.0])


def test_the_diagnostics_of_an_mboa_run_on_cartpole_equal_an_independent_computation() -> None:
    """m(theta) as each ask recorded it, the returns as told, the trajectories as stored."""
    horizon = 200  # short episodes and a small budget keep the 8 asks quick
    spec = preset(acquisition={"budget": 40}, gp={"restarts": 2})
    spec = spec.model_copy(update={"model": spec.model.model_copy(update={"horizon": horizon})})
    optimizer = Optimizer(spec)
    env, policy, rng = CartPoleEnv(horizon=horizon), Policy(spec.policy), np.random.default_rng(0)
    pairs, betas, episodes = [], [], []
    for _ in range(8):
        suggestion = optimizer.ask()
        value, trajectory = run_episode(env, policy, suggestion.theta, rng, horizon)
        optimizer.tell(suggestion.key, value, trajectory)
        pairs.append((suggestion.info.model_mean, value))
        betas.append(suggestion.info.beta)
        episodes.append(episode_from(trajectory))
    recorded = [(m, v) for m, v in pairs if m is not None]
    assert len(recorded) >= 6
    diagnostics = model_diagnostics(spec, episodes, pairs, betas)
    m, y = np.array(recorded).T
    assert diagnostics.model_return_correlation == pytest.approx(pearsonr(m, y).statistic, rel=1e-9)
    assert diagnostics.n_model_returns == len(recorded)
    state, naive, reward = by_hand(episodes, cartpole_f, cartpole_g, 1e-6, horizon, HORIZON_REWARD)
    np.testing.assert_allclose(diagnostics.state_rmse, state, rtol=1e-5, atol=1e-7 * naive.min())
    np.testing.assert_allclose(diagnostics.no_change_rmse, naive, rtol=1e-12)
    assert diagnostics.reward_rmse == pytest.approx(reward, rel=1e-5)
    assert diagnostics.beta_recent == [b for b in betas if b is not None]
    assert diagnostics.n_episodes == 8 and diagnostics.folds == 5


# -- the reply and its warnings -----------------------------------------------------------------------------------
def test_the_reply_round_trips_through_json_and_says_nothing_when_all_is_well() -> None:
    episodes = cartpole_episodes(4)
    pairs = [(100.0, 120.0), (5000.0, 4000.0), (29000.0, 29700.0), (300.0, 250.0), (None, 30.0)]
    diagnostics = model_diagnostics(preset(), episodes, pairs, [None, 0.9, 0.8, 1.0])
    assert ModelDiagnostics.model_validate_json(diagnostics.model_dump_json()) == diagnostics
    assert diagnostics.warnings == []
    assert diagnostics.study == "cartpole" and diagnostics.n_episodes == 4 and diagnostics.folds == 4
    assert diagnostics.beta_recent == [0.9, 0.8, 1.0] and diagnostics.n_model_returns == 4
    schema = ModelDiagnostics.model_json_schema()["properties"]
    assert all(schema[field].get("description") for field in ModelDiagnostics.model_fields)


def test_a_low_beta_for_five_asks_is_a_warning_counting_the_whole_stretch() -> None:
    episodes = cartpole_episodes(2)
    low = [0.8, 0.05, None, 0.0, 0.0, 0.02, 0.0, 0.01, 0.0]
    diagnostics = model_diagnostics(preset(), episodes, [], low)
    assert diagnostics.beta_recent == [0.8, 0.05, 0.0, 0.0, 0.02, 0.0, 0.01, 0.0]
    (warning,) = diagnostics.warnings
    assert warning.startswith("beta has stayed below 0.1 for the last 7 asks (the latest 0)")
    assert "the model is not being used" in warning
    assert model_diagnostics(preset(), episodes, [], low[:-4] + [0.2, 0, 0, 0, 0]).warnings == []
    assert len(model_diagnostics(preset(), episodes, [], [0.0] * 30).beta_recent) == 10


def test_a_dimension_the_model_predicts_no_better_than_no_change_is_a_warning() -> None:
    """A random walk in dimension 0 that no feature explains: the held-out fit only adds noise."""
    rng = np.random.default_rng(5)
    episodes = []
    for _ in range(6):
        actions = rng.uniform(-1.0, 1.0, (50, 1))
        walk = np.cumsum(np.concatenate([[0.0], rng.normal(0.0, 0.1, 50)]))
        states = np.column_stack([walk, np.zeros(51), np.zeros(51), np.zeros(51)])
        episodes.append(EpisodeData(states, actions, np.zeros(50), False))
    spec = cartpole_spec(transition_features=("a[0]",), termination=(), horizon_reward=0.0)
    diagnostics = model_diagnostics(spec, episodes, [], [])
    (warning,) = diagnostics.warnings
    assert warning.startswith("state dimension 0: the transition model's held-out one-step error")
    assert "is not below that of predicting no change" in warning and "model.periodic" in warning
    assert diagnostics.state_rmse[0] >= diagnostics.no_change_rmse[0] > 0
    assert diagnostics.state_rmse[1:] == [0.0, 0.0, 0.0] and diagnostics.no_change_rmse[1:] == [0.0, 0.0, 0.0]


def test_weak_or_negative_correlations_and_far_off_model_returns_are_warnings() -> None:
    episodes = cartpole_episodes(2)
    weak = model_diagnostics(preset(), episodes, [(1.0, 2.0), (2.0, 1.0), (3.0, 2.5), (4.0, 1.5)], [])
    assert weak.model_return_correlation == pytest.approx(pearsonr([1, 2, 3, 4], [2, 1, 2.5, 1.5]).statistic)
    assert [w for w in weak.warnings if w.startswith("m(theta) at ask time correlates")]
    negative = model_diagnostics(preset(), episodes, [(1.0, 3.0), (2.0, 2.0), (3.0, 1.0)], [])
    assert any("correlates negatively" in w and "r = -1.00 over 3 trials" in w for w in negative.warnings)
    # Pendulum's symptom (issue 8): positive model returns for a task whose returns are never positive.
    far = [(36912.0, -1500.0), (30000.0, -900.0), (41000.0, -1200.0), (35000.0, -300.0)]
    (warning,) = [w for w in model_diagnostics(preset(), episodes, far, []).warnings if "far outside" in w]
    assert "median 3.596e+04" in warning and "from -1500 to -300" in warning


def pendulum_runs(n: int, seed: int):
    """``n`` Pendulum-v1 episodes (docs/specs/pendulum-v1.json, deterministic policy) of random thetas, with
    the thetas."""
    import json

    from mboa.client.gym import PENDULUM_ANGLE_ID, make_gym_env
    from tests.conftest import ROOT

    spec = StudySpec.model_validate(json.loads((ROOT / "docs" / "specs" / "pendulum-v1.json").read_text()))
    env, policy, rng = make_gym_env(PENDULUM_ANGLE_ID, spec), Policy(spec.policy), np.random.default_rng(seed)
    episodes, thetas = [], []
    for _ in range(n):
        theta = rng.uniform(-1.0, 1.0, spec.n_params)
        _, trajectory = run_episode(env, policy, theta, rng, spec.model.horizon)
        episodes.append(episode_from(trajectory))
        thetas.append(theta)
    return spec, episodes, thetas


def test_held_out_returns_are_the_episodes_returns_where_the_model_is_exact_and_need_no_warning() -> None:
    # Pendulum's model is exact in its features (eq. 18): the model fitted without an episode predicts its
    # return from its first state; m at ask time, an average over first states, need not rank single
    # episodes, and with held-out returns this good a weak m-correlation is no warning.
    spec, episodes, thetas = pendulum_runs(6, seed=11)
    predicted, realized = held_out_returns(spec, episodes, thetas)
    np.testing.assert_allclose(realized, [float(np.sum(e.rewards)) for e in episodes], rtol=1e-12)
    # Up to what a swing's sensitivity makes of the angle's one-step error of about 1e-3 over 200 steps.
    np.testing.assert_allclose(predicted, realized, rtol=0.25, atol=2.0)
    weak_at_ask = [(float(np.mean(realized)), value) for value in realized[::-1]]  # no ranking at all
    diagnostics = model_diagnostics(spec, episodes, weak_at_ask, [], thetas)
    assert diagnostics.held_out_return_correlation == pytest.approx(
        pearsonr(predicted, realized).statistic, rel=1e-9
    )
    assert diagnostics.held_out_return_correlation > 0.95 and diagnostics.n_held_out_returns == 6
    assert not [w for w in diagnostics.warnings if "correlat" in w], diagnostics.warnings
    without = model_diagnostics(spec, episodes, [(1.0, 2.0), (2.0, 1.0), (3.0, 2.5), (4.0, 1.5)], [])
    assert without.held_out_return_correlation is None
    assert [w for w in without.warnings if w.startswith("m(theta) at ask time correlates")]


def test_returns_a_wrong_model_cannot_predict_are_a_warning() -> None:
    # Without sin(theta) the model has no gravity: on the same episodes where the exact features predict
    # every return, it predicts none of them, and the diagnostics say so.
    spec, episodes, thetas = pendulum_runs(8, seed=12)
    exact = model_diagnostics(spec, episodes, [], [], thetas)
    assert exact.held_out_return_correlation > 0.95 and exact.warnings == []
    no_gravity = spec.model_copy(
        update={"model": spec.model.model_copy(update={"transition_features": ("a[0]",)})}
    )
    diagnostics = model_diagnostics(no_gravity, episodes, [], [], thetas)
    assert diagnostics.held_out_return_correlation < 0.5
    (warning,) = [w for w in diagnostics.warnings if "predicts that episode's return" in w]
    assert f"correlation of {diagnostics.held_out_return_correlation:.2f} over 8 episodes" in warning


def test_a_study_without_a_model_or_with_one_episode_reports_none() -> None:
    boa = StudySpec.model_validate({**preset().model_dump(), "algorithm": "boa", "model": None})
    episodes = cartpole_episodes(1)
    diagnostics = model_diagnostics(boa, episodes, [(None, 1.0)], [None, None])
    assert diagnostics.state_rmse is None and diagnostics.reward_rmse is None and diagnostics.folds is None
    assert diagnostics.model_return_correlation is None and diagnostics.beta_recent == []
    assert diagnostics.warnings == ["the study has no model section: there is no learned model to diagnose"]
    one = model_diagnostics(preset(), episodes, [], [])
    assert one.n_episodes == 1 and one.n_transitions == len(episodes[0].rewards) and one.state_rmse is None
    assert one.warnings == []


# -- the worker's warning -----------------------------------------------------------------------------------------
def test_beta_watch_warns_once_per_stretch_of_five_low_betas() -> None:
    watch = BetaWatch("pend")
    said = [watch.observe(b) for b in [0.0, 0.05, None, 0.0, 0.09]]
    assert said == [None] * 5
    message = watch.observe(0.0)
    assert message.startswith(
        "beta has stayed below 0.1 for 5 asks in a row on study pend (0, 0.05, 0, 0.09, 0)"
    )
    assert "the model is not being used" in message and "GET /v1/studies/pend/diagnostics" in message
    assert [watch.observe(b) for b in [0.0] * 20] == [None] * 20  # the same stretch: said once
    assert watch.observe(0.1) is None  # the stretch ends (0.1 is not below 0.1)
    assert [watch.observe(0.01) for _ in range(4)] == [None] * 4
    assert watch.observe(0.01) is not None  # a new stretch is reported again
    assert all(BetaWatch("boa").observe(None) is None for _ in range(10))


class FakeStudy:
    """Just enough of a client Study for run_worker: asks that carry the given betas."""

    def __init__(self, betas):
        self.spec = preset(name="pend")
        self.name = self.spec.name
        self.client = SimpleNamespace(endpoint="fake://")
        self.betas = list(betas)
        self.asked = 0

    def ask(self, **_):
        beta = self.betas[self.asked]
        self.asked += 1
        return Trial(
            id=self.asked, study=self.name, theta=[0.0] * 4, state="running", created_at=0.0, beta=beta
        )

    def tell(self, trial, ret, trajectory, **_):
        return trial.model_copy(update={"state": "complete", "return_": ret})

    def heartbeat(self, trial):
        return trial

    def fail(self, trial, reason=""):
        raise AssertionError(reason)


def test_run_worker_logs_the_low_beta_warning_once(caplog) -> None:
    study = FakeStudy([None, 0.02, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    with caplog.at_level(logging.WARNING, logger="mboa.worker"):
        run_worker(study, CartPoleEnv(horizon=5), episodes=8, lease_seconds=60.0)
    warnings = [r.getMessage() for r in caplog.records if "beta has stayed below" in r.getMessage()]
    assert len(warnings) == 1 and "GET /v1/studies/pend/diagnostics" in warnings[0]
