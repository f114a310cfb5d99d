"""bench/peers.py's test functions, the [-1, 1]^d mapping and the BOA wrapper, without the peers installed."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import minimize

from mboa.bench.peers import (
    PROBLEMS,
    BoaMethod,
    branin,
    from_domain,
    hartmann6,
    levy,
    paired_constant_table,
    read_task_csv,
    run_regret_one,
    simple_regret,
    to_domain,
    write_task_csv,
)


def test_branin_has_its_three_minimizers_and_nothing_lower_on_a_grid():
    problem = PROBLEMS["branin"]
    np.testing.assert_allclose(branin(problem.minimizers), 0.397887, atol=1e-6)
    for x in problem.minimizers:
        assert np.all((x >= problem.lower) & (x <= problem.upper))
    g1, g2 = np.meshgrid(np.linspace(-5, 10, 301), np.linspace(0, 15, 301))
    assert branin(np.stack([g1, g2], axis=-1)).min() >= problem.minimum - 1e-9


def test_hartmann6_minimum_and_minimizer_to_1e_4():
    problem = PROBLEMS["hartmann6"]
    x_star = problem.minimizers[0]
    assert hartmann6(x_star) == pytest.approx(-3.32237, abs=1e-4)
    assert problem.minimum == pytest.approx(-3.32237, abs=1e-5)
    local = minimize(hartmann6, x_star, method="L-BFGS-B", bounds=[(0, 1)] * 6, options={"ftol": 1e-14})
    np.testing.assert_allclose(local.x, x_star, atol=1e-4)
    assert local.fun >= problem.minimum - 1e-9
    rng = np.random.default_rng(0)
    assert hartmann6(rng.uniform(0, 1, (20000, 6))).min() > problem.minimum


def test_levy_is_zero_at_ones_and_positive_elsewhere():
    problem = PROBLEMS["levy8"]
    assert problem.dim == 8 and levy(np.ones(8)) == pytest.approx(0.0, abs=1e-12)
    X = np.random.default_rng(1).uniform(-10, 10, (5000, 8))
    assert levy(X).min() > 0
    assert levy(X).shape == (5000,)


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_the_unit_box_maps_onto_the_domain_and_back(name):
    problem = PROBLEMS[name]
    np.testing.assert_allclose(to_domain(-np.ones(problem.dim), problem.lower, problem.upper), problem.lower)
    np.testing.assert_allclose(to_domain(np.ones(problem.dim), problem.lower, problem.upper), problem.upper)
    np.testing.assert_allclose(
        to_domain(np.zeros(problem.dim), problem.lower, problem.upper), (problem.lower + problem.upper) / 2
    )
    u = np.random.default_rng(2).uniform(-1, 1, (10, problem.dim))
    back = from_domain(to_domain(u, problem.lower, problem.upper), problem.lower, problem.upper)
    np.testing.assert_allclose(back, u)
    for x in problem.minimizers:
        assert np.all(np.abs(from_domain(x, problem.lower, problem.upper)) <= 1)


def test_the_boa_wrapper_maximizes_the_negated_function_in_the_domain():
    problem = PROBLEMS["branin"]
    values = run_regret_one("boa", problem, seed=0, trials=3, kernel="se")
    method = BoaMethod(problem.lower, problem.upper, seed=3)
    seen = []
    for _ in range(20):
        x = method.suggest()
        assert np.all((x >= problem.lower - 1e-12) & (x <= problem.upper + 1e-12))
        seen.append(problem(x))
        method.told(x, seen[-1])
    theta, best = method.optimizer.best()
    assert best == pytest.approx(-min(seen)), "the optimizer is told -f"
    assert problem(to_domain(theta, problem.lower, problem.upper)) == pytest.approx(min(seen))
    # Twenty trials of EI do better than the first random theta on Branin: below 5 of regret (BOA's median
    # over 10 seeds is 0.23 at 20 trials, its 75th percentile 1.6, docs/results/peers_boa_regret.md; at 12
    # trials this seed's 6.9 was above it, the fit having ended on another maximum of eq. 15 at 3 trials).
    assert min(seen) < seen[0] and min(seen) - problem.minimum < 5
    assert len(values) == 3 and np.all(np.diff(simple_regret(values, problem.minimum)) <= 0)


def test_preloaded_points_are_observed_as_negated_values():
    problem = PROBLEMS["hartmann6"]
    X = to_domain(np.random.default_rng(4).uniform(-1, 1, (5, 6)), problem.lower, problem.upper)
    y = hartmann6(X)
    method = BoaMethod(problem.lower, problem.upper, seed=0)
    method.preload(X, y)
    theta, best = method.optimizer.best()
    assert method.optimizer.n_complete == 5 and best == pytest.approx(-y.min())
    np.testing.assert_allclose(to_domain(theta, problem.lower, problem.upper), X[np.argmin(y)])


def test_help_and_import_need_none_of_the_peers():
    code = (
        "import sys, mboa.bench.peers; "
        "assert not {'optuna', 'torch', 'skopt'} & set(sys.modules), sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    shown = subprocess.run(
        [sys.executable, "-m", "mboa.bench.peers", "--help"], capture_output=True, text=True, timeout=120
    )
    assert shown.returncode == 0, shown.stderr
    assert "--part" in shown.stdout and "--seeds" in shown.stdout


def test_the_paired_constant_table_is_the_paired_t_interval_of_a_tasks_csv(tmp_path):
    """write_task_csv then read_task_csv gives the returns back; the table pairs boa-constant with boa by
    seed: their mean returns and the mean difference with its 95% t interval (scipy), to the printed digits."""
    from scipy import stats

    rng = np.random.default_rng(0)
    seeds, methods = [0, 1, 2, 3], ["boa", "boa-constant", "optuna"]
    results = {("acrobot", m, s): list(rng.normal(-300, 50, 6)) for m in methods for s in seeds}
    back, tasks, read_methods, read_seeds = read_task_csv(
        write_task_csv(results, ["acrobot"], methods, seeds, tmp_path)
    )
    assert (tasks, read_methods, read_seeds) == (["acrobot"], methods, seeds)
    for key, returns in results.items():
        np.testing.assert_allclose(back[key], returns, rtol=1e-5)
    table = paired_constant_table(back, tasks, read_methods, read_seeds)
    a = np.array([np.mean(back[("acrobot", "boa-constant", s)]) for s in seeds])
    b = np.array([np.mean(back[("acrobot", "boa", s)]) for s in seeds])
    low, high = stats.t.interval(0.95, len(seeds) - 1, loc=np.mean(a - b), scale=stats.sem(a - b))
    difference = f"{np.mean(a - b):+.1f} ({low:+.1f}, {high:+.1f})"
    row = f"| acrobot | boa-constant - boa | {a.mean():.1f} | {b.mean():.1f} | {difference} |"
    assert table.splitlines()[-1] == row
    assert len(table.splitlines()) == 5  # the caption, a blank line, the header, its rule, one pair
    assert paired_constant_table(back, tasks, ["boa", "optuna"], read_seeds) == ""
