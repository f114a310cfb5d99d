"""The in-process ask/tell optimizer (Algorithm 1 and 2): reproducibility, running trials, BOA, requeueing."""

from __future__ import annotations

import numpy as np
import pytest

from mboa.client.policies import Policy
from mboa.client.worker import run_episode
from mboa.service.optimizer import Optimizer
from mboa.service.optimizer.acquisition import log_expected_improvement
from mboa.sims.cartpole import CartPoleEnv, preset


def small(**overrides):
    """A quick study: DIRECT budget 60 and one random initial theta (BOA's default is 10), unless said."""
    return preset(name="t", acquisition={"budget": 60}, **{"initial_design": {"n_random": 1}, **overrides})


def play(optimizer: Optimizer, episodes: int, seed: int = 0) -> list[np.ndarray]:
    env, policy = CartPoleEnv(), Policy(optimizer.spec.policy)
    rng = np.random.default_rng(seed)
    thetas = []
    for _ in range(episodes):
        suggestion = optimizer.ask()
        ret, trajectory = run_episode(env, policy, suggestion.theta, rng, 1000)
        optimizer.tell(suggestion.key, ret, trajectory)
        thetas.append(suggestion.theta)
    return thetas


def test_the_same_spec_and_the_same_tells_give_the_same_thetas():
    first = play(Optimizer(small(seed=3)), 4)
    second = play(Optimizer(small(seed=3)), 4)
    np.testing.assert_array_equal(np.array(first), np.array(second))
    other = play(Optimizer(small(seed=4)), 2)
    assert not np.allclose(first[0], other[0]), "a different seed should start elsewhere"


@pytest.mark.parametrize("algorithm", ["mboa", "boa"])
def test_asks_while_trials_run_never_repeat_a_running_theta(algorithm):
    optimizer = Optimizer(small(algorithm=algorithm))
    play(optimizer, 2)
    running = [optimizer.ask() for _ in range(4)]
    thetas = np.array([s.theta for s in running])
    distance = np.abs(thetas[:, None] - thetas[None]).max(axis=2) + np.eye(4)
    assert distance.min() > 1e-6, f"concurrent asks returned the same theta:\n{thetas}"
    assert all(s.info.source == "acquisition" for s in running)
    assert set(optimizer.running) == {s.key for s in running}


def test_a_running_trial_lowers_the_acquisition_value_at_its_theta():
    """Kriging believer: conditioning on a running theta shrinks the variance around it, so the expected
    improvement the next ask found is lower than the completed trials alone give at that point."""
    optimizer = Optimizer(small(algorithm="boa"))
    play(optimizer, 3)
    first = optimizer.ask()
    optimizer.abandon(first.key, requeue=False)
    again = optimizer.ask()
    np.testing.assert_allclose(again.theta, first.theta, err_msg="asks from the same state should agree")
    second = optimizer.ask()
    data = optimizer.data_version()  # the posterior of the completed trials, without the running one
    mean, var = data.posterior.predict(second.theta[None])
    assert second.info.acquisition < log_expected_improvement(mean, var, float(data.y.max()))[0]


def test_every_theta_lies_in_the_search_box():
    optimizer = Optimizer(small())
    thetas = np.array(play(optimizer, 4))
    assert np.all(np.abs(thetas) <= 1.0)


def test_the_initial_design_is_random_and_then_expected_improvement_takes_over():
    optimizer = Optimizer(small(initial_design={"n_random": 2}))
    first, second = optimizer.ask(), optimizer.ask()
    assert first.info.source == second.info.source == "initial"
    third = optimizer.ask()
    assert third.info.source == "random", "with nothing complete yet there is no GP to ask"
    for s in (first, second, third):
        optimizer.abandon(s.key, requeue=False)
    play(optimizer, 3)
    assert optimizer.ask().info.source == "acquisition"


def test_boa_uses_a_zero_prior_mean_and_needs_no_trajectory():
    optimizer = Optimizer(small(algorithm="boa"))
    for _ in range(3):
        s = optimizer.ask()
        optimizer.tell(s.key, float(-np.sum((s.theta - 0.3) ** 2)), None)
        assert s.info.beta is None and s.info.model_mean is None
    nxt = optimizer.ask()
    assert nxt.info.source == "acquisition" and nxt.info.beta is None


def test_mboa_reports_beta_in_the_unit_interval_and_the_time_split():
    optimizer = Optimizer(small())
    play(optimizer, 3)
    s = optimizer.ask()
    assert 0.0 <= s.info.beta <= 1.0
    assert set(s.info.timings) == {"model_fit", "model_rollouts", "gp_fit", "acquisition"}
    assert s.info.model_mean is not None and s.info.predicted_sd >= 0


def test_mboa_needs_every_trajectory():
    optimizer = Optimizer(small())
    s = optimizer.ask()
    with pytest.raises(ValueError, match="trajectory"):
        optimizer.tell(s.key, 1.0, None)


def test_an_abandoned_theta_is_asked_again_first():
    optimizer = Optimizer(small())
    play(optimizer, 2)
    lost = optimizer.ask()
    optimizer.abandon(lost.key)
    again = optimizer.ask()
    np.testing.assert_array_equal(again.theta, lost.theta)
    assert again.info.source == "requeued" and again.info.requeued_from == lost.key


def test_telling_an_unknown_key_is_an_error():
    optimizer = Optimizer(small())
    with pytest.raises(KeyError):
        optimizer.tell(12, 1.0, None)


def test_fixed_hyperparameters_are_used_as_given():
    spec = small(gp={"fit": "fixed", "signal_variance": 1e8, "length_scale": 0.4, "noise_variance": 1e4})
    optimizer = Optimizer(spec)
    play(optimizer, 3)
    s = optimizer.ask()
    hp = s.info.hyperparameters
    assert hp["length_scales"] == [pytest.approx(0.4)]
    assert hp["signal_variance"] == pytest.approx(1e8) and hp["noise_variance"] == pytest.approx(1e4)


@pytest.mark.parametrize("algorithm", ["mboa", "boa"])
def test_a_replica_fed_state_deltas_asks_exactly_what_the_optimizer_asks(algorithm):
    """The compute processes' protocol: a replica sent only what it lacks (state_since / load_state), with
    its data version kept between deltas, suggests bit-identical thetas, running trials and requeues included."""
    original, replica = (
        Optimizer(small(seed=5, algorithm=algorithm)),
        Optimizer(small(seed=5, algorithm=algorithm)),
    )
    play(original, 4)
    held = 0
    env, policy, rng = CartPoleEnv(), Policy(original.spec.policy), np.random.default_rng(1)
    for step in range(4):
        replica.load_state(original.state_since(held))
        held = original.n_complete
        first, second = original.snapshot().ask_batch([None, None]), replica.ask_batch([None, None])
        for mine, theirs in zip(first, second, strict=True):
            assert mine.key == theirs.key
            np.testing.assert_array_equal(mine.theta, theirs.theta)
        original.adopt(first)
        if step == 1:
            original.abandon(first[1].key)  # requeued: the next ask on both hands it out again
        ret, trajectory = run_episode(env, policy, first[0].theta, rng, 1000)
        original.tell(first[0].key, ret, trajectory)
    with pytest.raises(ValueError, match="continues from"):
        replica.load_state(original.state_since(0))
