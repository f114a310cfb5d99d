"""Pendulum-v1 observing its angle (docs/specs/pendulum-v1.json) and the multi-dimensional action example
(docs/specs/arm-3-joints.json): the specs, the angle observation, the learned model against Pendulum's own
equations, MBOA's beta on real episodes, and a few episodes of each spec through the adapter and the worker."""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium
import numpy as np
import pytest
from gymnasium.envs.classic_control.pendulum import angle_normalize

from mboa.client.gym import PENDULUM_ANGLE_ID, GymAdapter, make_gym_env, pendulum_angle_observation
from mboa.client.http import Client
from mboa.client.policies import Policy
from mboa.client.schema import StudySpec, compile_model_features
from mboa.client.worker import run_episode
from mboa.service.optimizer import Optimizer
from mboa.service.optimizer.models import EpisodeData, StateSpace, learn_model
from mboa.sims.arm import ArmEnv
from tests.conftest import ROOT

SPECS = ROOT / "docs" / "specs"
EXAMPLES = ["pendulum-v1.json", "arm-3-joints.json"]


def load_spec(file: str, **changes) -> StudySpec:
    return StudySpec.model_validate({**json.loads((SPECS / file).read_text()), **changes})


def true_step(theta: np.ndarray, theta_dot: np.ndarray, u: np.ndarray):
    """Pendulum-v1's equations (g 10, m 1, l 1, dt 0.05), in numpy: (theta', theta_dot', reward)."""
    u = np.clip(u, -2.0, 2.0)
    reward = -(angle_normalize(theta) ** 2 + 0.1 * theta_dot**2 + 0.001 * u**2)
    theta_dot_next = np.clip(theta_dot + (3 * 10.0 / 2 * np.sin(theta) + 3.0 * u) * 0.05, -8.0, 8.0)
    return angle_normalize(theta + theta_dot_next * 0.05), theta_dot_next, reward


@pytest.mark.parametrize("file", EXAMPLES)
def test_the_example_specs_validate_and_are_the_files_the_guide_shows(file):
    spec = load_spec(file)
    assert spec.algorithm == "mboa" and spec.model is not None
    guide = (ROOT / "docs" / "gymnasium.md").read_text()
    assert f"docs/specs/{file}" in guide
    start = guide.index("```json", guide.index(f"docs/specs/{file}")) + len("```json")
    assert json.loads(guide[start : guide.index("```", start)]) == json.loads((SPECS / file).read_text())


def test_the_pendulum_spec_declares_the_angle_and_the_limits():
    spec = load_spec("pendulum-v1.json")
    assert [(p.dimension, p.period, p.range_low) for p in spec.model.periodic] == [(0, 2 * np.pi, -np.pi)]
    assert [(b.dimension, b.low, b.high) for b in spec.model.bounds] == [(1, -8.0, 8.0)]
    assert (spec.policy.action_low, spec.policy.action_high) == ((-2.0,), (2.0,))
    assert spec.policy.action_size == 1 and spec.model.horizon == 200


def test_the_angle_observation_is_exactly_gymnasiums_angle_and_changes_nothing_else():
    spec = load_spec("pendulum-v1.json")
    plain = gymnasium.make("Pendulum-v1")
    angle = pendulum_angle_observation(gymnasium.make("Pendulum-v1"))
    observation, _ = angle.reset(seed=3)
    raw, _ = plain.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(200):
        theta, theta_dot = angle.unwrapped.state
        assert observation.dtype == np.float64 and observation.shape == (2,)
        assert observation[0] == angle_normalize(theta) and observation[1] == theta_dot
        assert -np.pi <= observation[0] < np.pi and abs(observation[1]) <= 8.0
        # The same as the plain environment's (cos, sin), to float32.
        np.testing.assert_allclose(np.cos(observation[0]), raw[0], atol=1e-6)
        np.testing.assert_allclose(np.sin(observation[0]), raw[1], atol=1e-6)
        np.testing.assert_allclose(observation[1], raw[2], atol=1e-5)
        u = rng.uniform(-2, 2, size=1).astype(np.float32)
        observation, reward, terminated, truncated, _ = angle.step(u)
        raw, raw_reward, raw_terminated, raw_truncated, _ = plain.step(u)
        assert (reward, terminated, truncated) == (raw_reward, raw_terminated, raw_truncated)
    assert truncated and not terminated  # Pendulum's TimeLimit of 200 steps, kept
    adapter = make_gym_env(PENDULUM_ANGLE_ID, spec)
    assert isinstance(adapter, GymAdapter)
    assert adapter.reset(seed=3)[0][0] == angle.reset(seed=3)[0][0]


