"""Periodic state dimensions and state bounds (issue 8, items 1 and 2): the fit of eq. 18 across the wrap, the
rollouts of eq. 11 kept in the declared state space (wrap, clip, stops), the spec's validation, and the
Gymnasium adapter's check of the action bounds (before any study is created) and its applied actions."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from pydantic import ValidationError

from mboa.client.features import FeatureSet
from mboa.client.gym import GymAdapter, SpecMismatch
from mboa.client.http import Client
from mboa.client.policies import Policy
from mboa.client.schema import (
    REWARD_SOURCES,
    TERMINATION_SOURCES,
    TRANSITION_SOURCES,
    ModelSpec,
    PolicySpec,
    StudySpec,
    TerminationRule,
    Trajectory,
)
from mboa.client.worker import run_episode
from mboa.service.optimizer.mboa import Optimizer
from mboa.service.optimizer.models import EpisodeData, LinearModel, StateSpace, learn_model, wrap
from mboa.service.optimizer.rollouts import CommonRandomNumbers, Termination, model_mean_numpy
from mboa.service.optimizer.rollouts import model_mean as kernel_model_mean
from mboa.sims import mountain_car
from tests.conftest import ROOT

TWO_PI = 2 * math.pi

# A noiseless rotating system: angle theta (periodic, reported in [-pi, pi) as Pendulum's angle_normalize
# does), angular velocity omega, torque a. Change of omega = 0.1 a; change of theta = 0.05 omega + 0.02 a.
TRUE_W = np.array([[0.05, 0.02], [0.0, 0.1]])  # rows: theta, omega; columns: features s[1], a[0]
ROTATION_FEATURES = ["s[1]", "a[0]"]


def rotate(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    change = np.stack([states[:, 1], actions[:, 0]], axis=1) @ TRUE_W.T
    reached = states + change
    reached[:, 0] = wrap(reached[:, 0], -math.pi, TWO_PI)
    return reached


def rotating_episodes(n_episodes: int = 8, steps: int = 60, seed: int = 0) -> list[EpisodeData]:
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        states = [np.array([rng.uniform(-math.pi, math.pi), rng.uniform(4.0, 9.0) * rng.choice([-1, 1])])]
        actions = rng.uniform(-2.0, 2.0, size=(steps, 1))
        for action in actions:
            states.append(rotate(states[-1][None, :], action[None, :])[0])
        episodes.append(EpisodeData(np.array(states), actions, np.zeros(steps), False))
    return episodes


def rotation_model_spec(**changes) -> ModelSpec:
    return ModelSpec(
        transition_features=ROTATION_FEATURES,
        reward_features=["1"],
        horizon=60,
        ridge=0.0,
        **{"periodic": [{"dimension": 0, "period": TWO_PI}], **changes},
    )


def model_mean(*args, **kwargs) -> np.ndarray:
    """Both implementations of eq. 11: the numpy one, whose every step a RecordingTermination sees, and the
    compiled kernel the optimizer uses, which must agree with it."""
    reference = model_mean_numpy(*args, **kwargs)
    np.testing.assert_allclose(kernel_model_mean(*args, **kwargs), reference, rtol=1e-9, atol=1e-9)
    return reference


class RecordingTermination(Termination):
    """A termination without rules that keeps every state the rollout reaches (what the rules would see)."""

    def _fired(self, next_states):
        self.__dict__.setdefault("seen", []).append(next_states.copy())
        return super()._fired(next_states)


def recording_termination(state_size: int) -> RecordingTermination:
    return RecordingTermination.from_rules(FeatureSet([], state_size, 1, TERMINATION_SOURCES), [])


def gaussian_policy(
    observation_size: int, low: float = -2.0, high: float = 2.0, noise: float = 0.5
) -> Policy:
    return Policy(
        PolicySpec(
            family="linear_gaussian",
            observation_size=observation_size,
            features=["1"] + [f"s[{i}]" for i in range(observation_size)],
            action_low=[low],
            action_high=[high],
            noise_std=noise,
        )
    )


def draws_for(policy: Policy, initial_states: np.ndarray, horizon: int, seed: int = 0) -> CommonRandomNumbers:
    noise = policy.draw_noise(np.random.default_rng(seed), (horizon, len(initial_states)))
    return CommonRandomNumbers(np.asarray(initial_states, dtype=float), noise)


# -- periodic: the fit across the wrap ----------------------------------------------------------------------


def test_the_episodes_cross_the_wrap() -> None:
    crossings = sum(int(np.sum(np.abs(np.diff(e.states[:, 0])) > math.pi)) for e in rotating_episodes())
    assert crossings >= 10, f"only {crossings} steps cross the wrap: the test would not test it"


def test_a_model_fitted_across_the_wrap_recovers_the_true_weights() -> None:
    episodes = rotating_episodes()
    model_spec = rotation_model_spec()
    state_space = StateSpace.from_model_spec(model_spec, 2)
    features = FeatureSet(ROTATION_FEATURES, 2, 1, TRANSITION_SOURCES)
    model = learn_model(
        episodes,
        features,
        FeatureSet(["1"], 2, 1, REWARD_SOURCES),
        horizon=60,
        ridge=0.0,
        state_space=state_space,
    )
    np.testing.assert_allclose(model.transition_weights, TRUE_W, rtol=0, atol=1e-12)
    assert np.all(model.transition_residual_std < 1e-12), model.transition_residual_std
    # Without the declaration the 2 pi jumps poison the fit of the change of angle (issue 8's Pendulum).
    unwrapped = learn_model(
        episodes, features, FeatureSet(["1"], 2, 1, REWARD_SOURCES), horizon=60, ridge=0.0
    )
    assert abs(unwrapped.transition_weights[0, 0] - TRUE_W[0, 0]) > 0.01
    np.testing.assert_allclose(unwrapped.transition_weights[1], TRUE_W[1], rtol=0, atol=1e-12)


def test_the_wrapped_change_is_the_change_modulo_the_period_in_its_centred_range() -> None:
    rng = np.random.default_rng(1)
    change = rng.uniform(-20, 20, size=(1000, 2))
    state_space = StateSpace.from_model_spec(rotation_model_spec(), 2)
    wrapped = state_space.wrap_change(change)
    np.testing.assert_array_equal(wrapped[:, 1], change[:, 1])
    assert np.all((wrapped[:, 0] >= -math.pi) & (wrapped[:, 0] < math.pi))
    turns = (change[:, 0] - wrapped[:, 0]) / TWO_PI
    np.testing.assert_allclose(turns, np.round(turns), rtol=0, atol=1e-12)


def test_wrap_stays_in_its_half_open_range_at_the_rounding_edges() -> None:
    edges = np.array(
        [-math.pi, math.pi, -1e-17, 1e-17, -math.pi - 1e-16, math.pi - 1e-16, 3 * math.pi, -5 * math.pi]
    )
    wrapped = wrap(edges, -math.pi, TWO_PI)
    assert np.all((wrapped >= -math.pi) & (wrapped < math.pi)), wrapped
    assert wrap(np.array([math.pi]), -math.pi, TWO_PI)[0] == -math.pi
    shifted = wrap(np.array([-0.5, 7.0, TWO_PI]), 0.0, TWO_PI)
    np.testing.assert_allclose(shifted, [TWO_PI - 0.5, 7.0 - TWO_PI, 0.0], rtol=0, atol=1e-15)


def test_rollouts_of_the_fitted_model_stay_in_range_and_follow_the_true_system() -> None:
    episodes = rotating_episodes()
    state_space = StateSpace.from_model_spec(rotation_model_spec(), 2)
    model = learn_model(
        episodes,
        FeatureSet(ROTATION_FEATURES, 2, 1, TRANSITION_SOURCES),
        FeatureSet(["1"], 2, 1, REWARD_SOURCES),
        horizon=60,
        ridge=0.0,
        state_space=state_space,
    )
    policy, horizon = gaussian_policy(2, noise=0.0), 60
    initial = np.array([[3.0, 8.0], [-3.1, -9.0], [0.0, 5.0]])
    termination = recording_termination(2)
    theta = np.array([[0.3, 0.1, -0.2]])
    m = model_mean(theta, model, policy, termination, draws_for(policy, initial, horizon))
    np.testing.assert_allclose(m, [horizon * model.reward_weights[0]], rtol=1e-12)
    seen = np.stack(termination.seen)  # (T, N, 2)
    assert seen.shape == (horizon, 3, 2)
    assert np.all((seen[..., 0] >= -math.pi) & (seen[..., 0] < math.pi)), "a rollout left [-pi, pi)"
    # Step by step, the rollout is the true system (the same policy acting on the wrapped state).
    states = initial
    for t in range(horizon):
        actions = policy.act(np.repeat(theta, 3, axis=0), states, np.zeros((3, 1)))
        states = rotate(states, actions)
        np.testing.assert_allclose(seen[t], states, rtol=0, atol=1e-9, err_msg=f"step {t}")


def test_the_termination_rules_see_the_wrapped_angle() -> None:
    # theta' = theta + 0.5 from 3.0: unwrapped it passes 3.2 at once; wrapped it never exceeds pi.
    model = LinearModel(
        transition_features=FeatureSet(["1"], 1, 1, TRANSITION_SOURCES),
        reward_features=FeatureSet(["1"], 1, 1, REWARD_SOURCES),
        transition_weights=np.array([[0.5]]),
        reward_weights=np.array([1.0]),
        transition_residual_std=np.zeros(1),
        reward_residual_std=0.0,
        n_transitions=0,
        state_space=StateSpace.from_model_spec(
            ModelSpec(
                transition_features=["1"],
                reward_features=["1"],
                horizon=20,
                periodic=[{"dimension": 0, "period": TWO_PI}],
            ),
            1,
        ),
    )
    rule = TerminationRule(feature="s[0]", above=3.2, reward=-1000.0)
    termination = Termination.from_rules(FeatureSet(["s[0]"], 1, 1, TERMINATION_SOURCES), [rule])
    policy = gaussian_policy(1, noise=0.0)
    m = model_mean(np.zeros((1, 2)), model, policy, termination, draws_for(policy, [[3.0]], 20))
    assert m[0] == 20.0, "the wrapped rollout must run to the horizon"
    unwrapped = replace(model, state_space=None)
    m = model_mean(np.zeros((1, 2)), unwrapped, policy, termination, draws_for(policy, [[3.0]], 20))
    assert m[0] == -1000.0, "unwrapped, the first step passes 3.2 and ends with the rule's reward"


# -- bounds: clipping and stops ------------------------------------------------------------------------------

MOUNTAIN_CAR_MODEL = {
    "transition_features": ["s[1]", "a[0]", "cos(3*s[0])"],
    "reward_features": ["1"],
    "horizon": 200,
    "bounds": [
        {
            "dimension": 0,
            "low": mountain_car.MIN_POSITION,
            "high": mountain_car.MAX_POSITION,
            "stop_at_low": [1],
        },
        {"dimension": 1, "low": -mountain_car.MAX_SPEED, "high": mountain_car.MAX_SPEED},
    ],
}


def mountain_car_model() -> LinearModel:
    """Mountain car's dynamics away from the clip and the wall, exactly, in the wider vocabulary:
    dx = v + FORCE a - GRAVITY cos(3x), dv = FORCE a - GRAVITY cos(3x)."""
    force, gravity = mountain_car.FORCE, mountain_car.GRAVITY
    return LinearModel(
        transition_features=FeatureSet(MOUNTAIN_CAR_MODEL["transition_features"], 2, 1, TRANSITION_SOURCES),
        reward_features=FeatureSet(["1"], 2, 1, REWARD_SOURCES),
        transition_weights=np.array([[1.0, force, -gravity], [0.0, force, -gravity]]),
        reward_weights=np.array([-1.0]),
        transition_residual_std=np.zeros(2),
        reward_residual_std=0.0,
        n_transitions=0,
        state_space=StateSpace.from_model_spec(ModelSpec(**MOUNTAIN_CAR_MODEL), 2),
    )


def test_the_wall_stop_and_the_clip_reproduce_mountain_car_at_the_wall() -> None:
    # Pushed left from near the wall, the car hits it (position clipped to -1.2, velocity set to 0), and the
    # slope pushes it back; the velocity never reaches the speed limit on this path, so the model is exact.
    policy = Policy(
        PolicySpec(family="logistic", observation_size=2, features=["1"], action_values=[[-1.0, 1.0]])
    )
    horizon, initial = 40, np.array([[-1.05, -0.03], [-0.9, -0.045], [-1.15, -0.02]])
    noise = np.full((horizon, 3, 1), 0.99)  # sigmoid(0) = 0.5 < 0.99: always the low action, push left
    termination = recording_termination(2)
    model_mean(
        np.zeros((1, 1)), mountain_car_model(), policy, termination, CommonRandomNumbers(initial, noise)
    )
    seen = np.stack(termination.seen)
    states = initial
    hit = np.zeros(3, dtype=bool)
    for t in range(horizon):
        states = mountain_car.dynamics(states, np.full(3, -1.0))
        hit |= states[:, 0] == mountain_car.MIN_POSITION
        np.testing.assert_allclose(seen[t], states, rtol=0, atol=1e-15, err_msg=f"step {t}")
    assert hit.all(), "every start should reach the wall"
    at_wall = seen[..., 0] == mountain_car.MIN_POSITION
    assert np.all(seen[..., 1][at_wall] == 0.0), "at the wall the velocity is 0"


def test_rollouts_never_leave_the_declared_box() -> None:
    # A diverging model (the velocity doubles every step, plus a push) held in the box by the bounds.
    bounds = {"dimension": 1, "low": -8.0, "high": 8.0}
    state_space = StateSpace.from_model_spec(
        ModelSpec(
            transition_features=["s[1]", "a[0]"],
            reward_features=["1"],
            horizon=100,
            periodic=[{"dimension": 0, "period": TWO_PI}],
            bounds=[bounds, {"dimension": 2, "low": 0.0}],
        ),
        3,
    )
    model = LinearModel(
        transition_features=FeatureSet(["s[1]", "a[0]"], 3, 1, TRANSITION_SOURCES),
        reward_features=FeatureSet(["s[1]"], 3, 1, REWARD_SOURCES),
        transition_weights=np.array([[0.05, 0.0], [1.0, 0.5], [-1.0, 0.0]]),
        reward_weights=np.array([1.0]),
        transition_residual_std=np.zeros(3),
        reward_residual_std=0.0,
        n_transitions=0,
        state_space=state_space,
    )
    policy = gaussian_policy(3, noise=1.0)
    rng = np.random.default_rng(2)
    initial = np.column_stack([rng.uniform(-3, 3, 20), rng.uniform(-8, 8, 20), rng.uniform(0, 1, 20)])
    termination = recording_termination(3)
    thetas = rng.uniform(-1, 1, size=(7, policy.n_params))
    m = model_mean(thetas, model, policy, termination, draws_for(policy, initial, 100))
    seen = np.concatenate(termination.seen)
    assert seen.shape == (100 * 7 * 20, 3) and np.all(np.isfinite(m))
    assert state_space.contains(seen).all(), "a rollout left the declared box"
    assert np.all(np.abs(seen[:, 1]) <= 8.0) and np.all(seen[:, 2] >= 0.0)
    assert np.any(np.abs(seen[:, 1]) == 8.0), "the clip should have been reached"
    assert np.all(np.abs(m) <= 100 * 8.0), "the reward (the velocity) is bounded by the box"


def test_initial_states_outside_the_box_are_put_into_it() -> None:
    state_space = StateSpace.from_model_spec(ModelSpec(**MOUNTAIN_CAR_MODEL), 2)
    projected = state_space.project(np.array([[-2.0, 0.05], [0.0, 0.5], [1.0, -1.0]]))
    np.testing.assert_array_equal(projected, [[-1.2, 0.0], [0.0, 0.07], [0.6, -0.07]])


def test_bounds_that_never_bind_change_no_bit_of_the_model_mean() -> None:
    model = mountain_car_model()
    loose = StateSpace.from_model_spec(
        ModelSpec(**{**MOUNTAIN_CAR_MODEL, "bounds": [{"dimension": 0, "low": -1e9, "high": 1e9}]}), 2
    )
    policy = gaussian_policy(2, low=-1.0, high=1.0, noise=0.3)
    rng = np.random.default_rng(4)
    initial = np.column_stack([rng.uniform(-0.6, -0.4, 10), np.zeros(10)])
    draws = draws_for(policy, initial, 50, seed=5)
    termination = recording_termination(2)
    thetas = rng.uniform(-1, 1, size=(5, policy.n_params))
    bounded = replace(model, state_space=loose)
    free = replace(model, state_space=None)
    np.testing.assert_array_equal(
        model_mean(thetas, bounded, policy, termination, draws),
        model_mean(thetas, free, policy, termination, draws),
    )


# -- the spec --------------------------------------------------------------------------------------------------


def pendulum_spec(**model_changes) -> dict:
    return {
        "name": "pendulum-angle",
        "policy": {
            "family": "linear_gaussian",
            "observation_size": 2,
            "features": ["1", "s[0]", "s[1]"],
            "action_low": [-2.0],
            "action_high": [2.0],
            "noise_std": 0.1,
        },
        "model": {
            "transition_features": ["sin(s[0])", "s[1]", "a[0]"],
            "reward_features": ["s[0]^2", "s[1]^2", "a[0]^2"],
            "horizon": 200,
            "periodic": [{"dimension": 0, "period": TWO_PI}],
            "bounds": [{"dimension": 1, "low": -8.0, "high": 8.0}],
            **model_changes,
        },
    }


def test_a_spec_with_periodic_dimensions_and_bounds_round_trips_through_json() -> None:
    spec = StudySpec.model_validate(pendulum_spec())
    again = StudySpec.model_validate_json(spec.model_dump_json())
    assert again == spec
    assert again.model.periodic[0].period == TWO_PI and again.model.periodic[0].range_low == -math.pi
    assert again.model.bounds[0].low == -8.0 and again.model.bounds[0].stop_at_low == ()
    state_space = StateSpace.from_model_spec(spec.model, 2)
    assert list(state_space.periodic_dimensions) == [0] and list(state_space.bounded_dimensions) == [1]


def test_a_spec_without_them_has_no_state_space() -> None:
    spec = StudySpec.model_validate(pendulum_spec(periodic=[], bounds=[]))
    assert StateSpace.from_model_spec(spec.model, 2) is None


@pytest.mark.parametrize(
    ("changes", "words"),
    [
        (
            {"periodic": [{"dimension": 2, "period": TWO_PI}]},
            "model.periodic[0].dimension: 2 is out of range",
        ),
        ({"periodic": [{"dimension": 0, "period": 0.0}]}, "greater than 0"),
        ({"periodic": [{"dimension": 0, "period": -1.0}]}, "greater than 0"),
        ({"periodic": [{"dimension": 0, "period": "inf"}]}, "finite"),
        ({"periodic": [{"dimension": 0, "period": "nan"}]}, "finite"),
        ({"periodic": [{"dimension": -1, "period": 1.0}]}, "greater than or equal to 0"),
        ({"periodic": [{"dimension": 0}]}, "period"),
        ({"periodic": [{"dimension": 0, "period": 1.0, "phase": 0}]}, "phase"),
        ({"periodic": [{"dimension": 0, "period": 1.0}, {"dimension": 0, "period": 2.0}]}, "declared twice"),
        ({"bounds": [{"dimension": 0, "low": -1.0}]}, "dimension 0 is periodic"),
        ({"bounds": [{"dimension": 5, "high": 1.0}]}, "model.bounds[0].dimension: 5 is out of range"),
        ({"bounds": [{"dimension": 1}]}, "give low, high or both"),
        ({"bounds": [{"dimension": 1, "low": 2.0, "high": 1.0}]}, "must be below high"),
        ({"bounds": [{"dimension": 1, "low": 1.0, "high": 1.0}]}, "must be below high"),
        ({"bounds": [{"dimension": 1, "low": "-inf"}]}, "finite"),
        ({"bounds": [{"dimension": 1, "high": 1.0, "stop_at_low": [0]}]}, "stop_at_low needs a low bound"),
        ({"bounds": [{"dimension": 1, "low": -1.0, "stop_at_low": [1]}]}, "the bounded dimension itself"),
        ({"bounds": [{"dimension": 1, "low": -1.0, "stop_at_low": [3]}]}, "stop_at_low: 3 is out of range"),
        ({"bounds": [{"dimension": 1, "low": -1.0, "stop_at_low": [0, 0]}]}, "lists a dimension twice"),
        (
            {
                "periodic": [{"dimension": 0, "period": 1.0, "low": 0.5}],
                "bounds": [{"dimension": 1, "low": -1.0, "stop_at_low": [0]}],
            },
            "sets dimension 0 to 0, which is outside its declared range",
        ),
    ],
)
def test_a_bad_declaration_is_refused_with_a_clear_error(changes, words) -> None:
    with pytest.raises(ValidationError) as info:
        StudySpec.model_validate(pendulum_spec(**changes))
    assert words in str(info.value), str(info.value)


def test_a_stop_onto_a_bounded_dimension_must_keep_zero_inside_its_bounds() -> None:
    bounds = [{"dimension": 0, "low": 0.5, "high": 2.0}, {"dimension": 1, "low": -1.0, "stop_at_low": [0]}]
    with pytest.raises(
        ValidationError, match=r"sets dimension 0 to 0, which is outside its declared range \[0.5"
    ):
        StudySpec.model_validate(pendulum_spec(periodic=[], bounds=bounds))


# -- the optimizer --------------------------------------------------------------------------------------------


def test_an_mboa_study_with_an_angle_asks_and_learns_across_the_wrap() -> None:
    spec = StudySpec.model_validate(
        {
            **pendulum_spec(
                transition_features=ROTATION_FEATURES,
                reward_features=["1"],
                horizon=60,
                ridge=0.0,
                rollouts=4,
            ),
            "acquisition": {"budget": 40},
        }
    )
    optimizer = Optimizer(spec)
    policy, rng = Policy(spec.policy), np.random.default_rng(0)
    for _ in range(3):
        suggestion = optimizer.ask()
        states = [np.array([3.0, 8.0])]
        actions = []
        for _ in range(60):
            noise = policy.draw_noise(rng, ())
            actions.append(policy.act(suggestion.theta, states[-1], noise))
            states.append(rotate(states[-1][None, :], actions[-1][None, :])[0])
        trajectory = Trajectory.from_arrays(np.array(states), np.array(actions), np.ones(60), False)
        optimizer.tell(suggestion.key, 60.0, trajectory)
    suggestion = optimizer.ask()
    assert np.isfinite(suggestion.info.model_mean) and suggestion.info.model_mean == pytest.approx(
        60.0, rel=1e-9
    )


# -- the Gymnasium adapter: action bounds and applied actions --------------------------------------------------


def pendulum_gym_spec(low: float, high: float, name: str = "pendulum-bounds") -> StudySpec:
    return StudySpec.model_validate(
        {
            "name": name,
            "algorithm": "boa",
            "policy": {
                "family": "linear_gaussian",
                "observation_size": 3,
                "features": ["s[0]", "s[1]", "s[2]"],
                "gain": 3.0,
                "action_low": [low],
                "action_high": [high],
                "noise_std": 0.5,
            },
        }
    )


@pytest.mark.parametrize(("low", "high"), [(-3.0, 2.0), (-2.0, 2.5), (-10.0, 10.0)])
def test_the_adapter_refuses_action_bounds_beyond_the_environment(low, high) -> None:
    with pytest.raises(SpecMismatch) as info:
        GymAdapter(gymnasium.make("Pendulum-v1"), pendulum_gym_spec(low, high))
    message = str(info.value)
    assert "action" in message and "[-2" in message and "2]" in message, message


def test_the_adapter_accepts_action_bounds_inside_the_environment() -> None:
    GymAdapter(gymnasium.make("Pendulum-v1"), pendulum_gym_spec(-2.0, 2.0))
    GymAdapter(gymnasium.make("Pendulum-v1"), pendulum_gym_spec(-1.0, 0.5))


def test_the_worker_refuses_mismatched_action_bounds_before_anything_is_created(server, tmp_path) -> None:
    spec_file = tmp_path / "pendulum.json"
    spec_file.write_text(pendulum_gym_spec(-3.0, 3.0).model_dump_json())
    result = subprocess.run(
        [sys.executable, "-m", "mboa", "worker", "--gym", "Pendulum-v1", "--spec", str(spec_file)]
        + ["--study", "pendulum-bounds", "--http", server.url, "--episodes", "1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2, result.stderr
    assert "action_low" in result.stderr and "[-2" in result.stderr, result.stderr
    with Client(server.url) as client:
        assert client.studies() == [], "a study was created before the environment was checked"


class RecordingBoxEnv(gymnasium.Env):
    """A float32 Box action in [-0.3, 0.7] that records the actions it is given."""

    def __init__(self):
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.action_space = spaces.Box(np.float32(-0.3), np.float32(0.7), shape=(1,), dtype=np.float32)
        self.received: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.array([0.5, -0.5]), {}

    def step(self, action):
        self.received.append(np.array(action))
        return np.array([0.5, -0.5]), 0.0, False, len(self.received) >= 30, {}


def test_the_worker_stores_the_action_the_environment_applied() -> None:
    spec = StudySpec.model_validate(
        {
            "name": "applied",
            "algorithm": "boa",
            "policy": {
                "family": "linear_gaussian",
                "observation_size": 2,
                "features": ["1"],
                "action_low": [-0.3],
                "action_high": [0.7],
                "noise_std": 2.0,
            },
        }
    )
    env = RecordingBoxEnv()
    _, trajectory = run_episode(
        GymAdapter(env, spec), Policy(spec.policy), np.array([0.1]), np.random.default_rng(0)
    )
    stored = np.asarray(trajectory.actions)
    received = np.array(env.received, dtype=float).reshape(-1, 1)
    np.testing.assert_array_equal(stored, received)
    assert np.all(stored >= np.float32(-0.3)) and np.all(stored <= np.float32(0.7))
    assert np.any(stored == np.float32(0.7)) and np.any(stored == np.float32(-0.3)), "noise 2 should clip"
    # The stored values are the float32 actions the environment got, not the float64 the policy computed.
    np.testing.assert_array_equal(stored, stored.astype(np.float32).astype(float))


def test_the_documented_spec_files_declare_neither_and_still_validate() -> None:
    # The guide's specs declare no angles and no bounds: they validate unchanged.
    for file in ("cartpole-v1.json", "acrobot-v1.json", "mountaincar-v0.json"):
        data = json.loads((ROOT / "docs" / "specs" / file).read_text())
        spec = StudySpec.model_validate(data)
        assert spec.model.periodic == () and spec.model.bounds == ()
