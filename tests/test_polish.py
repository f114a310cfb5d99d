"""The local polish of the acquisition (service/optimizer/polish.py) and its use in ``Optimizer._acquire``.

Every claim is checked against an independent computation: the objective recomputed at the returned point,
DIRECT run on its own, the acquisition (log EI, eq. 5-6) recomputed from the GP posterior (eq. 12-13).
"""

from __future__ import annotations

import numpy as np
import pytest

from mboa.client.schema import AcquisitionSpec, StudySpec
from mboa.service.optimizer import Optimizer, acquisition_kernel
from mboa.service.optimizer.acquisition import log_expected_improvement
from mboa.service.optimizer.direct import direct_minimize
from mboa.service.optimizer.gp import GPPosterior, Hyperparameters
from mboa.service.optimizer.polish import polish_minimize, polish_starts


def box(d: int) -> np.ndarray:
    return np.tile([-1.0, 1.0], (d, 1))


class Counted:
    """A batch objective that records the size of every call."""

    def __init__(self, f):
        self.f, self.calls = f, []

    def __call__(self, points: np.ndarray) -> np.ndarray:
        assert points.ndim == 2
        self.calls.append(len(points))
        return self.f(points)


def quadratic(centre: np.ndarray, weights: np.ndarray):
    return lambda X: np.sum(weights * (X - centre) ** 2, axis=1)


def random_objective(rng: np.random.Generator, d: int, kind: str):
    """A batch objective to minimize over [-1, 1]^d, and a pointwise (scalar) copy of it."""
    if kind == "gp":  # minus log EI of a random GP posterior, as Optimizer._acquire minimizes it
        n = int(rng.integers(3, 25))
        X = rng.uniform(-1, 1, (n, d))
        y = np.sin(3 * X @ rng.normal(size=d)) + 0.1 * rng.normal(size=n)
        hp = Hyperparameters(
            float(rng.uniform(0.3, 3)), rng.uniform(0.1, 1.0, d), float(10 ** rng.uniform(-6, -1))
        )
        posterior = GPPosterior(X, y, None, hp, 0.0)
        best = float(y.max())

        def f(P):
            mean, var = posterior.predict(P)
            return -log_expected_improvement(mean, var, best)

        return f, lambda x: float(f(x[None])[0])
    if kind == "smooth":
        c, w = rng.uniform(-1.5, 1.5, d), rng.uniform(0.2, 5, d)
        a = rng.normal(size=d)

        def f(P):
            return np.sum(w * (P - c) ** 2, axis=1) + 0.3 * np.cos(4 * P @ a)

        return f, lambda x: float(np.sum(w * (x - c) ** 2) + 0.3 * np.cos(4 * x @ a))
    if kind == "jumps":  # piecewise, as MBOA's m(theta) is where a termination step changes
        c, w = rng.uniform(-1, 1, d), rng.uniform(0.2, 5, d)

        def f(P):
            return np.sum(w * (P - c) ** 2, axis=1) + 0.2 * np.floor(5 * P[:, 0]) + 0.1 * np.sign(P[:, -1])

        return f, lambda x: float(np.sum(w * (x - c) ** 2) + 0.2 * np.floor(5 * x[0]) + 0.1 * np.sign(x[-1]))
    if kind == "corner":  # the minimum at a corner of the box
        c = np.sign(rng.normal(size=d)) * rng.uniform(1.2, 3, d)

        def f(P):
            return np.sum((P - c) ** 2, axis=1)

        return f, lambda x: float(np.sum((x - c) ** 2))
    raise ValueError(kind)


