"""bench/peers.py's test functions (bench/functions.py), the [-1, 1]^d mapping, the BOA wrapper, the regret
suite's tables, verdict and reuse of runs, without the peers installed."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import minimize

from mboa.bench import functions, peers
from mboa.bench.functions import HALVES, SUITE, problems_of_half
from mboa.bench.peers import (
    PROBLEMS,
    BoaMethod,
    branin,
    from_domain,
    hartmann6,
    levy,
    paired_constant_table,
    read_regret_runs,
    read_task_csv,
    regret_tables,
    regret_verdict,
    run_regret_one,
    simple_regret,
    to_domain,
    write_regret_csv,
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


@pytest.mark.parametrize("name", sorted(SUITE))
def test_the_unit_box_maps_onto_the_domain_and_back(name):
    problem = SUITE[name]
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


# -- the regret suite (bench/functions.py) -----------------------------------------------------------------
def test_the_suite_has_its_three_halves_in_order_with_60_trials_each():
    assert [p.half for p in SUITE.values()] == sorted((p.half for p in SUITE.values()), key=HALVES.index)
    assert [p.name for p in problems_of_half("development")] == [
        "branin",
        "hartmann6",
        "levy8",
        "styblinski_tang4",
        "rosenbrock4",
    ]
    assert [p.name for p in problems_of_half("held-out")] == [
        "ackley5",
        "michalewicz5",
        "hartmann3",
        "shekel10",
        "dixon_price10",
    ]
    assert [p.name for p in problems_of_half("transform")] == [
        "hartmann6_plus3",
        "hartmann6_minus10",
        "hartmann6_times100",
        "hartmann6_times001",
    ]
    assert problems_of_half("all") == list(SUITE.values())
    assert all(p.trials == 60 for p in SUITE.values())
    assert list(PROBLEMS) == ["branin", "hartmann6", "levy8"]  # the latency default, and other modules' sets
    with pytest.raises(ValueError, match="unknown half"):
        problems_of_half("test")


@pytest.mark.parametrize("name", list(SUITE))
def test_each_function_is_its_stated_minimum_at_its_minimizers_and_nowhere_lower(name):
    """The value at every stated minimizer is the stated minimum (1e-6 relative, 1e-9 absolute), the
    minimizers are in the box, L-BFGS-B from each finds nothing lower, nor do 10 000 uniform points."""
    problem = SUITE[name]
    assert len(problem.minimizers) >= 1 and problem.minimizers.shape[1] == problem.dim
    np.testing.assert_allclose(problem.function(problem.minimizers), problem.minimum, rtol=1e-6, atol=1e-9)
    for x in problem.minimizers:
        assert np.all((x >= problem.lower) & (x <= problem.upper))
        bounds = list(zip(problem.lower, problem.upper, strict=True))
        local = minimize(problem, x, method="L-BFGS-B", bounds=bounds, options={"ftol": 1e-15})
        assert local.fun >= problem.minimum - 1e-9 * max(1.0, abs(problem.minimum))
    X = np.random.default_rng(5).uniform(problem.lower, problem.upper, (10_000, problem.dim))
    assert problem.function(X).min() > problem.minimum


@pytest.mark.parametrize(
    ("name", "stated_minimum", "stated_minimizer"),
    [
        ("styblinski_tang4", -39.16599 * 4, np.full(4, -2.903534)),
        ("rosenbrock4", 0.0, np.ones(4)),
        ("ackley5", 0.0, np.zeros(5)),
        ("michalewicz5", -4.687658, None),
        ("hartmann3", -3.86278, np.array([0.114614, 0.555649, 0.852547])),
        ("shekel10", -10.5364, np.full(4, 4.0)),
        ("dixon_price10", 0.0, 2.0 ** (-(2.0 ** np.arange(1, 11) - 2) / 2.0 ** np.arange(1, 11))),
    ],
)
def test_the_new_functions_match_the_published_minima(name, stated_minimum, stated_minimizer):
    """The Virtual Library's minima (rounded there) to 1e-4 relative, and its minimizers give them."""
    problem = SUITE[name]
    assert problem.minimum == pytest.approx(stated_minimum, rel=1e-4, abs=1e-12)
    if stated_minimizer is not None:
        assert problem(stated_minimizer) == pytest.approx(stated_minimum, rel=1e-4, abs=1e-9)


def test_michalewicz_minimizer_minimizes_each_coordinate_term():
    """Michalewicz is a sum of one term per coordinate: its minimizer is each term's, here checked on a grid."""
    grid = np.linspace(0, np.pi, 200_001)
    for i, x_i in enumerate(functions.MICHALEWICZ_MINIMIZER, 1):
        term = -np.sin(grid) * np.sin(i * grid**2 / np.pi) ** (2 * functions.MICHALEWICZ_STEEPNESS)
        assert abs(grid[np.argmin(term)] - x_i) < 2 * np.pi / 200_000