def pendulum_episodes(spec: StudySpec, thetas: np.ndarray, seed: int) -> list[EpisodeData]:
    env, policy, rng = make_gym_env(PENDULUM_ANGLE_ID, spec), Policy(spec.policy), np.random.default_rng(seed)
    episodes = []
    for theta in thetas:
        _, trajectory = run_episode(env, policy, theta, rng, spec.model.horizon)
        states, actions, rewards = trajectory.arrays()
        episodes.append(EpisodeData(states, actions, rewards, trajectory.terminated))
    return episodes


def fitted_model(spec: StudySpec, episodes: list[EpisodeData]):
    transition, reward, _ = compile_model_features(spec)
    space = StateSpace.from_model_spec(spec.model, 2)
    return learn_model(episodes, transition, reward, horizon=200, state_space=space), space


def reaches_the_speed_limit(episode: EpisodeData) -> bool:
    return bool(np.any(np.abs(episode.states[:, 1]) >= 8.0))


def test_the_learned_model_is_pendulums_equations_on_real_transitions():
    spec = load_spec("pendulum-v1.json")
    thetas = np.random.default_rng(1).uniform(-1, 1, (8, spec.n_params))
    episodes = pendulum_episodes(spec, thetas, seed=2)
    # Episodes that never reach the speed limit (the test below fits those that do).
    free = [e for e in episodes if not reaches_the_speed_limit(e)]
    assert len(free) >= 3
    model, space = fitted_model(spec, free)
    s = np.concatenate([e.states[:-1] for e in episodes])
    a = np.concatenate([e.actions for e in episodes])
    r = np.concatenate([e.rewards for e in episodes])
    theta_next, theta_dot_next, true_reward = true_step(s[:, 0], s[:, 1], a[:, 0])
    np.testing.assert_allclose(true_reward, r, atol=1e-4)  # the numpy equations are Pendulum's
    s_next = np.concatenate([e.states[1:] for e in episodes])
    np.testing.assert_allclose(s_next[:, 1], theta_dot_next, atol=1e-9)
    np.testing.assert_allclose(angle_normalize(s_next[:, 0] - theta_next), 0.0, atol=1e-9)
    # The weights are Pendulum's: dtheta = 0.05 theta_dot + 0.0375 sin(theta) + 0.0075 u (theta_dot' dt), and
    # dtheta_dot = 0.75 sin(theta) + 0.15 u, fitted across the wrap of the angle.
    np.testing.assert_allclose(
        model.transition_weights, [[0.05, 0.0375, 0.0075], [0.0, 0.75, 0.15]], atol=1e-5
    )
    np.testing.assert_allclose(model.reward_weights, [-1.0, -0.1, -0.001], atol=1e-6)
    # One step on every real transition, those at the speed limit included (the rollout clips there as
    # Pendulum does): the predicted next state is Pendulum's, but for the angle on a step the limit clips, which
    # the model moves by the unclipped speed (at most the speed's overshoot 0.75 + 0.15 * 2, times dt, off).
    predicted = space.project(model.next_state(s, a))
    assert np.all(np.abs(predicted[:, 1]) <= 8.0) and np.all(np.abs(predicted[:, 0]) <= np.pi)
    np.testing.assert_allclose(predicted[:, 1], theta_dot_next, atol=1e-4)
    clipped = np.abs(s[:, 1] + 0.75 * np.sin(s[:, 0]) + 0.15 * a[:, 0]) > 8.0
    angle_error = np.abs(angle_normalize(predicted[:, 0] - theta_next))
    assert (
        angle_error[~clipped].max() < 1e-5 and angle_error[clipped].max() <= (0.75 + 0.15 * 2) * 0.05 + 1e-6
    )
    np.testing.assert_allclose(model.reward(s, a, predicted), true_reward, atol=1e-4)


