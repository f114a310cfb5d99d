"""`mboa bench paper` with the behaviour kernel's methods (boa-behaviour, mboa-behaviour) and the pendulum task:
the methods' studies differ from BOA's and MBOA's in the kernel only, pendulum's policy is stochastic for every
method, the paired statistic is Student's t of the per-seed differences, and a tiny run through the server and
in-process writes its files with the behaviour kernel really used (the server's own record of its asks)."""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from mboa.bench import paper
from mboa.client.schema import ALGORITHM_DEFAULTS


@pytest.mark.parametrize("task", ["acrobot", "mountain_car", "cartpole", "arm", "pendulum"])
@pytest.mark.parametrize("algorithm", ["boa", "mboa"])
def test_a_behaviour_method_is_its_algorithm_with_the_behaviour_kernel_and_nothing_else(task, algorithm):
    se = paper.study_spec(task, algorithm, 3, 30).model_dump()
    behaviour = paper.study_spec(task, f"{algorithm}-behaviour", 3, 30).model_dump()
    default_kernel = ALGORITHM_DEFAULTS[algorithm]["gp"]["kernel"]  # se for mboa, matern52_ard for boa
    assert behaviour["gp"]["kernel"] == "behaviour" and se["gp"]["kernel"] == default_kernel
    assert behaviour["algorithm"] == se["algorithm"] == algorithm
    assert behaviour["name"] == f"{task}-{algorithm}-behaviour-3" and se["name"] == f"{task}-{algorithm}-3"
    assert {k: v for k, v in behaviour.items() if k not in ("gp", "name")} == {
        k: v for k, v in se.items() if k not in ("gp", "name")
    }
    assert behaviour["gp"] == {**se["gp"], "kernel": "behaviour"}


def test_every_method_on_pendulum_has_the_spec_file_with_a_stochastic_policy():
    import json

    spec_file = json.loads(paper.PENDULUM_SPEC.read_text())
    assert spec_file["policy"]["noise_std"] == 0.0  # why the harness sets its own
    assert paper.PENDULUM_NOISE_STD == 0.2  # 10% of the torque bound 2
    for method in paper.BAYESIAN:
        spec = paper.study_spec("pendulum", method, 0, 10).model_dump(mode="json", exclude_none=True)
        assert spec["policy"] == {**spec_file["policy"], "noise_std": 0.2}
        assert spec["model"]["horizon"] == spec_file["model"]["horizon"]


def test_the_paired_difference_is_students_t_interval_of_the_per_seed_differences_of_the_same_seeds():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(6, 8)), rng.normal(size=(5, 10))
    curves = paper.Curves(
        returns={"a": a, "b": b},
        lengths={},
        betas={},
        seeds={"a": [0, 1, 2, 3, 4, 7], "b": [7, 0, 1, 2, 3]},  # seed 4 only in a; b's rows in another order
        via_server={},
    )
    paired = paper.paired_difference(curves, "a", "b", 6)
    diff = a[[0, 1, 2, 3, 5], :6].mean(axis=1) - b[[1, 2, 3, 4, 0], :6].mean(axis=1)
    low, high = stats.t.interval(0.95, 4, loc=diff.mean(), scale=stats.sem(diff))
    assert (paired.n, paired.episodes, paired.higher) == (5, 6, int(np.sum(diff > 0)))
    assert paired.mean == pytest.approx(diff.mean())
    assert (paired.low, paired.high) == (pytest.approx(low), pytest.approx(high))


def test_the_baselines_refuse_pendulum_in_one_line(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    paper.add_arguments(parser)
    args = parser.parse_args(["--task", "pendulum", "--methods", "boa,lspi", "--out", str(tmp_path / "out")])
    assert paper.main(args) == 2
    error = capsys.readouterr().err
    assert "baselines have no pendulum task (lspi)" in error and len(error.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_a_tiny_run_of_boa_with_either_kernel_on_pendulum_through_the_server_and_in_process(
    tmp_path,
):
    out = tmp_path / "paper"
    command = [sys.executable, "-m", "mboa", "bench", "paper", "--task", "pendulum"]
    command += ["--methods", "boa,boa-behaviour", "--seeds", "2", "--episodes", "4", "--server-seeds", "1"]
    command += ["--jobs", "2", "--out", str(out)]
    run = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    # (a behaviour study of a sims task through the server: tests/test_behaviour_service.py)
    for task in ("pendulum",):
        with open(out / f"{task}.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        boa_kernel = ALGORITHM_DEFAULTS["boa"]["gp"]["kernel"]  # the study spec's default for boa
        for method, kernel in (("boa", boa_kernel), ("boa-behaviour", "behaviour")):
            mine = [r for r in rows if r["method"] == method]
            assert sorted((int(r["seed"]), int(r["episode"])) for r in mine) == [
                (s, k) for s in (0, 1) for k in range(1, 5)
            ]
            assert all(np.isfinite(float(r["return"])) for r in mine)
            assert {(r["seed"], r["via"]) for r in mine} == {("0", "server"), ("1", "in-process")}
            # the kernel of the study the server created (seed 0) and the optimizer's (seed 1)
            assert {r["kernel"] for r in mine} == {kernel}
            asks = [r for r in mine if r["source"] == "acquisition"]
            assert {r["seed"] for r in asks} == {"0", "1"} and len(asks) == 6  # one initial ask per seed
            # the fitted alpha of the behaviour kernel, from the server's own record of its asks on seed 0
            assert all((r["behaviour_scale"] != "") == (kernel == "behaviour") for r in asks)
            assert all(float(r["ask_seconds"]) > 0 for r in asks)
        ess = [float(r["ess_median"]) for r in rows if r["ess_median"] != ""]
        assert ess and all(r["via"] == "in-process" for r in rows if r["ess_median"] != "")
        assert all(1.0 <= e <= 4.0 for e in ess)  # between one trajectory and all the stored ones
        table = (out / f"{task}.md").read_text()
        assert "| boa | 2 (1) | 4 |" in table and "| boa-behaviour | 2 (1) | 4 |" in table
        assert "boa-behaviour minus boa, the mean return over episodes 1-4 paired by seed:" in table
        assert "| boa-behaviour | behaviour | 6 |" in table and f"| boa | {boa_kernel} | 6 |" in table
        assert (out / f"{task}.png").stat().st_size > 10_000
        assert not (out / f"{task}_beta.png").exists()  # no MBOA run
