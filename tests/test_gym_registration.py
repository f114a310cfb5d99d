"""The four tasks as registered Gymnasium environments (sims/registration.py): ``gymnasium.make`` gives each
task's Env with the spaces its study preset expects, the preset's horizon as ``max_episode_steps``, the same
episodes as the Env made directly, and Gymnasium's own environment checker passes, render check included
(the registered spec lets it run)."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from mboa.client.gym import GymAdapter
from mboa.client.policies import Policy
from mboa.client.worker import run_episode
from mboa.sims import GYM_IDS, get_task, tasks
from mboa.sims.registration import register_envs

# Cart-pole's action is a force in newtons and its velocities are unbounded, as in Gymnasium's CartPole
# (sims/cartpole.py says why); the checker warns about both and nothing else.
EXPECTED_WARNINGS = {"cartpole": ("infinity", "symmetric and normalized")}


def test_every_task_has_an_id_in_the_mboa_namespace():
    assert sorted(GYM_IDS) == tasks()
    assert sorted(GYM_IDS.values()) == [
        "mboa/Acrobot-v0",
        "mboa/Arm3Link-v0",
        "mboa/CartPole-v0",
        "mboa/MountainCar-v0",
    ]
    assert all(env_id in gymnasium.registry for env_id in GYM_IDS.values())
    registered = {env_id: gymnasium.spec(env_id) for env_id in GYM_IDS.values()}
    assert register_envs() == list(GYM_IDS.values())  # registering again changes nothing
    assert {env_id: gymnasium.spec(env_id) for env_id in GYM_IDS.values()} == registered


@pytest.mark.parametrize("task", tasks())
def test_make_gives_the_task_env_with_the_presets_spaces_and_horizon(task):
    known = get_task(task)
    spec = known.preset()
    env = gymnasium.make(GYM_IDS[task])
    assert env.spec.id == GYM_IDS[task]
    assert type(env.unwrapped) is known.make_env
    assert env.spec.max_episode_steps == spec.model.horizon
    assert env.observation_space.shape == (spec.policy.observation_size,)
    assert env.action_space.shape == (spec.policy.action_size,)
    assert env.observation_space == known.make_env().observation_space
    assert env.action_space == known.make_env().action_space
    # The preset's policy acts inside the action Box (the adapter refuses it otherwise).
    GymAdapter(env, spec)

    observation, _ = env.reset(seed=5)
    assert env.observation_space.contains(observation)
    action = Policy(spec.policy).act(np.zeros(spec.n_params), observation, np.zeros(spec.policy.action_size))
    observation, reward, terminated, truncated, _ = env.step(action)
    assert env.observation_space.contains(observation) and np.isfinite(reward)
    assert not truncated


@pytest.mark.parametrize("task", tasks())
def test_an_episode_of_the_made_env_is_the_episode_of_the_env_itself(task):
    known = get_task(task)
    spec = known.preset()
    policy = Policy(spec.policy)
    theta = np.random.default_rng(11).uniform(-1, 1, spec.n_params)
    made = run_episode(
        GymAdapter(gymnasium.make(GYM_IDS[task]), spec), policy, theta, np.random.default_rng(3)
    )
    direct = run_episode(known.make_env(), policy, theta, np.random.default_rng(3))
    assert made[0] == direct[0]
    assert made[1] == direct[1]
    ret, trajectory = made
    steps = len(trajectory.rewards)
    assert 1 <= steps <= spec.model.horizon
    if not trajectory.terminated:
        assert steps == spec.model.horizon  # the TimeLimit and the Env's own horizon end it on one step


@pytest.mark.parametrize("task", tasks())
def test_gymnasiums_environment_checker_passes(task):
    env = gymnasium.make(GYM_IDS[task])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # the registered spec: the render and close checks run too
    expected = EXPECTED_WARNINGS.get(task, ())
    unexpected = [str(w.message) for w in caught if not any(text in str(w.message) for text in expected)]
    assert not unexpected, f"check_env warned: {unexpected}"


def test_a_fresh_interpreter_makes_an_id_naming_its_module(tmp_path):
    """Gymnasium 1.x loads no plugins: ``module:id`` imports mboa.sims, which registers the ids."""
    code = (
        "import gymnasium\n"
        "env = gymnasium.make('mboa.sims:mboa/CartPole-v0')\n"
        "observation, _ = env.reset(seed=0)\n"
        "print(env.spec.id, env.spec.max_episode_steps, observation.shape)\n"
        "import mboa.sims\n"
        "print(gymnasium.make('mboa/Acrobot-v0').spec.max_episode_steps)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split("\n")[:2] == ["mboa/CartPole-v0 1000 (4,)", "500"]