@pytest.mark.parametrize("name", list(SUITE))
def test_each_function_is_vectorized_over_the_last_axis(name):
    problem = SUITE[name]
    X = np.random.default_rng(6).uniform(problem.lower, problem.upper, (2, 5, problem.dim))
    batch = problem.function(X[0])
    assert batch.shape == (5,) and problem.function(X).shape == (2, 5)
    np.testing.assert_array_equal(batch, [problem.function(x) for x in X[0]])
    np.testing.assert_array_equal(problem.function(X)[1], problem.function(X[1]))


def test_the_transforms_are_hartmann6_shifted_and_scaled_with_regrets_in_its_units():
    plain = SUITE["hartmann6"]
    X = np.random.default_rng(7).uniform(0, 1, (50, 6))
    f = hartmann6(X)
    expected = {
        "hartmann6_plus3": (f + 3.32237, plain.minimum + 3.32237, 1.0),
        "hartmann6_minus10": (f - 10, plain.minimum - 10, 1.0),
        "hartmann6_times100": (100 * f, 100 * plain.minimum, 100.0),
        "hartmann6_times001": (0.01 * f, 0.01 * plain.minimum, 0.01),
    }
    for name, (values, minimum, unit) in expected.items():
        problem = SUITE[name]
        assert problem.transform_of == "hartmann6" and problem.unit == unit
        np.testing.assert_allclose(problem.function(X), values, rtol=1e-13, atol=1e-13)
        assert problem.minimum == pytest.approx(minimum, rel=1e-13, abs=1e-13)
        np.testing.assert_allclose(problem.regret(values), plain.regret(f), rtol=1e-11, atol=1e-11)
        np.testing.assert_array_equal(problem.minimizers, plain.minimizers)
        assert problem.threshold == plain.threshold
    assert SUITE["hartmann6_plus3"].minimum == pytest.approx(0.0, abs=1e-5)


def test_thresholds_are_positive_finite_and_the_best_of_about_1000_random_points():
    for problem in SUITE.values():
        assert np.isfinite(problem.threshold) and problem.threshold > 0, problem.name
    # On Branin: the 0.1th percentile of 200 000 points is about the median of the best of 1000 of them.
    problem = SUITE["branin"]
    X = np.random.default_rng(8).uniform(problem.lower, problem.upper, (200, 1000, 2))
    best = (problem.function(X) - problem.minimum).min(axis=1)
    assert 0.5 < problem.threshold / np.median(best) < 2


# -- the regret tables, the verdict and --reuse ------------------------------------------------------------
def _synthetic_results(problems, methods, seeds, trials=60, rng=0):
    """Random values above each problem's minimum, per (function, method, seed)."""
    rng = np.random.default_rng(rng)
    return {
        (p.name, m, s): list(p.minimum + p.unit * rng.exponential(p.threshold * 2, trials))
        for p in problems
        for m in methods
        for s in seeds
    }


def test_regret_tables_have_median_mean_and_seeds_above_the_threshold_per_half():
    problems = [SUITE["hartmann6_times100"], SUITE["branin"], SUITE["hartmann3"]]
    methods, seeds = ["boa", "optuna"], list(range(5))
    results = _synthetic_results(problems, methods, seeds)
    text = regret_tables(results, problems, methods, seeds)
    headings = [line for line in text.splitlines() if line.startswith("### ")]
    assert headings == ["### Development functions", "### Held-out functions", "### Transform functions"]
    problem = SUITE["hartmann3"]
    r = np.array([problem.regret(results[("hartmann3", "optuna", s)]) for s in seeds])
    cells = []
    for t in (20, 40, 60):
        above = int(np.sum(r[:, t - 1] > problem.threshold))
        cells.append(f"{np.median(r[:, t - 1]):.3g} | {np.mean(r[:, t - 1]):.3g} | {above}/5")
    held_out = text.split("### Held-out functions")[1].split("### Transform functions")[0]
    assert f"| optuna | {' | '.join(cells)} |" in held_out.splitlines()
    summary = held_out.split("Summary of the held-out functions")[1].splitlines()
    assert summary[2].startswith("| function | threshold | boa median | boa above | optuna median |")
    assert summary[4].startswith(f"| hartmann3 | {problem.threshold:.3g} |")
    assert summary[4].endswith(
        f"| {np.median(r[:, -1]):.3g} | {int(np.sum(r[:, -1] > problem.threshold))}/5 |"
    )
    assert "regret divided by 100 (in hartmann6's units)" in text