@pytest.mark.parametrize("kind", ["gp", "smooth", "jumps", "corner"])
@pytest.mark.parametrize("seed", range(12))
def test_the_polish_is_never_worse_than_direct_and_its_value_is_the_objective_there(kind, seed):
    rng = np.random.default_rng([seed, len(kind)])
    d = int(rng.integers(1, 5))
    f, pointwise = random_objective(rng, d, kind)
    direct = direct_minimize(f, box(d), int(rng.integers(2 * d + 1, 120)))
    polished = polish_minimize(f, box(d), direct.points, direct.values, int(rng.integers(0, 400)))
    direct_best = float(np.min(direct.values))
    assert polished.fun <= direct_best
    # (the GP's batch prediction and a one-point one may differ in the last bit: BLAS sums in another order)
    assert polished.fun == pytest.approx(pointwise(polished.x), rel=1e-13, abs=1e-13)
    assert np.all(np.abs(polished.x) <= 1.0)
    if polished.improved:
        assert polished.fun < direct_best
    else:
        np.testing.assert_array_equal(polished.x, direct.points[np.argmin(direct.values)])


def test_a_corner_optimum_is_reached_from_inside_the_box():
    c = np.array([1.4, -2.0, 1.1])
    f = quadratic(c, np.ones(3))
    direct = direct_minimize(f, box(3), 60)
    polished = polish_minimize(f, box(3), direct.points, direct.values, 300)
    np.testing.assert_allclose(polished.x, np.clip(c, -1, 1), atol=1e-9)
    assert np.all(np.abs(polished.x) <= 1.0)


def test_non_finite_values_end_a_start_and_are_never_the_result():
    c = np.array([0.41, -0.33])

    def f(P):
        out = np.sum((P - c) ** 2, axis=1)
        return np.where(P[:, 0] > 0.4, np.nan, out)  # the minimum sits on the edge of a NaN region

    direct = direct_minimize(f, box(2), 100)
    polished = polish_minimize(f, box(2), direct.points, direct.values, 400)
    assert np.isfinite(polished.fun) and polished.fun <= np.nanmin(direct.values)
    assert polished.fun == f(polished.x[None])[0]


def test_a_quadratic_with_an_off_grid_minimum_is_reached_where_direct_alone_stops_short():
    centre = np.array([0.1234567, -0.4567891, 0.7777771, -0.3141593])
    weights = np.array([1.0, 2.0, 3.0, 0.5])
    f = quadratic(centre, weights)
    direct = direct_minimize(f, box(4), 400)
    assert np.abs(direct.x - centre).max() > 1e-5, "DIRECT alone should stop on its ternary grid"
    polished = polish_minimize(f, box(4), direct.points, direct.values, 400)
    assert polished.improved
    assert np.abs(polished.x - centre).max() < 1e-6
    assert polished.fun < 1e-10


@pytest.mark.parametrize("budget", [0, 3, 4, 5, 37, 200])
def test_the_budget_of_points_is_never_exceeded_and_every_gradient_is_one_call(budget):
    d = 4
    f = Counted(quadratic(np.array([0.3, -0.2, 0.55, 0.01]), np.array([1.0, 30.0, 0.3, 2.0])))
    direct = direct_minimize(f.f, box(d), 100)
    polished = polish_minimize(f, box(d), direct.points, direct.values, budget)
    assert sum(f.calls) == polished.n_evaluations <= budget
    assert len(f.calls) == polished.n_calls
    assert all(size == d + 1 for size in f.calls), "each call: the centre and one point per coordinate"
    if budget < d + 1:
        assert f.calls == [] and not polished.improved


def test_the_starts_are_the_best_distinct_points_apart_from_one_another():
    points = np.array([[0.0, 0.0], [0.01, 0.0], [0.5, 0.5], [0.5, 0.5], [-0.9, 0.2], [0.3, -0.3]])
    values = np.array([1.0, 0.5, 2.0, 0.7, np.nan, 3.0])
    width = np.array([2.0, 2.0])
    # by value: 1 (0.5), 3 (0.7), 0 (1.0, within 0.05 * 2 of point 1), 2 (a copy of 3), 5; 4 is NaN
    np.testing.assert_array_equal(polish_starts(points, values, 3, 0.05, width), [1, 3, 5])
    np.testing.assert_array_equal(polish_starts(points, values, 3, 0.0, width), [1, 3, 0])
    np.testing.assert_array_equal(polish_starts(points, values, 10, 0.0, width), [1, 3, 0, 5])


