"""Tests for mboa.service.optimizer.direct: DIRECT / DIRECT-L with one batched objective call per iteration.

The reference is :func:`scipy.optimize.direct` (Gablonsky's DIRECT 2.0.4 C code), run with the same
budget, ``eps`` and variant. scipy overruns ``maxfun`` by up to one iteration (its ``nfev`` can exceed
the budget ``B``), so it is compared with our optimizer twice, both times at equal numbers of evaluations:

* ours with ``max_evaluations=B`` against the best value among scipy's first ``B`` evaluations;
* ours with ``max_evaluations=scipy.nfev`` against scipy's returned minimum.

Ours must be equal or better in both comparisons.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import direct as scipy_direct

from mboa.bench.peers import hartmann6
from mboa.service.optimizer.direct import DirectResult, direct_minimize

# ----------------------------------------------------------------------------------------------------------
# Test functions, vectorized over rows: (k, d) -> (k,)
# ----------------------------------------------------------------------------------------------------------


def branin(X: np.ndarray) -> np.ndarray:
    x, y = X[:, 0], X[:, 1]
    b, c, t = 5.1 / (4 * np.pi**2), 5 / np.pi, 1 / (8 * np.pi)
    return (y - b * x**2 + c * x - 6) ** 2 + 10 * (1 - t) * np.cos(x) + 10


SPHERE_OPTIMUM = np.array([0.3, -0.55, 0.71, -0.2])


def shifted_sphere(X: np.ndarray) -> np.ndarray:
    return np.sum((X - SPHERE_OPTIMUM) ** 2, axis=1)


PROBLEMS = {
    "branin": (branin, [[-5.0, 10.0], [0.0, 15.0]], 0.397887),
    "hartmann6": (hartmann6, [[0.0, 1.0]] * 6, -3.32237),
    "shifted_sphere": (shifted_sphere, [[-1.0, 1.0]] * 4, 0.0),
}
VARIANTS = pytest.mark.parametrize("locally_biased", [True, False], ids=["DIRECT-L", "DIRECT"])


def run_scipy(name: str, budget: int, locally_biased: bool):
    """scipy.optimize.direct on a problem; returns (result, values in evaluation order, points)."""
    func, bounds, _ = PROBLEMS[name]
    values: list[float] = []
    points: list[np.ndarray] = []

    def scalar(x):
        x = np.asarray(x, dtype=float)
        points.append(x)
        values.append(float(func(x[None, :])[0]))
        return values[-1]

    res = scipy_direct(
        scalar, bounds, maxfun=budget, maxiter=100_000, locally_biased=locally_biased, eps=1e-4
    )
    assert res.nfev == len(values), f"scipy reported nfev={res.nfev} but evaluated {len(values)} points"
    return res, np.array(values), np.array(points)


# ----------------------------------------------------------------------------------------------------------
# Quality against scipy.optimize.direct
# ----------------------------------------------------------------------------------------------------------

CASES = [
    ("branin", 200),
    ("branin", 500),
    ("hartmann6", 200),
    ("hartmann6", 500),
    ("hartmann6", 1000),
    ("shifted_sphere", 200),
    ("shifted_sphere", 500),
    ("shifted_sphere", 1000),
]


@VARIANTS
@pytest.mark.parametrize(("name", "budget"), CASES)
def test_at_least_as_good_as_scipy_direct_within_the_same_budget(name, budget, locally_biased):
    func, bounds, f_star = PROBLEMS[name]
    res, scipy_values, _ = run_scipy(name, budget, locally_biased)
    scipy_gap_within_budget = float(np.min(scipy_values[:budget])) - f_star

    ours = direct_minimize(func, bounds, budget, locally_biased=locally_biased, eps=1e-4)
    assert ours.n_evaluations <= budget, f"used {ours.n_evaluations} evaluations with a budget of {budget}"
    our_gap = ours.fun - f_star
    assert our_gap <= max(scipy_gap_within_budget, 1e-6) + 1e-9, (
        f"{name}, B={budget}: our gap {our_gap:.3e} is worse than scipy's {scipy_gap_within_budget:.3e} "
        f"within its first {budget} evaluations (scipy used nfev={res.nfev} in total)"
    )

    # Same comparison, at scipy's real number of evaluations against its returned minimum.
    ours_at_nfev = direct_minimize(func, bounds, int(res.nfev), locally_biased=locally_biased, eps=1e-4)
    assert ours_at_nfev.fun - f_star <= max(res.fun - f_star, 1e-6) + 1e-9, (
        f"{name}, {res.nfev} evaluations: our gap {ours_at_nfev.fun - f_star:.3e} is worse than scipy's "
        f"final gap {res.fun - f_star:.3e}"
    )


@pytest.mark.parametrize(
    ("name", "locally_biased", "n_calls"),
    [("branin", True, 6), ("hartmann6", True, 19), ("branin", False, 5), ("hartmann6", False, 5)],
)
def test_first_iterations_sample_exactly_the_points_scipy_samples(name, locally_biased, n_calls):
    """The batched algorithm is DIRECT: iteration by iteration it samples the same points as scipy.

    Only the first few iterations are compared, because scipy's selection departs from the published rule
    later (see the module docstring of mboa.service.optimizer.direct).
    """
    func, bounds, _ = PROBLEMS[name]
    low, high = np.asarray(bounds).T
    calls: list[np.ndarray] = []

    def batch(X):
        calls.append(X.copy())
        return func(X)

    direct_minimize(batch, bounds, 300, locally_biased=locally_biased, max_iterations=n_calls)
    assert len(calls) == n_calls, f"expected {n_calls} calls, got {len(calls)}"
    _, _, scipy_points = run_scipy(name, 300, locally_biased)

    def as_set(points):
        return {tuple(row) for row in np.round((points - low) / (high - low), 9)}

    start = 0
    for i, X in enumerate(calls):
        scipy_batch = scipy_points[start : start + len(X)]
        assert as_set(X) == as_set(scipy_batch), f"iteration {i + 1} sampled different points than scipy"
        start += len(X)


# ----------------------------------------------------------------------------------------------------------
# Batching, budget, result consistency
# ----------------------------------------------------------------------------------------------------------


@VARIANTS
def test_objective_is_called_once_per_iteration_with_a_2d_batch(locally_biased):
    """The first call evaluates the centre together with the first division (merged, no separate call)."""
    d = 4
    calls: list[np.ndarray] = []

    def batch(X):
        calls.append(X)
        assert isinstance(X, np.ndarray) and X.ndim == 2 and X.shape[1] == d, f"got {type(X)} {np.shape(X)}"
        assert X.shape[0] >= 1, "objective called with an empty batch"
        return shifted_sphere(X)

    res = direct_minimize(batch, [[-1.0, 1.0]] * d, 500, locally_biased=locally_biased)
    assert len(calls) == res.n_iterations, f"{len(calls)} objective calls for {res.n_iterations} iterations"
    assert res.n_iterations > 10, f"only {res.n_iterations} iterations for 500 evaluations"
    assert calls[0].shape[0] == 1 + 2 * d, f"first batch has {calls[0].shape[0]} points, expected centre + 2d"
    np.testing.assert_array_equal(calls[0][0], np.zeros(d), err_msg="first point is not the box centre")
    assert sum(len(X) for X in calls) == res.n_evaluations, "points passed to the objective != n_evaluations"
    np.testing.assert_array_equal(
        np.vstack(calls), res.points, err_msg="result.points is not the evaluated points in order"
    )


@VARIANTS
@pytest.mark.parametrize("d", [1, 2, 4])
@pytest.mark.parametrize("budget", [1, 2, 3, 5, 7, 8, 9, 10, 13, 50, 101, 257])
def test_budget_is_never_exceeded(budget, d, locally_biased):
    evaluated = []

    def batch(X):
        evaluated.append(len(X))
        return shifted_sphere(np.hstack([X, np.zeros((len(X), 4 - d))]))

    res = direct_minimize(batch, [[-1.0, 1.0]] * d, budget, locally_biased=locally_biased)
    assert sum(evaluated) == res.n_evaluations, "n_evaluations does not count the points evaluated"
    assert res.n_evaluations <= budget, f"evaluated {res.n_evaluations} points with a budget of {budget}"
    if budget < 1 + 2 * d:
        assert res.n_evaluations == 1, f"with budget {budget} < 1 + 2d only the centre fits"
    else:
        # It stops only when no selected rectangle (cost <= 2d points) fits into what is left.
        assert res.n_evaluations > budget - 2 * d, f"stopped at {res.n_evaluations} of {budget} evaluations"


@VARIANTS
@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_result_is_consistent_with_the_objective(name, locally_biased):
    func, bounds, _ = PROBLEMS[name]
    low, high = np.asarray(bounds).T
    res = direct_minimize(func, bounds, 300, locally_biased=locally_biased)
    assert isinstance(res, DirectResult)
    d = len(bounds)
    assert res.x.shape == (d,), f"x has shape {res.x.shape}"
    assert np.all((res.x >= low) & (res.x <= high)), f"x={res.x} is outside the bounds"
    assert res.points.shape == (res.n_evaluations, d), f"points has shape {res.points.shape}"
    assert res.values.shape == (res.n_evaluations,), f"values has shape {res.values.shape}"
    assert np.all((res.points >= low) & (res.points <= high)), "an evaluated point is outside the bounds"
    assert res.fun == func(res.x[None, :])[0], "fun is not the objective value at x"
    np.testing.assert_array_equal(res.values, func(res.points), err_msg="values are not f(points)")
    assert res.fun == res.values.min(), "fun is not the lowest value evaluated"
    np.testing.assert_array_equal(res.x, res.points[np.argmin(res.values)], err_msg="x is not the argmin")
    assert len({tuple(p) for p in res.points}) == res.n_evaluations, "a point was evaluated twice"


@VARIANTS
def test_runs_are_deterministic(locally_biased):
    a = direct_minimize(hartmann6, [[0.0, 1.0]] * 6, 400, locally_biased=locally_biased)
    b = direct_minimize(hartmann6, [[0.0, 1.0]] * 6, 400, locally_biased=locally_biased)
    np.testing.assert_array_equal(a.points, b.points, err_msg="two identical runs sampled different points")
    assert a.fun == b.fun and a.n_iterations == b.n_iterations


def test_max_iterations_limits_the_number_of_objective_calls():
    calls = []

    def batch(X):
        calls.append(len(X))
        return shifted_sphere(X)

    res = direct_minimize(batch, [[-1.0, 1.0]] * 4, 10_000, max_iterations=7)
    assert res.n_iterations == 7 and len(calls) == 7, f"{res.n_iterations} iterations, {len(calls)} calls"


def test_non_finite_values_are_treated_as_worst_and_the_search_goes_on():
    def batch(X):
        f = shifted_sphere(X)
        f[X[:, 0] > 0.5] = np.nan
        f[X[:, 1] > 0.5] = np.inf
        f[X[:, 2] < -0.5] = -np.inf
        return f

    res = direct_minimize(batch, [[-1.0, 1.0]] * 4, 500)
    assert res.n_evaluations > 480, f"search stopped early at {res.n_evaluations} evaluations"
    assert np.any(np.isnan(res.values)) and np.any(np.isinf(res.values)), (
        "values should keep NaN/inf as given"
    )
    assert np.isfinite(res.fun), f"best value {res.fun} is not finite"
    assert res.fun == np.min(res.values[np.isfinite(res.values)]), "best is not the lowest finite value"
    assert res.fun < 1e-3, f"the optimum lies in the finite region but only {res.fun:.3e} was reached"


def test_all_non_finite_values_still_return_a_result():
    res = direct_minimize(lambda X: np.full(len(X), np.nan), [[-1.0, 1.0]] * 2, 40)
    assert res.n_evaluations <= 40 and res.n_evaluations > 36, f"{res.n_evaluations} evaluations"
    assert np.isnan(res.fun), "with only NaN values the returned value should be NaN"
    np.testing.assert_array_equal(res.x, [0.0, 0.0], err_msg="with no finite value x should be the centre")


# ----------------------------------------------------------------------------------------------------------
# The compiled kernel (direct_kernel.py) against the numpy form of the same steps
# ----------------------------------------------------------------------------------------------------------


def _random_objective(seed: int, d: int, ties: bool):
    """A random smooth multimodal function of the unit box, with rounded values when ``ties`` (many equal
    values, which the selection's tie rules decide), and a NaN / inf region on some seeds."""
    rng = np.random.default_rng(seed)
    centres, weights = rng.uniform(-1, 1, (4, d)), rng.uniform(0.5, 2.0, 4)
    bad = seed % 3 == 0

    def f(X: np.ndarray) -> np.ndarray:
        sq = ((X[:, None, :] - centres[None]) ** 2).sum(axis=2)
        value = -(weights * np.exp(-3.0 * sq)).sum(axis=1) + 0.05 * np.sin(7 * X).sum(axis=1)
        if ties:
            value = np.round(value, 1)
        if bad:
            value[X[:, 0] > 0.8] = np.nan
            value[X[:, -1] < -0.9] = np.inf
        return value

    return f


def _same_search(a: DirectResult, b: DirectResult) -> None:
    np.testing.assert_array_equal(a.points, b.points, err_msg="the compiled search sampled other points")
    np.testing.assert_array_equal(a.values, b.values)
    np.testing.assert_array_equal(a.partition[0], b.partition[0])
    np.testing.assert_array_equal(a.partition[1], b.partition[1], err_msg="other rectangles")
    assert (a.n_iterations, a.n_evaluations) == (b.n_iterations, b.n_evaluations)


@VARIANTS
@pytest.mark.parametrize("seed", range(12))
def test_the_compiled_steps_make_the_numpy_search_bit_for_bit(seed, locally_biased):
    """Random objectives in 1-8 dimensions, with ties, NaN and inf, budgets that end mid-iteration, a
    max_iterations cut and a warm start from the partition of another objective's search."""
    rng = np.random.default_rng(seed)
    d = int(rng.integers(1, 9))
    f = _random_objective(seed, d, ties=seed % 2 == 1)
    bounds = np.column_stack([-np.ones(d), rng.uniform(0.5, 2.0, d)])
    budget = int(rng.integers(2 * d + 2, 700))
    runs = {c: direct_minimize(f, bounds, budget, locally_biased=locally_biased, compiled=c) for c in (0, 1)}
    _same_search(runs[0], runs[1])
    cut = {
        c: direct_minimize(f, bounds, 10_000, max_iterations=9, locally_biased=locally_biased, compiled=c)
        for c in (0, 1)
    }
    _same_search(cut[0], cut[1])
    g = _random_objective(seed + 100, d, ties=False)
    warm = {
        c: direct_minimize(
            g, bounds, budget + 150, locally_biased=locally_biased, start=runs[1].partition, compiled=c
        )
        for c in (0, 1)
    }
    _same_search(warm[0], warm[1])


# ----------------------------------------------------------------------------------------------------------
# Input validation
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("bounds", "match"),
    [
        ([0.0, 1.0], "shape"),
        ([[0.0, 1.0, 2.0]], "shape"),
        (np.zeros((0, 2)), "shape"),
        ([[1.0, 0.0]], "low < high"),
        ([[0.0, 1.0], [2.0, 2.0]], "low < high"),
        ([[0.0, np.inf]], "finite"),
        ([[np.nan, 1.0]], "finite"),
        ([["a", "b"]], "bounds"),
    ],
)
def test_bad_bounds_raise_value_error(bounds, match):
    with pytest.raises(ValueError, match=match):
        direct_minimize(shifted_sphere, bounds, 10)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"max_evaluations": 0}, "max_evaluations"),
        ({"max_evaluations": -5}, "max_evaluations"),
        ({"max_evaluations": 10.5}, "max_evaluations"),
        ({"max_evaluations": True}, "max_evaluations"),
        ({"max_evaluations": 10, "eps": -1e-4}, "eps"),
        ({"max_evaluations": 10, "eps": float("nan")}, "eps"),
        ({"max_evaluations": 10, "max_iterations": 0}, "max_iterations"),
        ({"max_evaluations": 10, "max_iterations": 2.0}, "max_iterations"),
    ],
)
def test_bad_budget_or_parameters_raise_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        direct_minimize(shifted_sphere, [[-1.0, 1.0]] * 4, **kwargs)


def test_objective_returning_the_wrong_number_of_values_raises_value_error():
    with pytest.raises(ValueError, match="objective_batch returned"):
        direct_minimize(lambda X: np.zeros(len(X) + 1), [[-1.0, 1.0]] * 2, 20)