def test_the_verdict_lists_the_functions_where_boa_is_worse_and_compares_the_transforms():
    problems = [SUITE["branin"], SUITE["hartmann6"], SUITE["hartmann6_times100"]]
    seeds = list(range(4))
    results = _synthetic_results(problems, ["optuna"], seeds)
    for problem in problems[:2]:
        for s in seeds:  # BOA ties Optuna on Branin, is far worse on Hartmann-6
            offset = 0.0 if problem.name == "branin" else 10 * problem.threshold
            results[(problem.name, "boa", s)] = [v + offset for v in results[(problem.name, "optuna", s)]]
    for s in seeds:  # on the scaled Hartmann-6, BOA's values are 100 times those on the plain one
        results[("hartmann6_times100", "boa", s)] = [100 * v for v in results[("hartmann6", "boa", s)]]
    text = regret_verdict(results, problems, seeds, ["boa", "optuna"])
    lines = text.splitlines()
    assert lines[1].startswith("- development: met on 1 of 2 functions; not met on hartmann6 (median BOA ")
    assert "above the threshold BOA 4/4, Optuna" in lines[1] and "branin" not in lines[1]
    assert lines[2].startswith("- transform: met on 0 of 1 functions; not met on hartmann6_times100 (median")
    assert "boa's regrets equal plain hartmann6's, seed by seed and trial by trial" in lines[2]
    assert regret_verdict(results, problems, seeds, ["boa"]) == ""
    results = {k: v for k, v in results.items() if k[0] != "hartmann6"}
    text = regret_verdict(results, problems[2:], seeds, ["boa", "optuna"])
    assert "missing: no comparison" in text


def test_reuse_reads_back_the_runs_long_enough_cut_to_the_trials_asked_for(tmp_path):
    problems = [SUITE["hartmann6_minus10"], SUITE["levy8"]]
    results = _synthetic_results(problems, ["optuna", "skopt"], [0, 1, 2], trials=8)
    results[("levy8", "skopt", 2)] = results[("levy8", "skopt", 2)][:4]  # too short for 6 trials
    write_regret_csv(results, problems[:1], ["optuna", "skopt"], [0, 1, 2], tmp_path)
    short = {k: v for k, v in results.items() if k[0] == "levy8"}
    write_regret_csv(short, problems[1:], ["skopt"], [2], tmp_path)  # only that short run in levy8's CSV
    runs = read_regret_runs(tmp_path, problems, ["optuna", "boa"], [0, 1], {"hartmann6_minus10": 6})
    assert sorted(runs) == [("hartmann6_minus10", "optuna", 0), ("hartmann6_minus10", "optuna", 1)]
    for key, values in runs.items():
        assert values == results[key][:6]  # exactly: the CSV's values have 17 digits
    assert (
        read_regret_runs(tmp_path, problems, ["skopt"], [2], {"levy8": 4})[("levy8", "skopt", 2)]
        == (results[("levy8", "skopt", 2)])
    )
    assert read_regret_runs(tmp_path / "none", problems, ["skopt"], [2]) == {}


def test_main_with_reuse_runs_only_the_missing_runs_and_writes_them_all(tmp_path, monkeypatch):
    problem = SUITE["branin"]
    done = _synthetic_results([problem], ["optuna"], [0, 1], trials=5)
    write_regret_csv(done, [problem], ["optuna"], [0, 1], tmp_path / "peers")
    asked = []

    def fake_run_jobs(function, jobs, workers, log, desc="peers"):
        asked.extend(jobs)
        return {key: list(problem.minimum + np.arange(5.0, 0, -1)) for key in jobs}

    monkeypatch.setattr(peers, "run_jobs", fake_run_jobs)
    argv = ["--part", "regret", "--functions", "branin", "--methods", "boa,optuna", "--seeds", "2"]
    argv += ["--trials", "branin=4", "--reuse", str(tmp_path / "peers"), "--write", str(tmp_path / "out.md")]
    assert peers.main(argv) == 0
    assert sorted(asked) == [("branin", "boa", 0), ("branin", "boa", 1)]
    runs = read_regret_runs(tmp_path / "out", [problem], ["boa", "optuna"], [0, 1], {"branin": 4})
    assert len(runs) == 4 and runs[("branin", "optuna", 1)] == done[("branin", "optuna", 1)][:4]
    assert f"2 runs reused from `{tmp_path / 'peers'}`" in (tmp_path / "out.md").read_text()


def test_half_selects_the_regret_functions_and_functions_wins(monkeypatch):
    chosen = []

    def fake_run_regret(problems, methods, seeds, *args, **kwargs):
        chosen.append([p.name for p in problems])
        raise SystemExit(0)

    monkeypatch.setattr(peers, "run_regret", fake_run_regret)
    for argv in (["--half", "held-out"], ["--half", "held-out", "--functions", "branin,shekel10"], []):
        with pytest.raises(SystemExit):
            peers.main(["--part", "regret", "--methods", "boa", *argv])
    assert chosen == [
        [p.name for p in problems_of_half("held-out")],
        ["branin", "shekel10"],
        list(SUITE),
    ]
    with pytest.raises(SystemExit):
        peers.main(["--part", "regret", "--functions", "branin,sphere"])