def two_basins(P: np.ndarray) -> np.ndarray:
    """A shallow basin at (-0.6, -0.6) (minimum 0.5) and a deep one at (0.62, 0.58) (minimum 0)."""
    shallow = 0.5 + np.sum((P - np.array([-0.6, -0.6])) ** 2, axis=1)
    deep = 3.0 * np.sum((P - np.array([0.62, 0.58])) ** 2, axis=1)
    return np.minimum(shallow, deep)


def test_an_extra_start_reaches_the_basin_that_no_direct_point_leads_to():
    points = np.array([[-0.5, -0.5], [-0.7, -0.4]])  # DIRECT's points, both in the shallow basin
    values = two_basins(points)
    alone = polish_minimize(two_basins, box(2), points, values, 200)
    assert np.abs(alone.x - [-0.6, -0.6]).max() < 1e-5  # the shallow basin's minimum
    extra = polish_minimize(two_basins, box(2), points, values, 200, extra_starts=np.array([[0.4, 0.3]]))
    assert extra.n_starts == 3
    assert np.abs(extra.x - [0.62, 0.58]).max() < 1e-5 and extra.fun < 1e-9
    assert extra.fun == two_basins(extra.x[None])[0]


def test_an_extra_start_outside_the_box_is_clipped_into_it():
    seen = Counted(quadratic(np.array([1.3, 0.2]), np.ones(2)))
    points = np.array([[-0.5, -0.5]])
    polished = polish_minimize(
        seen, box(2), points, seen.f(points), 60, n_starts=0, extra_starts=[[3.0, 0.2]]
    )
    assert polished.n_starts == 1 and seen.calls  # only the extra start, from the box's face
    np.testing.assert_allclose(polished.x, [1.0, 0.2], atol=1e-9)


@pytest.mark.parametrize("seed", range(8))
def test_no_polished_point_is_within_the_avoid_distance_of_an_avoided_point(seed):
    rng = np.random.default_rng([seed, 77])
    d = int(rng.integers(1, 4))
    centre = rng.uniform(-0.8, 0.8, d)
    f = quadratic(centre, rng.uniform(0.5, 3, d))
    direct = direct_minimize(f, box(d), 60)
    avoid = np.vstack([centre, rng.uniform(-1, 1, (3, d))])  # the minimum itself is avoided
    distance = float(10 ** rng.uniform(-4, -1))
    polished = polish_minimize(
        f,
        box(d),
        direct.points,
        direct.values,
        300,
        extra_starts=centre[None],
        avoid=avoid,
        avoid_distance=distance,
    )
    assert polished.fun <= np.min(direct.values)
    if polished.improved:  # a polished point: never the avoided minimum, nor anything that near it
        assert np.abs(avoid - polished.x).max(axis=1).min() > distance
        assert polished.fun == f(polished.x[None])[0]
    else:
        np.testing.assert_array_equal(polished.x, direct.points[np.argmin(direct.values)])
    # the same search with nothing avoided reaches the minimum
    free = polish_minimize(f, box(d), direct.points, direct.values, 300, extra_starts=centre[None])
    assert free.fun <= polished.fun and np.abs(free.x - centre).max() < 1e-6


# -- the optimizer -----------------------------------------------------------------------------------------
def black_box_spec(d: int, seed: int = 0, **acquisition) -> StudySpec:
    """A BOA study of a d-parameter black box (no model)."""
    return StudySpec.model_validate(
        {
            "name": "polish",
            "algorithm": "boa",
            "seed": seed,
            "policy": {
                "family": "linear_gaussian",
                "observation_size": d,
                "features": [f"s[{i}]" for i in range(d)],
                "action_low": [-1.0],
                "action_high": [1.0],
            },
            "acquisition": {"budget": 100, **acquisition},
            "initial_design": {"n_random": 1},
        }
    )


def smooth_return(theta: np.ndarray) -> float:
    return float(-np.sum((theta - np.array([0.31, -0.52, 0.17])[: len(theta)]) ** 2) + np.sin(3 * theta[0]))


