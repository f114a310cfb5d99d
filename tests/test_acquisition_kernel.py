"""The compiled acquisition (service/optimizer/acquisition_kernel.py) against its numpy form:
``-log_expected_improvement(*GPPosterior.predict(points, m), best)`` (and EI), and its normal cdf and scaled
complementary error function against scipy's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import erfcx, ndtr

from mboa.service.optimizer import acquisition_kernel
from mboa.service.optimizer.acquisition import _log_h, expected_improvement, log_expected_improvement
from mboa.service.optimizer.gp import GPPosterior, Hyperparameters


def test_erfcx_ndtr_and_log_h_match_scipy_and_the_numpy_form() -> None:
    x = np.concatenate([np.linspace(0.0, 80.0, 4001), np.geomspace(1e-6, 1e4, 500)])
    ours = np.array([acquisition_kernel._erfcx(v) for v in x])
    np.testing.assert_allclose(ours, erfcx(x), rtol=4e-15)
    z = np.linspace(-8.0, 8.0, 4001)  # where the kernel uses the cdf (z > -1), and its tails
    np.testing.assert_allclose([acquisition_kernel._ndtr(v) for v in z], ndtr(z), rtol=1e-14)
    z = np.concatenate([np.linspace(-300.0, 30.0, 6601), [-100.0, -1.0, -1.0 - 1e-12, -100.0 + 1e-9]])
    np.testing.assert_allclose([acquisition_kernel._log_h(v) for v in z], _log_h(z), rtol=1e-13)


@pytest.mark.parametrize("case", range(24))
def test_the_compiled_acquisition_is_the_posterior_s_expected_improvement(case: int) -> None:
    """Random posteriors (se and Matern 5/2, isotropic and ARD, with and without a prior mean and a
    constant), points anywhere, at and next to the training inputs (variance near or at 0) and far from them
    (log EI far below -100)."""
    rng = np.random.default_rng(case)
    n, d = int(rng.integers(1, 60)), int(rng.integers(1, 7))
    X = rng.uniform(-1, 1, (n, d))
    y = np.sin(3 * X).sum(axis=1)
    lengths = rng.uniform(0.1, 2.0, 1 if case % 2 else d)
    family = "matern52" if case % 5 in (1, 2) else "se"
    hp = Hyperparameters(float(rng.uniform(0.1, 3.0)), lengths, float(10 ** rng.uniform(-6, -1)), family)
    m = y + 0.3 * rng.standard_normal(n) if case % 3 else None
    beta = float(rng.uniform(0, 1)) if m is not None else 0.0
    posterior = GPPosterior(X, y, m, hp, beta, constant=float(rng.normal()) if case % 4 == 0 else 0.0)
    points = np.vstack(
        [rng.uniform(-1, 1, (40, d)), X[:5], X[:5] + 1e-9, rng.uniform(-30, 30, (5, d))]  # far: var ~ sf2
    )
    m_points = rng.normal(size=len(points)) if m is not None else None
    mean, var = posterior.predict(points, m_points)
    for best in (float(np.max(y)), float(np.max(y)) + 5.0, float(np.min(y)) - 1.0):
        for log_form, reference in ((True, log_expected_improvement), (False, expected_improvement)):
            expected = -reference(mean, var, best)
            ours = acquisition_kernel.minus_acquisition(posterior, points, m_points, best, log_form)
            # Where var is a round-off residue of sf2 - |L^-1 k|^2 (at and next to the data) both forms are
            # noise of ~1e-16 sf2 (and z, its relative error times z^2 in log EI); elsewhere they agree to 1e-9.
            clear = var > 1e-6 * hp.signal_variance
            np.testing.assert_allclose(ours[clear], expected[clear], rtol=1e-9, atol=1e-12)
            assert np.all(np.isfinite(ours[clear]) == np.isfinite(expected[clear]))
