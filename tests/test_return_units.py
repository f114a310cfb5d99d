"""The optimizer does not depend on the returns' units (gp.mean "worst", the default, and "standardized").

BOA: adding a constant to every return, or multiplying every return by a positive constant, leaves the
sequence of asked thetas the same. MBOA: multiplying every reward by a positive constant (and the spec's
reward constants with them: the horizon reward, the termination rules' rewards) does. The paper's raw zero
mean (gp.mean "zero") is not invariant, which is why it is no longer the default: the same runs there ask
other thetas."""

from __future__ import annotations

import numpy as np
import pytest

from mboa.bench.functions import SUITE, to_domain
from mboa.client.policies import Policy
from mboa.client.schema import StudySpec
from mboa.client.worker import run_episode
from mboa.service.optimizer import Optimizer
from mboa.sims.cartpole import CartPoleEnv, preset

HARTMANN3 = SUITE["hartmann3"]


def black_box_spec(seed: int, gp: dict | None = None) -> StudySpec:
    return StudySpec.model_validate(
        {
            "name": "units",
            "algorithm": "boa",
            "seed": seed,
            "gp": gp or {},
            "acquisition": {"budget": 150},
            "initial_design": {"n_random": 1},
            "policy": {
                "family": "linear_gaussian",
                "observation_size": 3,
                "features": ["s[0]", "s[1]", "s[2]"],
                "action_low": [-1.0],
                "action_high": [1.0],
            },
        }
    )


def boa_thetas(
    shift: float, factor: float, seed: int, trials: int = 14, gp: dict | None = None
) -> np.ndarray:
    """The thetas BOA asks when the returns are ``factor * (-hartmann3) + shift``."""
    optimizer = Optimizer(black_box_spec(seed, gp))
    thetas = []
    for _ in range(trials):
        suggestion = optimizer.ask()
        value = HARTMANN3(to_domain(suggestion.theta, HARTMANN3.lower, HARTMANN3.upper))
        optimizer.tell(suggestion.key, factor * -value + shift)
        thetas.append(suggestion.theta)
    return np.array(thetas)


@pytest.mark.parametrize("shift, factor", [(3.86, 1.0), (-1e4, 1.0), (0.0, 1e-3), (0.0, 37.0), (250.0, 0.2)])
@pytest.mark.parametrize("mean", ["worst", "standardized"])
def test_boa_asks_the_same_thetas_in_any_units_of_the_return(shift: float, factor: float, mean: str) -> None:
    plain = boa_thetas(0.0, 1.0, seed=5, gp={"mean": mean})
    other = boa_thetas(shift, factor, seed=5, gp={"mean": mean})
    np.testing.assert_allclose(other, plain, rtol=0, atol=1e-9, err_msg=f"shift {shift}, factor {factor}")


def test_the_papers_zero_mean_depends_on_the_units_and_the_default_does_not() -> None:
    """The control: with the paper's zero mean, shifting the returns changes what BOA asks."""
    paper = {"mean": "zero"}
    assert np.abs(boa_thetas(0.0, 1.0, 6, gp=paper) - boa_thetas(-20.0, 1.0, 6, gp=paper)).max() > 1e-3


def scaled_preset(factor: float) -> StudySpec:
    """The cart-pole MBOA preset with every reward constant of its model section times ``factor``."""
    spec = preset("units", "mboa", 2, acquisition={"budget": 120}).model_dump()
    model = spec["model"]
    model["horizon_reward"] *= factor
    for rule in model["termination"]:
        rule["reward"] *= factor
        rule["reward_weights"] = [factor * w for w in rule["reward_weights"]]
    return StudySpec.model_validate(spec)


def mboa_thetas(factor: float, episodes: int = 6) -> tuple[np.ndarray, list[float]]:
    spec = scaled_preset(factor)
    optimizer, policy, env = Optimizer(spec), Policy(spec.policy), CartPoleEnv()
    thetas, betas = [], []
    for k in range(episodes):
        suggestion = optimizer.ask()
        ret, trajectory = run_episode(env, policy, suggestion.theta, np.random.default_rng([k, 3]), 1000)
        trajectory = trajectory.model_copy(update={"rewards": [factor * r for r in trajectory.rewards]})
        optimizer.tell(suggestion.key, factor * ret, trajectory)
        thetas.append(suggestion.theta)
        betas.append(suggestion.info.beta)
    return np.array(thetas), betas


@pytest.mark.parametrize("factor", [1e-3, 7.3])
def test_mboa_asks_the_same_thetas_when_every_reward_is_scaled(factor: float) -> None:
    plain, plain_betas = mboa_thetas(1.0)
    scaled, scaled_betas = mboa_thetas(factor)
    np.testing.assert_allclose(scaled, plain, rtol=0, atol=1e-9, err_msg=f"rewards times {factor}")
    assert scaled_betas == pytest.approx(plain_betas, abs=1e-9)
    assert any(beta is not None and beta > 0 for beta in plain_betas), "the model was never used"


def test_the_reported_predictions_are_in_the_returns_units() -> None:
    """What an ask reports (predicted mean and sd, the constant of the prior mean) follows the units."""
    infos = {}
    for shift, factor in ((0.0, 1.0), (100.0, 4.0)):
        optimizer = Optimizer(black_box_spec(9))
        for theta in np.random.default_rng(1).uniform(-1, 1, (6, 3)):
            value = HARTMANN3(to_domain(theta, HARTMANN3.lower, HARTMANN3.upper))
            optimizer.observe(theta, factor * -value + shift)
        infos[(shift, factor)] = optimizer.ask().info
    plain, other = infos[(0.0, 1.0)], infos[(100.0, 4.0)]
    assert other.predicted_mean == pytest.approx(4.0 * plain.predicted_mean + 100.0, rel=1e-9)
    assert other.predicted_sd == pytest.approx(4.0 * plain.predicted_sd, rel=1e-9)
    constant = other.hyperparameters["constant_mean"]
    assert constant == pytest.approx(4.0 * plain.hyperparameters["constant_mean"] + 100.0, rel=1e-9)
    assert other.hyperparameters["signal_variance"] == pytest.approx(
        16.0 * plain.hyperparameters["signal_variance"], rel=1e-9
    )