def told(spec: StudySpec, n: int, noise: float = 0.05, seed: int = 0) -> Optimizer:
    """An optimizer that asked and was told n trials of a noisy smooth return."""
    optimizer, rng = Optimizer(spec), np.random.default_rng(seed)
    for _ in range(n):
        s = optimizer.ask()
        optimizer.tell(s.key, smooth_return(s.theta) + noise * rng.normal())
    return optimizer


def replay(spec: StudySpec, source: Optimizer) -> Optimizer:
    """A new optimizer of ``spec`` holding exactly the completed trials of ``source``."""
    optimizer = Optimizer(spec)
    for observation in source._observations:
        optimizer.observe(observation.theta, observation.value, observation.episode)
    return optimizer


def test_a_spec_stored_before_the_polish_loads_with_the_polish_on():
    old = black_box_spec(3).model_dump(mode="json")
    del old["acquisition"]["polish"], old["acquisition"]["polish_budget"]
    spec = StudySpec.model_validate(old)
    assert spec.acquisition.polish is True and spec.acquisition.polish_budget is None
    assert AcquisitionSpec().polish is True


@pytest.mark.parametrize("n", [4, 12])
def test_the_polished_proposal_has_at_least_directs_acquisition_recomputed_from_the_posterior(n):
    off = told(black_box_spec(3, polish=False), n)
    on = replay(black_box_spec(3), off)
    np.testing.assert_array_equal(on.data_version().X, off.data_version().X)  # the same trials told
    with_polish, without = on.ask(), off.ask()
    data = on.data_version()  # no running trial: the posterior of the completed trials is the ask's
    best = float(data.y.max())
    mean, var = data.posterior.predict(np.vstack([with_polish.theta, without.theta]))
    recomputed = log_expected_improvement(mean, var, best)
    assert recomputed[0] == pytest.approx(with_polish.info.acquisition, rel=1e-12, abs=1e-12)
    assert recomputed[1] == pytest.approx(without.info.acquisition, rel=1e-12, abs=1e-12)
    assert recomputed[0] >= recomputed[1]
    assert with_polish.info.polish_evaluations > 0 and without.info.polish_evaluations == 0
    assert without.info.polish_improved is None
    assert with_polish.info.polish_improved == (recomputed[0] > recomputed[1])


def test_with_running_trials_the_polished_proposal_beats_directs_under_the_believer_posterior():
    spec, spec_off = black_box_spec(3), black_box_spec(3, polish=False)
    off = told(spec_off, 8)
    on = replay(spec, off)
    for _ in range(2):  # running trials, the same in both (the polish-off thetas made running in both)
        s = off.ask()
        on.add_running(s.key, s.theta)
    with_polish, without = on.ask(), off.ask()
    data = on.data_version()
    running = np.array(list(on.running.values()))[:-1]  # the ask's running trials (before its own)
    believed, _ = data.posterior.predict(running)
    believer = GPPosterior(
        np.vstack([data.X, running]),
        np.concatenate([data.y, believed]),
        None,
        data.fit.hyperparameters,
        0.0,
        data.fit.constant,
    )
    mean, var = believer.predict(np.vstack([with_polish.theta, without.theta]))
    recomputed = log_expected_improvement(mean, var, float(data.y.max()))
    assert recomputed[0] == pytest.approx(with_polish.info.acquisition, rel=1e-12, abs=1e-12)
    assert recomputed[0] >= recomputed[1]
    assert np.abs(running - with_polish.theta).max(axis=1).min() > 1e-9


def test_asks_with_the_polish_are_deterministic_across_optimizers_snapshots_and_batches():
    spec = black_box_spec(3)
    first, second = told(spec, 10), told(spec, 10)
    a, b = first.snapshot().ask(), second.ask()
    np.testing.assert_array_equal(a.theta, b.theta)
    assert a.info.polish_improved
    # a restarted optimizer, given the same completed trials by observe(), asks the same theta
    np.testing.assert_array_equal(replay(spec, second).ask(b.key).theta, b.theta)
    # a batch equals the same asks one after another, running trials and polish included
    batch = first.snapshot().ask_batch([None] * 3)
    one_by_one = [first.ask() for _ in range(3)]
    np.testing.assert_array_equal([s.theta for s in batch], [s.theta for s in one_by_one])


