"""quasi_newton.projected_quasi_newton, driven from Python, against scipy's L-BFGS-B on box-constrained
problems with known minima (closed forms where there are)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize, rosen, rosen_der

from mboa.service.optimizer.quasi_newton import projected_quasi_newton


def run(f_and_grad, x0, lo, hi, ftol=1e-12, gtol=1e-8, max_iterations=500):
    """The generator driven by a Python objective: (x, value, finite start, evaluations, evaluated points)."""
    P = len(x0)
    x_eval, value, gradient = np.empty(P), np.empty(1), np.empty(P)
    x_out, status = np.empty(P), np.empty(2)
    seen = []
    generator = projected_quasi_newton(
        np.asarray(x0, float), lo, hi, ftol, gtol, max_iterations, x_eval, value, gradient, x_out, status
    )
    for _ in generator:
        seen.append(x_eval.copy())
        f, g = f_and_grad(x_eval)
        value[0] = f
        gradient[:] = g
    return x_out, status[0], status[1] > 0, len(seen), np.array(seen)


@pytest.mark.parametrize("seed", range(10))
def test_a_box_constrained_quadratic_reaches_its_closed_form_minimum(seed):
    """min (x - c)^T A (x - c) over a box with A diagonal: the minimum is c clipped into the box, coordinate by
    coordinate (the projection of c in the metric of a diagonal A)."""
    rng = np.random.default_rng(seed)
    P = int(rng.integers(1, 7))
    c, w = rng.uniform(-2, 2, P), rng.uniform(0.1, 10, P)
    lo, hi = -np.ones(P), np.ones(P)

    def f(x):
        return float(np.sum(w * (x - c) ** 2)), 2 * w * (x - c)

    x, value, finite, evaluations, seen = run(f, rng.uniform(-1, 1, P), lo, hi)
    assert finite
    np.testing.assert_allclose(x, np.clip(c, lo, hi), atol=1e-7)
    assert value == pytest.approx(f(np.clip(c, lo, hi))[0], abs=1e-10)
    assert np.all((seen >= lo) & (seen <= hi))  # every evaluated point lies inside the box
    assert evaluations < 100


@pytest.mark.parametrize("start", [(-1.2, 1.0), (0.5, -0.5), (1.5, 1.9)])
def test_rosenbrock_reaches_the_minimum_scipy_finds(start):
    lo, hi = np.array([-2.0, -2.0]), np.array([2.0, 2.0])
    x, value, finite, _, _ = run(lambda x: (rosen(x), rosen_der(x)), start, lo, hi)
    reference = minimize(rosen, start, jac=rosen_der, method="L-BFGS-B", bounds=np.c_[lo, hi])
    assert finite
    np.testing.assert_allclose(x, [1.0, 1.0], atol=1e-5)
    np.testing.assert_allclose(x, reference.x, atol=1e-5)
    assert value <= reference.fun + 1e-10


def test_rosenbrock_with_its_minimum_outside_the_box_ends_on_the_bound_as_scipy():
    lo, hi = np.array([-2.0, -2.0]), np.array([0.5, 2.0])
    x, value, _, _, _ = run(lambda x: (rosen(x), rosen_der(x)), (-1.0, 1.5), lo, hi)
    reference = minimize(rosen, (-1.0, 1.5), jac=rosen_der, method="L-BFGS-B", bounds=np.c_[lo, hi])
    np.testing.assert_allclose(x, reference.x, atol=1e-6)
    assert x[0] == 0.5
    assert value == pytest.approx(reference.fun, rel=1e-8)


def test_a_start_where_the_objective_fails_returns_it_unaccepted():
    lo, hi = -np.ones(2), np.ones(2)
    x, value, finite, evaluations, _ = run(lambda x: (np.inf, np.zeros(2)), (3.0, 0.2), lo, hi)
    assert not finite and value == np.inf and evaluations == 1
    np.testing.assert_array_equal(x, [1.0, 0.2])  # the start clipped into the box


def test_failing_points_are_never_accepted_and_the_caller_may_stop_early():
    """A wall of inf (a failed objective) at x[0] > 0.3 on the way to the minimum at (1, 0): the result stays
    on the finite side; and leaving the loop after k evaluations leaves the last accepted point."""
    lo, hi = -np.ones(2), np.ones(2)

    def f(x):
        if x[0] > 0.3:
            return np.inf, np.zeros(2)
        return float((x[0] - 1) ** 2 + x[1] ** 2), np.array([2 * (x[0] - 1), 2 * x[1]])

    x, value, finite, _, _ = run(f, (-0.8, 0.6), lo, hi)
    assert finite and x[0] <= 0.3 and value == pytest.approx(f(x)[0])
    assert value < f(np.array([-0.8, 0.6]))[0]

    P = 2
    x_eval, v, g, x_out, status = np.empty(P), np.empty(1), np.empty(P), np.empty(P), np.empty(2)
    values = []
    start = np.array([-0.8, 0.6])
    for k, _ in enumerate(projected_quasi_newton(start, lo, hi, 0.0, 0.0, 100, x_eval, v, g, x_out, status)):
        if k == 3:
            break
        v[0], g[:] = f(x_eval)
        values.append(v[0])
    assert status[0] in values and status[0] == f(x_out)[0]  # an evaluated point, and its value
