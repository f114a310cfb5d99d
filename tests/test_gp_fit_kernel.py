"""The compiled marginal-likelihood fit (service/optimizer/gp_fit_kernel.py) against the numpy form of
gp.py: eq. 15 and its gradient to 1e-9, and the maxima its optimizer finds against scipy's L-BFGS-B from the
same starting points."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mboa.bench.peers import PROBLEMS, from_domain, latency_points
from mboa.service.optimizer import gp, gp_fit_kernel
from mboa.service.optimizer.gp import (
    COMPILED_FIT_MAX_N,
    _log_bounds,
    _objective,
    _PairTerms,
    fit_gp,
    log_marginal_likelihood,
)


def _compiled(theta, X, y, m, constant, kernel):
    grad = np.empty_like(theta)
    value, ok = gp_fit_kernel.negative_lml_and_grad(
        theta,
        _PairTerms(X, kernel).stacked(),
        y,
        np.zeros(len(y)) if m is None else m,
        m is not None,
        constant,
        grad,
    )
    return value, grad, ok


@pytest.mark.parametrize("case", range(48))
def test_the_compiled_objective_is_eq_15_and_its_gradient(case: int) -> None:
    """Random problems: both kernels, 1-63 trials in 1-6 dimensions, no prior mean or one (beta interior or
    clipped), the constant mean or not, hyperparameters anywhere in (and beyond) the fit's box."""
    rng = np.random.default_rng(case)
    kernel = ("se", "se_ard")[case % 2]
    n, d = int(rng.integers(1, COMPILED_FIT_MAX_N[kernel])), int(rng.integers(1, 7))
    X = rng.uniform(-1, 1, (n, d))
    y = np.sin(3 * X).sum(axis=1) + 0.1 * rng.standard_normal(n)
    m = [None, y + 0.3 * rng.standard_normal(n), -y][case % 3]
    constant = case % 4 < 2
    p = 1 if kernel == "se" else d
    theta = np.concatenate([[rng.uniform(-4, 4)], rng.uniform(-4, 3, p), [rng.uniform(-14, 2)]])
    value, grad, *_ = _objective(theta, _PairTerms(X, kernel), y, m, constant)
    compiled, compiled_grad, ok = _compiled(theta, X, y, m, constant, kernel)
    assert ok
    assert compiled == pytest.approx(value, rel=1e-9, abs=1e-9), "minus eq. 15 differs from gp._objective"
    np.testing.assert_allclose(compiled_grad, grad, rtol=1e-8, atol=1e-9 * max(1.0, np.max(np.abs(grad))))


def test_the_compiled_objective_adds_the_same_jitter() -> None:
    """Repeated inputs and a noise variance of 1e-18: K + noise I is singular in double precision, and both
    forms add the jitter of gp._cholesky_with_jitter."""
    rng = np.random.default_rng(7)
    X = np.repeat(rng.uniform(-1, 1, (6, 2)), 3, axis=0)
    y = rng.standard_normal(len(X))
    theta = np.array([0.0, np.log(0.7), np.log(1e-18)])
    value, grad, *_ = _objective(theta, _PairTerms(X, "se"), y, None)
    compiled, compiled_grad, ok = _compiled(theta, X, y, None, False, "se")
    assert ok
    # K + jitter I has a condition number of about 8e10 here, so eq. 15's y^T Ky^-1 y (about 4e10) is
    # known to about 8e10 * 1e-16 relative in either form: 1e-5 leaves room for that, and is still far below
    # what a missing or different jitter changes (the value moves by a factor of about 10 per decade).
    assert compiled == pytest.approx(value, rel=1e-5)
    # The noise's derivative is sn2 tr(W), tr(Ky^-1) known to the same 8e10 * 1e-16 relative (the two forms
    # factor Ky in different triangles, rounding apart: 1.7e-6 here); those of the signal variance and the
    # length scale are sums of W * K over a singular K, differences of terms of 1e10 that round differently.
    assert compiled_grad[-1] == pytest.approx(grad[-1], rel=1e-5)


def _scipy_fit(X, y, m, constant, kernel, starts, bounds) -> float:
    best = gp.best_of_starts(
        gp._negative_lml_and_grad, (_PairTerms(X, kernel), y, m, constant), starts, bounds
    )
    return -_objective(best, _PairTerms(X, kernel), y, m, constant)[0]


@pytest.mark.parametrize("kernel", ["se", "se_ard"])
def test_the_compiled_fit_finds_the_maxima_l_bfgs_b_finds(kernel: str) -> None:
    """Branin, Hartmann-6 and Levy-8 at 4-60 trials (6 point sets each), the zero, constant and a
    model-based mean, 5 starts each (the default ones of fit_gp): the compiled fit's eq. 15 is that of
    L-BFGS-B from the same starts (to 1e-6) in most of the 324 problems, and better at least as often as
    worse (eq. 15 has several maxima, and two methods from one start can end on different ones)."""
    same = better = worse = 0
    for problem, n, rep in itertools.product(PROBLEMS.values(), (4, 8, 15, 25, 40, 60), range(10, 16)):
        X, f = latency_points(problem, n, rep)
        X = from_domain(X, problem.lower, problem.upper)
        y = -f / np.sqrt(np.mean(f**2))
        for mean in ("zero", "constant", "model"):
            m = y + 0.3 * np.random.default_rng(rep).standard_normal(n) + 0.5 if mean == "model" else None
            constant = mean == "constant"
            n_length = 1 if kernel == "se" else X.shape[1]
            bounds = _log_bounds(n_length)
            starts = [gp._default_theta(X, y, m, n_length, constant)]
            starts += list(np.random.default_rng(1).uniform(bounds[:, 0], bounds[:, 1], (4, len(bounds))))
            compiled = fit_gp(X, y, m, kernel=kernel, restarts=5, rng=1, constant_mean=constant)
            reference = _scipy_fit(X, y, m, constant, kernel, starts, bounds)
            difference = compiled.log_marginal_likelihood - reference
            tolerance = 1e-6 * max(1.0, abs(reference))
            same += abs(difference) <= tolerance
            better += difference > tolerance
            worse += difference < -tolerance
    total = same + better + worse
    assert same >= 0.8 * total, f"the same maximum in only {same} of {total} problems"
    assert better >= worse, f"a worse maximum in {worse} problems, a better one in {better}"


@pytest.mark.parametrize("kernel", ["se", "se_ard"])
def test_fit_gp_runs_compiled_below_the_size_and_reports_eq_15(monkeypatch, kernel) -> None:
    """Below the kernel's COMPILED_FIT_MAX_N trials the fit is one call of the compiled kernel, at it
    L-BFGS-B; either way GPFit's likelihood is eq. 15 at the fitted hyperparameters."""
    calls = []
    kernel_fit = gp_fit_kernel.minimize_from_starts

    def counting(*args):
        calls.append(len(args[3][0]))
        return kernel_fit(*args)

    monkeypatch.setattr(gp_fit_kernel, "minimize_from_starts", counting)
    rng = np.random.default_rng(3)
    size = COMPILED_FIT_MAX_N[kernel]
    for n in (size - 1, size):
        X = rng.uniform(-1, 1, (n, 3))
        y = np.cos(2 * X).sum(axis=1)
        fit = fit_gp(X, y, None, kernel=kernel, restarts=2, rng=0)
        assert fit.log_marginal_likelihood == pytest.approx(
            log_marginal_likelihood(X, y, None, fit.hyperparameters, 0.0), rel=1e-9
        )
    assert calls == [size - 1], calls