def test_mboa_polishes_through_the_model_mean_memo_and_is_not_worse_than_direct():
    from mboa.client.policies import Policy
    from mboa.client.worker import run_episode
    from mboa.sims.cartpole import CartPoleEnv, preset

    def played(polish: bool) -> Optimizer:
        optimizer = Optimizer(preset(name="t", acquisition={"budget": 40, "polish": polish}))
        env, policy, rng = CartPoleEnv(), Policy(optimizer.spec.policy), np.random.default_rng(0)
        for _ in range(3):
            s = optimizer.ask()
            ret, trajectory = run_episode(env, policy, s.theta, rng, 200)
            optimizer.tell(s.key, ret, trajectory)
        return optimizer

    off = played(False)
    on = replay(preset(name="t", acquisition={"budget": 40, "polish": True}), off)
    np.testing.assert_array_equal(on.data_version().X, off.data_version().X)
    with_polish, without = on.ask(), off.ask()
    data = on.data_version()
    thetas = np.vstack([with_polish.theta, without.theta])
    m, _ = data.model_mean(thetas)
    mean, var = data.posterior.predict(thetas, m)
    recomputed = log_expected_improvement(mean, var, float(data.y.max()))
    assert recomputed[0] == pytest.approx(with_polish.info.acquisition, rel=1e-12, abs=1e-12)
    assert recomputed[0] >= recomputed[1] == pytest.approx(without.info.acquisition, rel=1e-12, abs=1e-12)
    # the same DIRECT points in both (the same data, no running trial); the polish's went into the memo too
    added = len(data.model_mean) - len(off.data_version().model_mean)
    assert 0 < added <= with_polish.info.polish_evaluations


def replayed_direct(optimizer: Optimizer):
    """The data version of ``optimizer``'s last ask (no running trial), minus its log EI as the optimizer
    evaluates it (the compiled form of predict and log EI), and DIRECT's search of that ask replayed from
    direct.py alone: the data version's base search, then the ask's own search warm-started from its
    rectangles."""
    spec, data = optimizer.spec, optimizer.data_version()
    best = float(data.y.max())

    def minus_log_ei(points):
        return acquisition_kernel.minus_acquisition(data.posterior, points, None, best, True)

    base_budget, refine_budget = optimizer._budget_split()
    assert refine_budget > 0
    d, biased = optimizer.d, spec.acquisition.locally_biased
    base = direct_minimize(minus_log_ei, box(d), base_budget, locally_biased=biased)
    result = direct_minimize(
        minus_log_ei,
        box(d),
        len(base.partition[0]) + refine_budget,
        locally_biased=biased,
        start=base.partition,
    )
    return data, minus_log_ei, result


def test_with_the_polish_off_the_proposal_is_directs_best_point_as_before():
    """The search _acquire made before the polish, replayed here from direct.py alone: the base search of
    the data version, then the ask's own search warm-started from its rectangles; the proposal is the
    first best of its points (a stable sort), bit for bit."""
    spec = black_box_spec(3, polish=False)
    optimizer = told(spec, 9)
    suggestion = optimizer.ask()
    _, _, result = replayed_direct(optimizer)
    first_best = int(np.argsort(result.values, kind="stable")[0])
    np.testing.assert_array_equal(suggestion.theta, result.points[first_best])
    assert suggestion.info.acquisition == -float(result.values[first_best])
    assert suggestion.info.polish_evaluations == 0 and suggestion.info.polish_improved is None


