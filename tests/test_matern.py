"""The Matern 5/2 kernel (gp.kernel matern52, matern52_ard) through the spec, the optimizer and the server.

The kernel itself, its likelihood, gradient and posterior are checked against scikit-learn's Matern(nu=2.5)
in tests/test_gp.py and the compiled acquisition in tests/test_acquisition_kernel.py; here: a spec names
it, a fixed-hyperparameter study's prediction is scikit-learn's, a fitted study reports the kernel's
hyperparameters, a study over HTTP asks what the in-process optimizer asks, and a kernel name it does not
know is a 422 that creates nothing."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from pydantic import ValidationError
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern

from mboa.bench.functions import SUITE, to_domain
from mboa.client.http import Client
from mboa.client.policies import Policy
from mboa.client.schema import StudySpec
from mboa.client.worker import run_episode
from mboa.service.optimizer import Optimizer
from mboa.sims.cartpole import CartPoleEnv, preset

HARTMANN3 = SUITE["hartmann3"]


def black_box(gp: dict, seed: int = 0) -> StudySpec:
    return StudySpec.model_validate(
        {
            "name": "matern",
            "algorithm": "boa",
            "seed": seed,
            "gp": gp,
            "acquisition": {"budget": 120},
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


def told(optimizer: Optimizer, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    X = np.random.default_rng(seed).uniform(-1, 1, (n, 3))
    y = -HARTMANN3.function(to_domain(X, HARTMANN3.lower, HARTMANN3.upper))
    for theta, value in zip(X, y, strict=True):
        optimizer.observe(theta, float(value))
    return X, y


def test_a_fixed_matern_study_predicts_as_scikit_learn() -> None:
    """BOA with gp.kernel matern52_ard and fixed hyperparameters (return units) and gp.mean zero: the ask's
    predicted mean and sd at its theta are scikit-learn's GP with C * Matern(nu=2.5) and that noise."""
    lengths, sf2, sn2 = [0.4, 0.9, 1.7], 0.8, 1e-3
    gp = {
        "kernel": "matern52_ard",
        "fit": "fixed",
        "mean": "zero",
        "length_scale": lengths,
        "signal_variance": sf2,
        "noise_variance": sn2,
    }
    optimizer = Optimizer(black_box(gp))
    X, y = told(optimizer, 12, seed=3)
    suggestion = optimizer.ask()
    reference = GaussianProcessRegressor(
        ConstantKernel(sf2, "fixed") * Matern(lengths, "fixed", nu=2.5), alpha=sn2, optimizer=None
    ).fit(X, y)
    mean, sd = reference.predict(suggestion.theta[None], return_std=True)
    assert suggestion.info.predicted_mean == pytest.approx(mean[0], rel=1e-9, abs=1e-12)
    assert suggestion.info.predicted_sd == pytest.approx(sd[0], rel=1e-7)
    assert suggestion.info.hyperparameters["length_scales"] == pytest.approx(lengths)


@pytest.mark.parametrize("kernel, n_lengths", [("matern52", 1), ("matern52_ard", 3)])
def test_a_fitted_matern_study_reports_its_length_scales(kernel: str, n_lengths: int) -> None:
    optimizer = Optimizer(black_box({"kernel": kernel}))
    told(optimizer, 10, seed=4)
    info = optimizer.ask().info
    assert info.source == "acquisition"
    assert len(info.hyperparameters["length_scales"]) == n_lengths
    assert optimizer.data_version().fit.hyperparameters.kernel == kernel


def test_the_spec_checks_a_matern_kernel_s_length_scales() -> None:
    fixed = {"fit": "fixed", "signal_variance": 1.0, "noise_variance": 0.1}
    with pytest.raises(ValidationError, match="matern52 kernel has one length scale"):
        black_box({"kernel": "matern52", "length_scale": [0.5, 0.5, 0.5], **fixed})
    with pytest.raises(ValidationError, match="matern52_ard needs one length scale per parameter"):
        black_box({"kernel": "matern52_ard", "length_scale": [0.5, 0.5], **fixed})
    with pytest.raises(ValidationError, match="gp.kernel"):
        black_box({"kernel": "matern52*behaviour"})


def test_a_matern_study_through_the_server_asks_as_in_process(server) -> None:
    """A BOA cart-pole study with gp.kernel matern52, created over HTTP: its spec says so, and after four
    episodes of the real simulator its asks are the in-process optimizer's; a kernel it does not know is 422
    naming gp.kernel, and creates nothing."""
    spec = preset(
        name="smooth",
        algorithm="boa",
        seed=2,
        gp={"kernel": "matern52"},
        acquisition={"budget": 60},
        initial_design={"n_random": 1},
    )
    reference = Optimizer(spec)
    env, policy = CartPoleEnv(), Policy(spec.policy)
    with Client(server.url) as client:
        study = client.create_study(spec)
        assert study.spec.gp.kernel == "matern52"
        for k in range(4):
            trial, expected = study.ask(), reference.ask()
            np.testing.assert_array_equal(trial.theta, expected.theta)
            ret, trajectory = run_episode(
                env, policy, np.asarray(trial.theta), np.random.default_rng(k), 1000
            )
            study.tell(trial, ret, trajectory)
            reference.tell(expected.key, ret, trajectory)
        trial, expected = study.ask(), reference.ask()
        np.testing.assert_array_equal(trial.theta, expected.theta)
        assert trial.predicted_mean == pytest.approx(expected.info.predicted_mean, rel=1e-12)
    bad = spec.model_dump(mode="json")
    bad.update(name="unknown-kernel", gp={"kernel": "matern32"})
    reply = httpx.post(f"{server.url}/v1/studies", json=bad)
    assert reply.status_code == 422 and reply.json()["code"] == "invalid", reply.text
    assert [problem["loc"][-2:] for problem in reply.json()["detail"]] == [["gp", "kernel"]], reply.json()
    assert [s["name"] for s in httpx.get(f"{server.url}/v1/studies").json()] == ["smooth"]
