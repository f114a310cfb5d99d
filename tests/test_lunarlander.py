"""LunarLanderContinuous-v3, the 2-D action example (docs/specs/lunarlander-continuous-v3.json): the spec
validates and is the one docs/gymnasium.md shows, its action bounds pass the adapter's check against the real
environment's Box, and three MBOA episodes run through the in-process Optimizer on the real environment and
store the 2-D actions the environment applied. Needs the `examples` extra (box2d, pygame)."""

from __future__ import annotations

import json

import Box2D  # noqa: F401  (the examples extra, in the test extra: if missing, this fails loudly)
import gymnasium
import numpy as np
import pytest

from mboa.client.gym import GymAdapter, SpecMismatch, make_gym_env
from mboa.client.policies import Policy
from mboa.client.schema import StudySpec
from mboa.client.worker import run_episode
from mboa.service.optimizer import Optimizer
from tests.conftest import ROOT

ENV_ID = "LunarLanderContinuous-v3"
FILE = "lunarlander-continuous-v3.json"
SPEC_PATH = ROOT / "docs" / "specs" / FILE


def load_spec(**changes) -> StudySpec:
    return StudySpec.model_validate({**json.loads(SPEC_PATH.read_text()), **changes})


def test_the_spec_validates_and_is_the_file_the_guide_shows():
    spec = load_spec()
    assert spec.algorithm == "mboa" and spec.model is not None
    assert spec.model.horizon <= 1000
    guide = (ROOT / "docs" / "gymnasium.md").read_text()
    assert f"docs/specs/{FILE}" in guide and "pip install 'mboa[examples]'" in guide
    start = guide.index("```json", guide.index(f"docs/specs/{FILE}")) + len("```json")
    assert json.loads(guide[start : guide.index("```", start)]) == json.loads(SPEC_PATH.read_text())


def test_a_two_dimensional_action_has_one_parameter_block_per_action_dimension():
    spec = load_spec()
    assert spec.policy.action_size == 2
    assert spec.n_params == 2 * len(spec.policy.features)
    # Each block drives its own action dimension: theta's first block moves a[0] only, the second a[1] only.
    policy, s = Policy(spec.policy), np.zeros((1, 8))
    n = len(spec.policy.features)
    first, second = np.zeros(spec.n_params), np.zeros(spec.n_params)
    first[0], second[n] = 0.01, -0.02  # the constant feature "1" of each block
    np.testing.assert_allclose(policy.activation(first[None], s), [[0.2, 0.0]])
    np.testing.assert_allclose(policy.activation(second[None], s), [[0.0, -0.4]])


def test_the_action_bounds_are_the_environments_box_and_pass_the_adapters_check():
    spec = load_spec()
    env = gymnasium.make(ENV_ID)
    space = env.action_space
    assert isinstance(space, gymnasium.spaces.Box) and space.shape == (2,)
    np.testing.assert_array_equal(spec.policy.action_low, space.low)
    np.testing.assert_array_equal(spec.policy.action_high, space.high)
    assert env.observation_space.shape == (spec.policy.observation_size,)
    GymAdapter(env, spec)  # no SpecMismatch
    wider = load_spec().policy.model_copy(update={"action_high": (1.0, 1.5)})
    with pytest.raises(SpecMismatch, match=r"action_high\[1\] = 1.5"):
        GymAdapter(env, load_spec().model_copy(update={"policy": wider}))


def test_three_mboa_episodes_on_the_real_environment_store_the_applied_2d_actions():
    spec = load_spec(name="lander-test", seed=3)
    adapter = make_gym_env(ENV_ID, spec)
    optimizer, policy, rng = Optimizer(spec), Policy(spec.policy), np.random.default_rng(3)
    applied = []
    env_step = adapter.env.step

    def recording_step(action):  # what the Gymnasium environment itself received, step by step
        assert isinstance(action, np.ndarray) and action.dtype == np.float32 and action.shape == (2,)
        applied.append(action.astype(float))
        return env_step(action)

    adapter.env.step = recording_step
    for _ in range(3):
        applied.clear()
        suggestion = optimizer.ask()
        ret, trajectory = run_episode(adapter, policy, suggestion.theta, rng, spec.model.horizon)
        optimizer.tell(suggestion.key, ret, trajectory)
        states, actions, rewards = trajectory.arrays()
        assert actions.shape == (len(rewards), 2) and states.shape == (len(rewards) + 1, 8)
        assert 1 <= len(rewards) <= spec.model.horizon
        np.testing.assert_array_equal(actions, np.asarray(applied))
        assert np.all(actions >= -1.0) and np.all(actions <= 1.0)
        assert np.sum(rewards) == pytest.approx(ret)
    assert suggestion.info.beta is not None  # the third ask fitted the model on the first two episodes
