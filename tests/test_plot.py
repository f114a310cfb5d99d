"""``mboa.client.plot_study``: the learning curve read back from the figure's artists (not its pixels), on
a real server's studies; and ``import mboa.client`` without matplotlib."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from matplotlib.figure import Figure

from mboa.client import connect, plot_study
from mboa.client.plot import learning_curve
from mboa.client.schema import Trial
from tests.conftest import ROOT, episode, small_spec


def lines_by_label(figure) -> dict:
    return {line.get_label(): line for ax in figure.axes for line in ax.get_lines()}


def test_the_curve_is_the_returns_in_completion_order_and_their_running_best(server, tmp_path):
    spec = small_spec("pole", max_trials=20)
    with connect(server.url) as client:
        study = client.create_study(spec)
        told = []
        # Two trials running at once, told in the other order: the curve follows completion, not ids.
        first, second = study.ask(worker_id="a"), study.ask(worker_id="b")
        for trial, seed in ((second, 1), (first, 0)):
            told.append(study.tell(trial, *episode(spec, trial.theta, seed=seed)))
        for k in range(3):
            trial = study.ask(worker_id="a")
            told.append(study.tell(trial, *episode(spec, trial.theta, seed=2 + k)))
        study.fail(study.ask(worker_id="a"))  # not on the curve
        out = tmp_path / "curve.png"
        figure = plot_study(study, out=str(out))
        trials = study.trials()

    returns = np.array([t.return_ for t in told])
    lines = lines_by_label(figure)
    assert set(lines) == {"return", "best so far", "beta"}
    np.testing.assert_array_equal(lines["return"].get_xdata(), np.arange(1, 6))
    np.testing.assert_array_equal(lines["return"].get_ydata(), returns)
    np.testing.assert_array_equal(lines["best so far"].get_ydata(), np.maximum.accumulate(returns))
    betas = np.array([np.nan if t.beta is None else t.beta for t in told])
    assert np.isfinite(betas).sum() >= 1, "an MBOA study's acquisitions fit beta"
    np.testing.assert_array_equal(lines["beta"].get_ydata(), betas)
    assert lines["beta"].axes is not lines["return"].axes  # its own y axis, 0 to 1
    assert lines["beta"].axes.get_ylim() == pytest.approx((-0.05, 1.05))
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert len(trials) == 6 and [t.state for t in trials].count("complete") == 5


def test_a_boa_study_has_no_beta_and_an_axes_can_be_given(server):
    spec = small_spec("boa-pole", algorithm="boa", max_trials=5)
    with connect(server.url) as client:
        study = client.create_study(spec)
        for k in range(3):
            trial = study.ask()
            study.tell(trial, *episode(spec, trial.theta, seed=k))
        figure = Figure()
        ax = figure.add_subplot()
        assert plot_study(study, ax=ax) is figure
        returns = [t.return_ for t in study.trials()]
    lines = lines_by_label(figure)
    assert set(lines) == {"return", "best so far"} and len(figure.axes) == 1
    np.testing.assert_array_equal(lines["best so far"].get_ydata(), np.maximum.accumulate(returns))


def test_learning_curve_keeps_complete_trials_in_completion_order():
    def trial(id, state, ret=None, completed=None, beta=None):
        return Trial(
            id=id, study="s", theta=[0.0], state=state, created_at=0.0, completed_at=completed, beta=beta,
            **{"return": ret},
        )  # fmt: skip

    curve = learning_curve(
        [
            trial(0, "complete", 5.0, completed=3.0),
            trial(1, "complete", 7.0, completed=1.0, beta=0.5),
            trial(2, "running"),
            trial(3, "failed", completed=2.0),
            trial(4, "complete", 6.0, completed=4.0, beta=0.25),
        ]
    )
    assert curve.trial_id.tolist() == [1, 0, 4]
    assert curve.returns.tolist() == [7.0, 5.0, 6.0]
    assert curve.best.tolist() == [7.0, 7.0, 7.0]
    np.testing.assert_array_equal(curve.beta, [0.5, np.nan, 0.25])
    assert learning_curve([]).returns.size == 0


def test_without_matplotlib_the_client_imports_and_plot_study_names_the_extra():
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"  # as if not installed: importing it fails
        "import mboa.client\n"
        "try:\n"
        "    mboa.client.plot_study(None)\n"
        "except ImportError as error:\n"
        "    print(error)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert "pip install 'mboa[plot]'" in result.stdout
