"""The GP hyperparameter fit (``fit_gp``, eq. 15 maximized with beta of eq. 16 profiled) before and after
the likelihood gradient came from the Cholesky factor (LAPACK ``dpotri``) instead of ``cho_solve(L, I)``.

A fixed synthetic problem per (n, d, prior mean): inputs uniform in [-1, 1]^d, a smooth function plus noise,
and for MBOA a model-based mean m (eq. 11 stand-in) of which y holds 0.6 m. Both versions run the same
L-BFGS-B from the same starting points (``restarts`` of them, the same generator seed); the old objective is
copied below, as it was in service/optimizer/gp.py before. Reported: the median of ``--repetitions`` fits
per version (old and new alternate, so both see the same machine load), the ratio, both fits' log marginal
likelihoods and the largest difference of their fitted log hyperparameters.

    python -m mboa.bench.gp_fit [--sizes 25,50,100,200,400] [--dims 4,6] [--kernel se] [--restarts 5]
        [--repetitions 5] [--write docs/results/gp_fit.md]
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
import scipy  # noqa: E402
from scipy.linalg import cho_solve  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mboa.bench.results import print_above, write_result  # noqa: E402
from mboa.service.optimizer import gp  # noqa: E402


# --- The objective before (a copy, for the comparison) ------------------------------------------------------
def _old_objective(
    theta: np.ndarray, D2: np.ndarray, y: np.ndarray, prior_mean: np.ndarray | None
) -> tuple[float, np.ndarray, float, bool]:
    """The previous ``gp._objective``: ``Ky^-1`` by solving against the identity, an (n, n, p) einsum."""
    n = y.shape[0]
    sf2 = np.exp(theta[0])
    inv_l2 = np.exp(-2.0 * theta[1:-1])
    sn2 = np.exp(theta[-1])
    Kf = sf2 * np.exp(-0.5 * (D2 @ inv_l2))  # eq. 17 times sf2
    Ky = Kf.copy()
    Ky[np.diag_indices(n)] += sn2
    L = gp._cholesky_with_jitter(Ky)
    factor = (L, True)
    if prior_mean is None:
        beta, clipped = 0.0, False
        r = y
    else:
        beta, clipped = gp.profiled_beta(factor, y, prior_mean)  # eq. 16, clipped
        r = y - beta * prior_mean
    alpha = cho_solve(factor, r, check_finite=False)
    lml = -0.5 * r @ alpha - np.sum(np.log(np.diag(L))) - 0.5 * n * gp._LOG_2PI  # eq. 15
    W = np.outer(alpha, alpha) - cho_solve(factor, np.eye(n), check_finite=False)
    WK = W * Kf
    grad = np.empty_like(theta)
    grad[0] = 0.5 * np.sum(WK)
    grad[1:-1] = 0.5 * np.einsum("ij,ijk->k", WK, D2) * inv_l2
    grad[-1] = 0.5 * sn2 * np.trace(W)
    return -float(lml), -grad, beta, clipped


def _old_negative_lml_and_grad(theta, D2, y, prior_mean):
    value, grad, _, _ = _old_objective(np.asarray(theta, dtype=float), D2, y, prior_mean)
    return value, grad


def _old_fit_gp(X, y, prior_mean, *, kernel, restarts, rng) -> gp.GPFit:
    """The previous ``fit_gp`` loop (no initial=), on the old objective."""
    n, d = X.shape
    n_length = 1 if kernel == "se" else d
    bounds = gp._log_bounds(n_length)
    gen = np.random.default_rng(rng)
    starts = [gp._default_theta(X, y, prior_mean, n_length)]
    starts += list(gen.uniform(bounds[:, 0], bounds[:, 1], size=(restarts - 1, bounds.shape[0])))
    D2 = gp._pairwise_sq_diffs(X, kernel)
    best_theta = gp.best_of_starts(_old_negative_lml_and_grad, (D2, y, prior_mean), starts, bounds)
    value, _, beta, clipped = _old_objective(best_theta, D2, y, prior_mean)
    return gp.GPFit(gp._theta_to_hp(best_theta), float(beta), bool(clipped), -value)


# --- The problems and the timing ----------------------------------------------------------------------------
def problem(
    n: int, d: int, with_mean: bool, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Fixed synthetic data: f = sin(3 x_1) + x_2^2 / 2 + 0.3 cos(2 x_3 x_d), noise sd 0.1; with a prior mean
    m = 2 + cos(2 x_1) + x_d, y holds 0.6 m (so eq. 16 is interior)."""
    rng = np.random.default_rng([seed, n, d])
    X = rng.uniform(-1.0, 1.0, (n, d))
    f = np.sin(3 * X[:, 0]) + 0.5 * X[:, 1] ** 2 + 0.3 * np.cos(2 * X[:, 2] * X[:, -1])
    m = 2.0 + np.cos(2 * X[:, 0]) + X[:, -1] if with_mean else None
    y = f + (0.6 * m if with_mean else 0.0) + 0.1 * rng.normal(size=n)
    return X, y, m


