"""The GP fit's stopping tolerance (``gp.LIKELIHOOD_FTOL``): the fit of an ask at its default restarts, with
the tolerance before (``--old``, 1e-12) and now, on the latency points of ``bench/peers.py``, by scipy's
L-BFGS-B at every size (maximum likelihood: ``prior="none"``).

For each test function (Branin, Hartmann-6, Levy-8), size n and repetition, the inputs are the peers
benchmark's uniformly random points of the box mapped into [-1, 1]^d and the targets minus the function's
values divided by their root mean square, as the optimizer scales them; the fit is ``fit_gp`` with the
``se`` kernel, ``gp_restarts(None, n)`` starts from the same generator, the zero and the constant prior mean.
Reported per n: the likelihood evaluations and seconds of a fit (means, old and new alternating), and the
largest change of eq. 15 at the fitted hyperparameters either way.

    python -m mboa.bench.gp_fit_tolerance [--sizes 25,50,100,200,400] [--repetitions 3] [--old 1e-12]
        [--write docs/results/gp_fit_tolerance.md]
"""

from __future__ import annotations

import os

# One BLAS thread, set before numpy is imported (the machine has 2 cores and is shared).
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from mboa.bench.peers import PROBLEMS, from_domain, latency_points  # noqa: E402
from mboa.bench.results import write_result  # noqa: E402
from mboa.bench.soak import git_commit  # noqa: E402
from mboa.service.optimizer import gp  # noqa: E402
from mboa.service.optimizer.mboa import gp_restarts  # noqa: E402


def counted_fit(X: np.ndarray, y: np.ndarray, constant: bool, ftol: float) -> tuple[gp.GPFit, int, float]:
    """fit_gp at the default restarts with ``LIKELIHOOD_FTOL = ftol``: the fit, its evaluations, seconds."""
    calls = {"n": 0}
    objective = gp._negative_log_posterior_and_grad

    def counting(*args, **kwargs):
        calls["n"] += 1
        return objective(*args, **kwargs)

    saved = gp.LIKELIHOOD_FTOL
    gp.LIKELIHOOD_FTOL, gp._negative_log_posterior_and_grad = ftol, counting
    try:
        started = time.perf_counter()
        fit = gp.fit_gp(X, y, None, restarts=gp_restarts(None, len(X)), rng=1, constant_mean=constant)
        seconds = time.perf_counter() - started
    finally:
        gp.LIKELIHOOD_FTOL, gp._negative_log_posterior_and_grad = saved, objective
    return fit, calls["n"], seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="25,50,100,200,400")
    parser.add_argument("--repetitions", type=int, default=3)
    parser.add_argument(
        "--old", type=float, default=1e-12, help="the tolerance compared with the current one"
    )
    parser.add_argument("--write", default=None, help="write the table to this Markdown file")
    args = parser.parse_args(argv)
    new = gp.LIKELIHOOD_FTOL
    load_before, started = os.getloadavg(), time.monotonic()
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        runs = {"old": [], "new": []}
        for problem in PROBLEMS.values():
            for rep in range(args.repetitions):
                X, f = latency_points(problem, n, rep)
                y = -f / np.sqrt(np.mean(f**2))
                for constant in (False, True):
                    for label, ftol in (("old", args.old), ("new", new)):
                        runs[label].append(
                            counted_fit(from_domain(X, problem.lower, problem.upper), y, constant, ftol)
                        )
        lml = {k: np.array([fit.log_marginal_likelihood for fit, _, _ in v]) for k, v in runs.items()}
        evaluations = {k: np.mean([e for _, e, _ in v]) for k, v in runs.items()}
        seconds = {k: np.mean([s for _, _, s in v]) for k, v in runs.items()}
        change = lml["new"] - lml["old"]
        rows.append(
            f"| {n} | {len(change)} | {evaluations['old']:.0f} | {evaluations['new']:.0f} | "
            f"{1e3 * seconds['old']:.1f} | {1e3 * seconds['new']:.1f} | {seconds['old'] / seconds['new']:.2f} | "
            f"{change.min():.1e} | {change.max():.1e} |"
        )
        print(rows[-1], flush=True)
    load_after = os.getloadavg()
    table = "\n".join(
        [
            f"| n | fits | evaluations, ftol {args.old:g} | evaluations, ftol {new:g} | ms, {args.old:g} | "
            f"ms, {new:g} | old / new | eq. 15 new - old, min | max |",
            "|---|---|---|---|---|---|---|---|---|",
            *rows,
        ]
    )
    notes = (
        "fit_gp by L-BFGS-B at every size (se kernel, the default restarts: 5 below 50 trials, 2 below 100, then "
        "1; zero and constant prior mean) on the latency points of bench/peers.py (Branin, Hartmann-6, Levy-8; "
        f"{args.repetitions} repetitions each), L-BFGS-B's ftol {args.old:g} against {new:g}; means of a fit's "
        "likelihood evaluations and seconds, and the change of eq. 15 at the fitted hyperparameters.\n"
        f"machine: {platform.machine()}, {os.cpu_count()} cores (shared), Python {platform.python_version()}, "
        f"BLAS threads 1; load average {load_before[0]:.2f} before and {load_after[0]:.2f} after; wall time "
        f"{time.monotonic() - started:.0f} s; commit {git_commit()}."
    )
    print(notes)
    if args.write:
        write_result(
            args.write, "The GP fit's stopping tolerance", "mboa.bench.gp_fit_tolerance", argv, table, notes
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