def test_steps_at_the_speed_limit_do_not_bias_the_fit():
    """Steps the environment clipped at the speed limit are left out of eq. 18's fit (learn_model): with
    them, the sin(theta) weight of the speed's change came out 0.507 and a's 0.105 (truth 0.75, 0.15)."""
    spec = load_spec("pendulum-v1.json")
    thetas = np.random.default_rng(1).uniform(-1, 1, (8, spec.n_params))
    episodes = pendulum_episodes(spec, thetas, seed=2)
    assert any(reaches_the_speed_limit(e) for e in episodes)
    model, _ = fitted_model(spec, episodes)
    np.testing.assert_allclose(
        model.transition_weights, [[0.05, 0.0375, 0.0075], [0.0, 0.75, 0.15]], atol=1e-3
    )


def test_mboa_uses_its_model_on_real_pendulum_episodes():
    spec = load_spec("pendulum-v1.json", name="pendulum-beta", seed=200)  # not a benchmark seed
    optimizer, policy = Optimizer(spec), Policy(spec.policy)
    env, rng = make_gym_env(PENDULUM_ANGLE_ID, spec), np.random.default_rng([200, 7])
    betas = []
    for _ in range(5):
        suggestion = optimizer.ask()
        ret, trajectory = run_episode(env, policy, suggestion.theta, rng, spec.model.horizon)
        optimizer.tell(suggestion.key, ret, trajectory)
        betas.append(suggestion.info.beta)
    assert betas[0] is None  # the initial random theta
    assert all(b > 0 for b in betas[3:]), betas  # the asks after three episodes and more: the model counts


def test_the_multi_dimensional_action_spec_runs_episodes_on_the_arm():
    spec = load_spec("arm-3-joints.json")
    assert spec.policy.action_size == 3 and spec.n_params == 6
    adapter = GymAdapter(ArmEnv(), spec)
    optimizer, policy, rng = Optimizer(spec), Policy(spec.policy), np.random.default_rng(0)
    for _ in range(3):
        suggestion = optimizer.ask()
        ret, trajectory = run_episode(adapter, policy, suggestion.theta, rng, spec.model.horizon)
        optimizer.tell(suggestion.key, ret, trajectory)
        actions = np.asarray(trajectory.actions)
        assert actions.shape == (spec.model.horizon, 3) and set(np.ravel(actions)) <= {-1.0, 1.0}
        assert np.sum(trajectory.rewards) == pytest.approx(ret)
    assert suggestion.info.beta is not None


def test_the_worker_command_runs_the_pendulum_spec(server):
    result = subprocess.run(
        [sys.executable, "-m", "mboa", "worker", "--gym", PENDULUM_ANGLE_ID]
        + ["--spec", str(SPECS / "pendulum-v1.json"), "--study", "pendulum", "--http", server.url]
        + ["--episodes", "2", "--worker-id", "pendulum-test"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    with Client(server.url) as client:
        study = client.get_study("pendulum")
        trials = study.trials()
        assert [t.state for t in trials] == ["complete"] * 2
        for trial in trials:
            trajectory = study.trajectory(trial)
            states = np.asarray(trajectory.states)
            assert states.shape == (201, 2) and not trajectory.terminated
            assert np.all(states[:, 0] >= -np.pi) and np.all(states[:, 0] < np.pi)
            assert np.sum(trajectory.rewards) == pytest.approx(trial.return_)