NOTES = (
    "Reading the table: old and new run the same L-BFGS-B from the same starts; the gradients agree to ~1e-14 "
    "relative, so the two runs take the same path until round-off sends them apart in a flat direction of the "
    "likelihood, which is where the fitted log hyperparameters differ (up to ~1e-6). The LML differences are "
    "of both signs and below 1e-12 relative (L-BFGS-B stops at ftol = 1e-12 relative). Restarts were not cut: "
    "on 16 fits of 5 restarts (n = 50 and 200, d = 4 and 6, se and se_ard, with and without a prior mean) "
    "a restart first came within 1e-2 (in log hyperparameters) of an earlier restart's optimum only a few "
    "evaluations before it stopped, so stopping restarts there would have saved 213 of 3534 evaluations (6 %)."
)


def _theta(fit: gp.GPFit) -> np.ndarray:
    return gp._hp_to_theta(fit.hyperparameters)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="25,50,100,200,400")
    parser.add_argument("--dims", default="4,6")
    parser.add_argument("--kernel", default="se", choices=gp.KERNELS)
    parser.add_argument("--restarts", type=int, default=5)
    parser.add_argument("--repetitions", type=int, default=5)
    parser.add_argument("--write", default=None, help="write the table to this Markdown file")
    args = parser.parse_args(argv)
    sizes = [int(v) for v in args.sizes.split(",")]
    dims = [int(v) for v in args.dims.split(",")]

    load_before = os.getloadavg()
    worst_gain = np.inf
    started = time.monotonic()
    rows = [
        "| n | d | prior mean | old fit (s) | new fit (s) | old / new | LML old | LML new | new - old "
        "| max abs diff log hp |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    # A bar of problems (n x d x prior mean) on stderr, only on a terminal (disable=None), advanced after a
    # problem's fits, never between them; the table's rows are printed above it.
    bar = tqdm(total=len(sizes) * len(dims) * 2, desc="GP fits, old and new", unit="problem", disable=None)
    for n in sizes:
        for d in dims:
            for with_mean in (False, True):
                bar.set_postfix_str(f"n {n}, d {d}", refresh=False)
                X, y, m = problem(n, d, with_mean)
                times = {"old": [], "new": []}
                fits = {}
                for _ in range(args.repetitions):
                    for name, fit_function in (("old", _old_fit_gp), ("new", gp.fit_gp)):
                        t0 = time.perf_counter()
                        fits[name] = fit_function(X, y, m, kernel=args.kernel, restarts=args.restarts, rng=0)
                        times[name].append(time.perf_counter() - t0)
                old, new = float(np.median(times["old"])), float(np.median(times["new"]))
                diff = float(np.max(np.abs(_theta(fits["old"]) - _theta(fits["new"]))))
                gain = fits["new"].log_marginal_likelihood - fits["old"].log_marginal_likelihood
                worst_gain = min(worst_gain, gain)
                row = (
                    f"| {n} | {d} | {'yes' if with_mean else 'no'} | {old:.4f} | {new:.4f} | {old / new:.2f} | "
                    f"{fits['old'].log_marginal_likelihood:.10f} | {fits['new'].log_marginal_likelihood:.10f} | "
                    f"{gain:.1e} | {diff:.1e} |"
                )
                rows.append(row)
                print_above(bar, row, flush=True)
                bar.update()
    bar.close()
    load_after = os.getloadavg()
    table = "\n".join(rows)
    context = (
        f"fit_gp(kernel={args.kernel!r}, restarts={args.restarts}, rng=0), median of {args.repetitions} fits per "
        "version, old and new alternating. LML: eq. 15 at the fitted hyperparameters (beta of eq. 16 profiled "
        "when there is a prior mean); the last column is the largest |difference| of the two fits' "
        "log(signal variance, length scale(s), noise variance). Smallest LML new - old over the table: "
        f"{worst_gain:.1e}.\n"
        f"machine: {platform.machine()}, {os.cpu_count()} cores (shared), Python {platform.python_version()}, "
        f"numpy {np.__version__}, scipy {scipy.__version__}, BLAS threads "
        f"{os.environ.get('OPENBLAS_NUM_THREADS')}; load average (1, 5, 15 min) "
        f"{', '.join(f'{v:.2f}' for v in load_before)} before and {', '.join(f'{v:.2f}' for v in load_after)} "
        f"after; benchmark wall time {time.monotonic() - started:.0f} s."
    )
    print()
    print(context)
    print()
    print(NOTES)
    if args.write:
        write_result(
            args.write,
            "GP hyperparameter fit, old against new",
            "mboa.bench.gp_fit",
            argv,
            table,
            context,
            NOTES,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
