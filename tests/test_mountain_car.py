"""Tests of sims/mountain_car.py: the dynamics against Gymnasium's, the batch against the Env, the paper's
reward, termination and horizon rules, the preset (a good policy inside [-1, 1]^8, a model that fits the
hill), and a short MBOA study end to end."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium.envs.classic_control.mountain_car import MountainCarEnv as GymnasiumMountainCarEnv
from gymnasium.utils.env_checker import check_env

from mboa.bench.demo import run_in_process
from mboa.client.policies import Policy
from mboa.client.schema import compile_model_features
from mboa.client.worker import run_episode
from mboa.service.optimizer.models import EpisodeData, learn_model
from mboa.sims import get_task, mountain_car
from mboa.sims.mountain_car import (
    GOAL_POSITION,
    GOAL_REWARD,
    HORIZON,
    MAX_SPEED,
    MIN_POSITION,
    STEP_REWARD,
    MountainCarBatch,
    MountainCarEnv,
    dynamics,
    initial_states,
    preset,
    reached_goal,
)
from tests.conftest import run_studies

# A policy found by hand (random search, then rounded) inside [-1, 1]^8, in the preset's features
# (1, x, v, x v, x^2, v^2, |x|, |v|) of the scaled state: push with the velocity, more firmly on the left.
# It reaches the apex in 500 of 500 episodes, in 84-198 steps (mean return -13).
GOOD_THETA = np.array([0.0, 0.5, 1.0, -1.0, 0.5, 0.0, 0.5, -0.5])
PUSH_WITH_VELOCITY = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """States over the whole track and speed range, with a share near the left wall moving left (to hit it)
    and a share at high speed in the valley (to hit the speed clip)."""
    anywhere = rng.uniform([MIN_POSITION, -MAX_SPEED], [0.6, MAX_SPEED], size=(n, 2))
    at_wall = np.column_stack([rng.uniform(-1.2, -1.13, n // 4), rng.uniform(-0.07, 0.0, n // 4)])
    fast = np.column_stack([rng.uniform(-0.7, -0.3, n // 4), rng.choice([-1, 1], n // 4) * 0.0695])
    return np.vstack([anywhere, at_wall, fast])


def velocity_following_actions(states: np.ndarray) -> np.ndarray:
    """The deterministic 'push in the direction of the velocity' (0 counts as right)."""
    return np.where(states[:, 1] >= 0, 1.0, -1.0)


# --- Dynamics ------------------------------------------------------------------------------------------


def test_one_step_equals_gymnasium_step_including_left_wall_and_speed_clip():
    rng = np.random.default_rng(1)
    states = random_states(rng, 800)
    actions = rng.choice([-1.0, 1.0], size=len(states))
    ours = dynamics(states, actions)
    gym_env = GymnasiumMountainCarEnv()
    gym_env.reset(seed=0)
    for state, action, our_next in zip(states, actions, ours, strict=True):
        gym_env.unwrapped.state = state.copy()
        gym_env.step(0 if action < 0 else 2)  # Gymnasium's actions 0 and 2 are the accelerations -1 and +1
        np.testing.assert_allclose(
            our_next,
            np.asarray(gym_env.unwrapped.state, dtype=float),
            rtol=0,
            atol=1e-9,
            err_msg=f"state {state}, acceleration {action}",
        )
    hit_wall = (ours[:, 0] == MIN_POSITION) & (ours[:, 1] == 0.0)
    clipped = np.abs(ours[:, 1]) == MAX_SPEED
    assert hit_wall.sum() >= 50, f"only {hit_wall.sum()} steps hit the left wall"
    assert clipped.sum() >= 50, f"only {clipped.sum()} steps were clipped at the maximum speed"


def test_dynamics_maps_actions_by_sign_and_accepts_a_column():
    states = random_states(np.random.default_rng(2), 8)
    n = len(states)
    push_right, push_left = dynamics(states, np.ones(n)), dynamics(states, -np.ones(n))
    assert not np.array_equal(push_right, push_left)
    np.testing.assert_array_equal(dynamics(states, np.full(n, 0.3)), push_right)
    np.testing.assert_array_equal(dynamics(states, np.zeros(n)), push_right)  # 0 counts as +1
    np.testing.assert_array_equal(dynamics(states, np.full(n, -1e-9)), push_left)
    np.testing.assert_array_equal(dynamics(states, np.ones((n, 1))), push_right)


def test_dynamics_rejects_misshaped_or_nonfinite_input():
    with pytest.raises(ValueError, match="shape"):
        dynamics(np.zeros(2), np.zeros(1))
    with pytest.raises(ValueError, match="actions"):
        dynamics(np.zeros((3, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        dynamics(np.zeros((1, 2)), np.array([np.nan]))


def test_full_throttle_cannot_drive_straight_up_the_hill():
    # The paper: "It is important that the accelerations are not sufficient to simply force the car up".
    starts = np.column_stack([np.linspace(-0.6, -0.4, 41), np.zeros(41)])
    sim = MountainCarBatch(len(starts))
    sim.reset(states=starts)
    highest = starts[:, 0].copy()
    for _ in range(HORIZON):
        states, rewards, terminated, truncated = sim.step(np.ones(len(starts)))
        highest = np.maximum(highest, states[:, 0])
    assert not terminated.any() and truncated.all()
    assert highest.max() < 0.0, f"pushing right alone climbed to x = {highest.max():.3f}"


# --- Batch and Env ------------------------------------------------------------------------------------


def test_batch_step_equals_single_env_steps():
    rng = np.random.default_rng(3)
    n, horizon, steps = 8, 150, 170  # past the horizon, so truncation and frozen episodes are compared too
    starts = initial_states(rng, n)
    batch = MountainCarBatch(n, horizon=horizon)
    batch.reset(states=starts)
    envs = [MountainCarEnv(horizon=horizon) for _ in range(n)]
    for env, start in zip(envs, starts, strict=True):
        env.reset(options={"state": start})
    for t in range(steps):
        # Half the episodes swing up (and reach the apex), half push at random (and are truncated); a few
        # actions are not +-1, to compare the mapping by sign too.
        actions = velocity_following_actions(batch.states)
        actions[n // 2 :] = rng.uniform(-1.0, 1.0, n - n // 2)
        states, rewards, terminated, truncated = batch.step(actions)
        for i, env in enumerate(envs):
            obs, reward, term, trunc, info = env.step(actions[i : i + 1])
            np.testing.assert_allclose(obs, states[i], rtol=0, atol=1e-12, err_msg=f"step {t}, episode {i}")
            assert reward == pytest.approx(rewards[i], abs=1e-12), f"reward, step {t}, episode {i}"
            assert (term, trunc) == (terminated[i], truncated[i]), f"flags, step {t}, episode {i}"
            assert info == {}
    assert batch.ended.all(), "every episode has ended after more steps than the horizon"
    assert terminated[: n // 2].all() and truncated[n // 2 :].all(), "the comparison covered both endings"


def test_batch_reset_with_seeded_rng_reproduces():
    first = MountainCarBatch(16).reset(np.random.default_rng(7))
    again = MountainCarBatch(16).reset(np.random.default_rng(7))
    other = MountainCarBatch(16).reset(np.random.default_rng(8))
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    assert first.shape == (16, 2)
    assert np.all((first[:, 0] >= -0.6) & (first[:, 0] <= -0.4)) and np.all(first[:, 1] == 0.0)
    np.testing.assert_array_equal(initial_states(np.random.default_rng(7), 16), first)


def test_env_reset_with_seed_starts_where_gymnasium_starts():
    for seed in (0, 1, 123):
        ours, _ = MountainCarEnv().reset(seed=seed)
        gym_env = GymnasiumMountainCarEnv()
        gym_env.reset(seed=seed)
        np.testing.assert_array_equal(ours, gym_env.unwrapped.state)


def test_env_passes_gymnasium_check_env():
    # The render check is skipped: the Env has no render modes and no registered spec.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(MountainCarEnv(), skip_render_check=True)
    assert not caught, f"check_env warned: {[str(w.message) for w in caught]}"


def test_task_registry_makes_this_env_and_preset():
    task = get_task("mountain_car")
    assert isinstance(task.make_env(), MountainCarEnv)
    assert task.preset is preset


def test_reset_and_step_misuse_raise_with_a_message():
    with pytest.raises(RuntimeError, match="reset"):
        MountainCarBatch(2).step(np.ones(2))
    with pytest.raises(ValueError, match="rng"):
        MountainCarBatch(2).reset()
    with pytest.raises(TypeError, match="Generator"):
        MountainCarBatch(2).reset(0)
    with pytest.raises(ValueError, match="one start state per episode"):
        MountainCarBatch(2).reset(states=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="one acceleration"):
        env = MountainCarEnv()
        env.reset(seed=0)
        env.step(np.ones(2))
    with pytest.raises(ValueError, match="option"):
        MountainCarEnv().reset(options={"low": -0.5})
    with pytest.raises(ValueError, match="render"):
        MountainCarEnv(render_mode="human")


# --- Reward, termination, horizon ---------------------------------------------------------------------


def test_reached_goal_is_at_or_past_the_apex():
    states = np.array([[GOAL_POSITION, 0.0], [np.nextafter(GOAL_POSITION, 0), 0.07], [0.6, -0.01]])
    assert reached_goal(states).tolist() == [True, False, True]


def test_reaching_the_apex_terminates_with_reward_99_and_the_episode_stays_ended():
    sim = MountainCarBatch(2)
    sim.reset(states=np.array([[0.49, 0.02], [0.40, 0.02]]))  # x' = 0.49 + v' > 0.5; x' = 0.42 < 0.5
    states, rewards, terminated, truncated = sim.step(np.ones(2))
    assert terminated.tolist() == [True, False] and truncated.tolist() == [False, False]
    assert rewards.tolist() == [STEP_REWARD + GOAL_REWARD, STEP_REWARD] == [99.0, -1.0]
    assert states[0, 0] >= GOAL_POSITION
    frozen = states[0].copy()
    for _ in range(3):
        states, rewards, terminated, truncated = sim.step(-np.ones(2))
        np.testing.assert_array_equal(states[0], frozen, err_msg="the state of an ended episode is frozen")
        assert rewards[0] == 0.0 and terminated[0] and not truncated[0]
        assert rewards[1] == -1.0


def test_episode_that_never_reaches_the_apex_is_truncated_at_the_horizon_with_return_minus_400():
    env = MountainCarEnv()
    env.reset(options={"state": (-np.pi / 6, 0.0)})  # the paper's fixed start, the valley floor
    total = 0.0
    for t in range(1, HORIZON + 1):
        _, reward, terminated, truncated, _ = env.step(np.ones(1))  # full throttle right: not enough
        total += reward
        assert not terminated, f"terminated at step {t}"
        assert truncated == (t == HORIZON), f"truncated is {truncated} at step {t}"
        assert reward == STEP_REWARD
    assert total == -HORIZON == -400.0
    _, reward, terminated, truncated, _ = env.step(np.ones(1))
    assert (reward, terminated, truncated) == (0.0, False, True), "after the horizon the episode stays ended"


def test_reaching_the_apex_on_the_horizon_step_is_termination_not_truncation():
    sim = MountainCarBatch(2, horizon=1)
    sim.reset(states=np.array([[0.49, 0.02], [-0.5, 0.0]]))
    _, rewards, terminated, truncated = sim.step(np.ones(2))
    assert terminated.tolist() == [True, False] and truncated.tolist() == [False, True]
    assert rewards.tolist() == [99.0, -1.0]


def test_successful_episode_returns_100_minus_its_length():
    env = MountainCarEnv()
    state, _ = env.reset(seed=4)
    total, steps, terminated = 0.0, 0, False
    while not terminated:
        state, reward, terminated, truncated, _ = env.step(velocity_following_actions(state[None])[:1])
        total, steps = total + reward, steps + 1
        assert not truncated
    assert total == 100.0 - steps
    assert 100 <= steps <= 130, f"pushing with the velocity took {steps} steps"


# --- The preset -----------------------------------------------------------------------------------------


def test_preset_is_a_valid_logistic_study_with_eight_parameters():
    for algorithm in ("mboa", "boa"):
        spec = preset(algorithm=algorithm, seed=3)
        assert spec.algorithm == algorithm and spec.seed == 3
        assert spec.n_params == 8
        assert spec.policy.family == "logistic"
        assert [tuple(values) for values in spec.policy.action_values] == [(-1.0, 1.0)]
    spec = preset()
    assert spec.name == "mountain_car"
    assert list(spec.model.reward_features) == ["1"] and spec.model.horizon == HORIZON
    (rule,) = spec.model.termination
    assert (rule.feature, rule.above, rule.reward) == ("s[0]", GOAL_POSITION, STEP_REWARD + GOAL_REWARD)
    assert preset(name="other", max_trials=5).max_trials == 5


def test_model_rollouts_score_a_successful_episode_as_the_task_does():
    # A model rollout adds the reward model's -1 per step and the termination rule's reward on the last step;
    # the real return of a successful episode of T steps is 100 - T. The two agree.
    spec = preset()
    env = get_task("mountain_car").make_env()
    ret, trajectory = run_episode(env, Policy(spec.policy), GOOD_THETA, np.random.default_rng(0), HORIZON)
    assert trajectory.terminated
    steps = len(trajectory.rewards)
    assert ret == (steps - 1) * STEP_REWARD + spec.model.termination[0].reward == 100.0 - steps


def test_hand_found_theta_inside_the_unit_box_reaches_the_apex_in_most_episodes():
    assert np.all(np.abs(GOOD_THETA) <= 1.0)
    spec = preset()
    policy, env = Policy(spec.policy), MountainCarEnv()
    rng = np.random.default_rng(5)
    results = [run_episode(env, policy, GOOD_THETA, rng, HORIZON) for _ in range(30)]
    reached = [trajectory.terminated for _, trajectory in results]
    returns = [ret for ret, _ in results]
    assert sum(reached) >= 27, f"only {sum(reached)} of 30 episodes reached the apex; returns {returns}"
    assert np.mean(returns) > -40.0, f"mean return {np.mean(returns):.1f}"


def test_learned_model_fits_the_hill_away_from_the_wall():
    # The transition features approximate -GRAVITY cos(3x); trained on random policies' episodes (which stay
    # in the valley), the model predicts held-out steps to well under 1 % of the spread of the change.
    spec = preset()
    policy, env = Policy(spec.policy), MountainCarEnv()
    transition, reward, _ = compile_model_features(spec)
    rng = np.random.default_rng(6)

    def episodes(thetas):
        out = []
        for theta in thetas:
            _, trajectory = run_episode(env, policy, theta, rng, HORIZON)
            out.append(EpisodeData(*trajectory.arrays(), trajectory.terminated))
        return out

    model = learn_model(episodes(rng.uniform(-1, 1, (6, 8))), transition, reward, horizon=HORIZON)
    np.testing.assert_allclose(model.reward_weights, [STEP_REWARD], atol=1e-6)
    held_out = episodes([PUSH_WITH_VELOCITY, GOOD_THETA, *rng.uniform(-1, 1, (3, 8))])
    s = np.concatenate([e.states[:-1] for e in held_out])
    a = np.concatenate([e.actions for e in held_out])
    s_next = np.concatenate([e.states[1:] for e in held_out])
    smooth = (s_next[:, 0] > MIN_POSITION) & (np.abs(s_next[:, 1]) < MAX_SPEED)
    error = model.next_state(s, a)[smooth] - s_next[smooth]
    relative = np.sqrt(np.mean(error**2, axis=0)) / np.std((s_next - s)[smooth], axis=0)
    assert np.all(relative < 0.01), f"one-step RMS error relative to the std of the change: {relative}"


# --- A study end to end -------------------------------------------------------------------------------------


def test_short_mboa_study_runs_end_to_end():
    record = run_in_process("mountain_car", 6, 0)
    assert len(record.returns) == len(record.lengths) == 6
    assert np.all(np.isfinite(record.returns))
    assert all(1 <= n <= HORIZON for n in record.lengths)
    assert all(
        ret == -HORIZON or ret == 100 - n for ret, n in zip(record.returns, record.lengths, strict=True)
    )


def test_mboa_reaches_the_apex_within_ten_episodes_where_boa_mostly_does_not():
    # The paper (4.4, Fig. 3): the model-free methods stay at the bottom of the graph (sparse reward);
    # MBOA, whose model rollouts see the apex, finds a swing-up policy within a few episodes.
    seeds = range(3)
    runs = [("mountain_car", 10, seed, algorithm) for algorithm in ("mboa", "boa") for seed in seeds]
    records = dict(zip([(run[3], run[2]) for run in runs], run_studies(runs), strict=True))
    mboa = {seed: records["mboa", seed] for seed in seeds}
    boa = {seed: records["boa", seed] for seed in seeds}
    mboa_best = {seed: record.best for seed, record in mboa.items()}
    boa_best = {seed: record.best for seed, record in boa.items()}
    assert all(best > -HORIZON for best in mboa_best.values()), f"MBOA best returns: {mboa_best}"
    assert np.mean(list(mboa_best.values())) > np.mean(list(boa_best.values())), (
        f"MBOA best {mboa_best} not above BOA best {boa_best}"
    )
    betas = [b for record in mboa.values() for b in record.beta[2:] if b is not None]
    assert np.median(betas) > 0.5, f"beta stays low on mountain car: {betas}"


def test_module_constants_are_gymnasiums():
    gym_env = GymnasiumMountainCarEnv()
    ours = (mountain_car.FORCE, mountain_car.GRAVITY, MAX_SPEED, GOAL_POSITION)
    theirs = (gym_env.force, gym_env.gravity, gym_env.max_speed, gym_env.goal_position)
    assert ours == theirs
    ours = (MIN_POSITION, mountain_car.MAX_POSITION)
    assert ours == (gym_env.min_position, gym_env.max_position)