@pytest.mark.parametrize("n", [6, 15])
def test_the_polish_starts_from_the_incumbent_too_and_avoids_every_completed_theta(n):
    """The ask replayed from direct.py and polish.py alone: DIRECT's base and refining searches, then the
    polish from DIRECT's best points and from the completed theta of the highest posterior mean (eq. 12),
    no result within POLISH_AVOID_DISTANCE of a completed theta; the proposal bit for bit."""
    from mboa.service.optimizer.mboa import POLISH_AVOID_DISTANCE, POLISH_MARGIN, polish_budget

    spec = black_box_spec(3)
    optimizer = told(spec, n)
    suggestion = optimizer.ask()
    data, minus_log_ei, result = replayed_direct(optimizer)
    mean, _ = data.posterior.predict(data.X)
    incumbent = data.X[np.argmax(mean)]
    polished = polish_minimize(
        minus_log_ei,
        box(3),
        result.points,
        result.values,
        polish_budget(spec),
        extra_starts=incumbent[None],
        avoid=data.X,
        avoid_distance=POLISH_AVOID_DISTANCE,
    )
    assert polished.n_starts == 4  # DIRECT's best 3 distinct points and the incumbent
    direct_best = float(np.min(result.values))
    if polished.improved and polished.fun < direct_best - POLISH_MARGIN * max(1.0, abs(direct_best)):
        expected = polished.x
        assert np.abs(data.X - expected).max(axis=1).min() > POLISH_AVOID_DISTANCE
    else:
        expected = result.points[np.argsort(result.values, kind="stable")[0]]
    np.testing.assert_array_equal(suggestion.theta, expected)
    assert suggestion.info.polish_evaluations == polished.n_evaluations


def branin_return(theta: np.ndarray) -> float:
    """Minus Branin on [-5, 10] x [0, 15], from theta in [-1, 1]^2 (maximum -0.397887)."""
    x1, x2 = 7.5 * theta[0] + 2.5, 7.5 * theta[1] + 7.5
    b, c = 5.1 / (4 * np.pi**2), 5 / np.pi
    return -float((x2 - b * x1**2 + c * x1 - 6) ** 2 + 10 * (1 - 1 / (8 * np.pi)) * np.cos(x1) + 10)


def repeated_completed_thetas(polish: bool, n: int) -> list:
    """The proposals of a noisy-Branin BOA study (acquisition budget 100) bit-identical to an earlier
    completed theta, each with the log EI (eq. 5-6) of its ask as a function of theta."""
    optimizer, rng = Optimizer(black_box_spec(2, polish=polish)), np.random.default_rng(1)
    seen, repeats = set(), []
    for _ in range(n):
        s = optimizer.ask()
        if s.theta.tobytes() in seen:  # no running trial: the posterior of the completed trials is the ask's
            data = optimizer.data_version()
            posterior, best = data.posterior, float(data.y.max())

            def log_ei(x, posterior=posterior, best=best):
                return float(log_expected_improvement(*posterior.predict(x[None]), best)[0])

            repeats.append((s, log_ei))
        optimizer.tell(s.key, branin_return(s.theta) + rng.normal())
        seen.add(s.theta.tobytes())
    return repeats


def test_with_the_polish_a_completed_theta_is_proposed_again_only_where_the_acquisition_prefers_it():
    """Without the polish every proposal is a centre of DIRECT's ternary grid, and the grid gives the same
    centres again: 20 of these 120 proposals with the polish off (measured, not asserted). With the polish,
    a proposal repeats a completed theta only where the acquisition's local maximum lies within
    POLISH_AVOID_DISTANCE of it, so that the better point is that policy again: L-BFGS-B (scipy, on the
    ask's log EI) from the repeated theta ends that near it. Here once: the 36th ask, whose local maximum is
    6.4e-4 from the completed theta DIRECT evaluated."""
    from scipy.optimize import minimize

    from mboa.service.optimizer.mboa import POLISH_AVOID_DISTANCE

    repeats = repeated_completed_thetas(True, 120)
    assert len(repeats) <= 2
    for s, log_ei in repeats:
        assert s.info.source == "acquisition"
        assert log_ei(s.theta) == pytest.approx(s.info.acquisition, rel=1e-9, abs=1e-12)
        local = minimize(lambda x, f=log_ei: -f(x), s.theta, method="L-BFGS-B", bounds=box(2))
        assert -local.fun >= s.info.acquisition - 1e-9 * abs(s.info.acquisition)
        assert np.abs(local.x - s.theta).max() <= POLISH_AVOID_DISTANCE, (s.theta, local.x)
