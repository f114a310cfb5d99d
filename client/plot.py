"""The learning curve of a study: ``plot_study(study, out="curve.png")`` (needs ``pip install 'mboa[plot]'``).

One panel: the return of every complete trial (points, in the order the trials were completed) and the best
return so far (a step line); for an MBOA study, beta (eq. 16, the weight of the learned model's prediction in
the GP's prior mean) of each of those trials at its ask, on a second y axis from 0 to 1. matplotlib is
imported only when a plot is drawn, so ``import mboa.client`` works without it. The figure is drawn without
``pyplot`` (no window, no global state), so it works on a machine with no display.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mboa.client.schema import Trial

PLOT_EXTRA = "pip install 'mboa[plot]'"


class PlotUnavailableError(ImportError):
    """matplotlib is not installed (the base install has none): ``pip install 'mboa[plot]'``."""


@dataclass(frozen=True)
class Curve:
    """What the learning curve shows, one entry per complete trial in completion order."""

    episode: np.ndarray  # 1, 2, ...: the x axis
    trial_id: np.ndarray
    returns: np.ndarray
    best: np.ndarray  # np.maximum.accumulate(returns)
    beta: np.ndarray  # nan where the ask fitted none (the initial design, a requeued theta, BOA)


def learning_curve(trials: list[Trial]) -> Curve:
    """The curve of the complete trials among ``trials``, ordered by completion time (then id)."""
    complete = sorted(
        (t for t in trials if t.state == "complete" and t.return_ is not None),
        key=lambda t: (t.completed_at if t.completed_at is not None else float("inf"), t.id),
    )
    returns = np.array([t.return_ for t in complete], dtype=float)
    return Curve(
        episode=np.arange(1, len(complete) + 1),
        trial_id=np.array([t.id for t in complete], dtype=np.int64),
        returns=returns,
        best=np.maximum.accumulate(returns) if len(returns) else returns,
        beta=np.array([np.nan if t.beta is None else t.beta for t in complete], dtype=float),
    )


def _matplotlib_figure():
    try:
        from matplotlib.figure import Figure
    except ImportError as error:
        raise PlotUnavailableError(
            f"plotting needs matplotlib, which is not installed: {PLOT_EXTRA}"
        ) from error
    return Figure


def plot_study(study: Any, out: str | None = None, ax: Any = None) -> Any:
    """Draw the learning curve of ``study`` (a :class:`~mboa.client.Study` from ``connect(...)``).

    Parameters
    ----------
    study
        The study; its trials are read once (``study.trials()``).
    out
        A file to save the figure to (the format from its suffix: ``.png``, ``.pdf``, ``.svg``).
    ax
        A matplotlib ``Axes`` to draw into; default a new figure of its own.

    Returns the matplotlib ``Figure``. Its first axes holds the lines labelled ``"return"`` and
    ``"best so far"``; for an MBOA study with a fitted beta a second axes (a twin sharing the x axis) holds
    ``"beta"``. Raises :class:`PlotUnavailableError` (an ImportError) naming ``pip install 'mboa[plot]'``
    when matplotlib is missing.
    """
    Figure = _matplotlib_figure()
    curve = learning_curve(study.trials())
    if ax is None:
        figure = Figure(figsize=(8, 4.5), layout="constrained")
        ax = figure.add_subplot()
    else:
        figure = ax.figure
    ax.plot(curve.episode, curve.returns, "o", color="tab:blue", markersize=4, alpha=0.7, label="return")
    ax.plot(curve.episode, curve.best, color="tab:blue", drawstyle="steps-post", label="best so far")
    ax.set_xlabel("episode (complete trials, in the order completed)")
    ax.set_ylabel("return")
    ax.set_title(f"study {study.name} ({study.spec.algorithm.upper()}): {len(curve.returns)} episodes")
    handles, labels = ax.get_legend_handles_labels()
    if study.spec.algorithm == "mboa" and np.isfinite(curve.beta).any():
        beta_ax = ax.twinx()
        beta_ax.plot(
            curve.episode, curve.beta, "x", color="tab:orange", markersize=5, linestyle=":", label="beta"
        )
        beta_ax.set_ylim(-0.05, 1.05)
        beta_ax.set_ylabel("beta (weight of the model's prediction)")
        more_handles, more_labels = beta_ax.get_legend_handles_labels()
        handles, labels = handles + more_handles, labels + more_labels
    if len(curve.returns):
        ax.legend(handles, labels, loc="lower right")
    else:
        ax.text(0.5, 0.5, "no complete trial yet", transform=ax.transAxes, ha="center", va="center")
    if out is not None:
        figure.savefig(out, dpi=100)
    return figure
