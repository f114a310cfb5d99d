"""The marginal-likelihood fit of ``gp.fit_gp`` as one compiled call (numba), for the sizes where its cost was
Python's and not arithmetic's.

Below ``gp.COMPILED_FIT_MAX_N`` trials (per kernel) a fit of eq. 15 is a few dozen to a few hundred
evaluations of matrices of at most 150 rows, and around each evaluation numpy's calls and scipy's L-BFGS-B
were fixed cost (at 25 trials about 40 us and 50 us of each evaluation: 5 restarts made 14 ms, half of a
BOA ask; at 100 trials scipy's part alone was 120-160 us). Here the whole fit, every start, is one loop:

* :func:`negative_lml_and_grad`: eq. 15 and its gradient in the log hyperparameters exactly as
  ``gp._objective`` computes them (the profiled constant and beta of ``gp.profiled_mean``, the same jitter
  rule when ``K + noise I`` is numerically not positive definite): the kernel matrix over one triangle (one
  exp per pair), the Cholesky factor and the inverse from it by LAPACK's ``dpotrf`` and ``dpotri`` (the
  numpy form's routines, called by name), the sums as loops over the triangle;
* :func:`minimize_from_starts`: quasi_newton.py's projected quasi-Newton method (BFGS on the variables off
  their bounds, a projected line search for the weak Wolfe conditions, stopped by the same relative
  tolerance on eq. 15 as L-BFGS-B's ``ftol``) from each start, and the best optimum.

``gp.fit_gp`` uses it for the ``se`` and ``se_ard`` kernels below that size; at and above it the numpy form
with scipy's L-BFGS-B, which needs fewer evaluations, is as fast or faster, and the default fit has one
start. tests/test_gp_fit_kernel.py checks the objective against the numpy form (to 1e-9) and the fits
against L-BFGS-B from the same starts. Pure computation on arrays; compiled on first use and cached on disk.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import binding as _llvm
from numba import types as _types
from numba.extending import get_cython_function_address

from mboa.service.optimizer.quasi_newton import projected_quasi_newton

__all__ = ["negative_lml_and_grad", "minimize_from_starts"]

_LOG_2PI = math.log(2.0 * math.pi)
_JITTER_START, _JITTER_MAX = 1e-10, 1e-3  # gp.JITTER_START, gp.JITTER_MAX
#: Sums may be reordered (and multiply-adds fused), so that the inner products vectorize; NaN and inf keep
#: their meaning (no ``nnan`` or ``ninf``), which the positive-definiteness and finiteness tests rely on.
_REORDER = {"reassoc", "contract"}

# LAPACK's dpotrf (the Cholesky factor) and dpotri (the inverse from it), scipy's own (the BLAS the numpy
# path uses), called by name: the compiled code refers to the symbols, registered here in every process
# before it is loaded, so it is cached like the rest (a function pointer would not be).
for _name in ("dpotrf", "dpotri"):
    _llvm.add_symbol(f"mboa_{_name}", get_cython_function_address("scipy.linalg.cython_lapack", _name))
_FORTRAN_SIGNATURE = _types.void(*[_types.voidptr] * 5)  # (uplo, n, a, lda, info), every argument by address
_dpotrf = _types.ExternalFunction("mboa_dpotrf", _FORTRAN_SIGNATURE)
_dpotri = _types.ExternalFunction("mboa_dpotri", _FORTRAN_SIGNATURE)
_UPPER = ord("U")  # Fortran's upper triangle of a C-ordered matrix is its lower one


@numba.njit(cache=True, nogil=True)
def _inverse_from_factor(L, info):  # pragma: no cover - compiled
    """Ky^-1 over L's lower triangle, from the factor there (LAPACK dpotri, in place; the strict upper
    triangle is left as it was). info[0] is LAPACK's info."""
    uplo = np.array([_UPPER], dtype=np.uint8)
    n = np.array([L.shape[0]], dtype=np.int32)
    _dpotri(uplo.ctypes, n.ctypes, L.ctypes, n.ctypes, info.ctypes)


@numba.njit(cache=True, nogil=True)
def _cholesky(A, L, info):  # pragma: no cover - compiled
    """Lower Cholesky factor of the symmetric A into L's lower triangle (LAPACK dpotrf; above it L holds A);
    False when A is numerically not positive definite."""
    L[:] = A
    uplo = np.array([_UPPER], dtype=np.uint8)
    n = np.array([A.shape[0]], dtype=np.int32)
    _dpotrf(uplo.ctypes, n.ctypes, L.ctypes, n.ctypes, info.ctypes)
    return info[0] == 0


@numba.njit(cache=True, nogil=True, fastmath=_REORDER)
def _solve(L, b, out):  # pragma: no cover - compiled
    """out = (L L^T)^-1 b by forward and back substitution."""
    n = L.shape[0]
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= L[i, k] * out[k]
        out[i] = t / L[i, i]
    for i in range(n - 1, -1, -1):
        t = out[i]
        for k in range(i + 1, n):
            t -= L[k, i] * out[k]
        out[i] = t / L[i, i]


@numba.njit(cache=True, nogil=True)
def _profiled_mean(L, y, m, has_m, constant):  # pragma: no cover - compiled
    """(c, beta, clipped) of ``gp.profiled_mean`` (eq. 16, and the GLS constant with ``constant``)."""
    n = y.shape[0]
    work = np.empty(n)
    if not constant:
        if not has_m:
            return 0.0, 0.0, False
        scale = 0.0
        for i in range(n):
            scale = max(scale, abs(m[i]))
        if not (math.isfinite(scale) and scale != 0.0):
            return 0.0, 0.0, True
        m_s = m / scale
        _solve(L, m_s, work)
        denom = 0.0
        for i in range(n):
            denom += m_s[i] * work[i]
        if not (math.isfinite(denom) and denom > 0.0):
            return 0.0, 0.0, True
        num = 0.0
        for i in range(n):
            num += y[i] * work[i]
        raw = num / denom / scale
        if not math.isfinite(raw):
            return 0.0, (1.0 if raw > 0 else 0.0), True
        beta = min(max(raw, 0.0), 1.0)
        return 0.0, beta, beta != raw
    _solve(L, np.ones(n), work)
    s11, s1y = 0.0, 0.0
    for i in range(n):
        s11 += work[i]
        s1y += y[i] * work[i]
    if not has_m:
        return s1y / s11, 0.0, False
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(m[i]))
    if not (math.isfinite(scale) and scale != 0.0):
        return s1y / s11, 0.0, True
    m_s = m / scale
    _solve(L, m_s, work)
    s1m, smm, smy = 0.0, 0.0, 0.0
    for i in range(n):
        s1m += work[i]
        smm += m_s[i] * work[i]
        smy += y[i] * work[i]
    determinant = s11 * smm - s1m**2
    if not (math.isfinite(determinant) and determinant > 1e-12 * s11 * smm):
        return s1y / s11, 0.0, True
    raw = (s11 * smy - s1m * s1y) / determinant / scale
    beta = min(max(raw, 0.0), 1.0) if math.isfinite(raw) else (1.0 if raw > 0 else 0.0)
    c = (s1y - beta * scale * s1m) / s11
    return c, beta, beta != raw


@numba.njit(cache=True, nogil=True, fastmath=_REORDER)
def negative_lml_and_grad(theta, D2, y, m, has_m, constant, grad):  # pragma: no cover - compiled
    """Minus eq. 15 at ``theta = [log sf2, log l_1..l_p, log noise]`` with (c, beta) profiled, its gradient
    into ``grad``; ``D2[k]`` holds the squared differences along length scale k (``se``: p = 1, summed over
    the dimensions). Returns (value, ok): ok is False when K + noise I was not positive definite even with
    the largest jitter (``gp._cholesky_with_jitter``)."""
    p = D2.shape[0]
    n = y.shape[0]
    sf2 = math.exp(theta[0])
    sn2 = math.exp(theta[p + 1])
    inv_l2 = np.empty(p)
    for k in range(p):
        inv_l2[k] = math.exp(-2.0 * theta[k + 1])
    Kf = np.empty((n, n))
    Ky = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            e = 0.0
            for k in range(p):
                e += D2[k, i, j] * inv_l2[k]
            v = sf2 * math.exp(-0.5 * e)  # eq. 17 times sf2
            Kf[i, j] = v
            Kf[j, i] = v
            Ky[i, j] = v
            Ky[j, i] = v
        Ky[i, i] += sn2  # K + noise I
    L = np.empty((n, n))
    info = np.zeros(1, dtype=np.int32)
    if not _cholesky(Ky, L, info):
        scale = 0.0
        for i in range(n):
            scale += Ky[i, i]
        scale = scale / n if n else 1.0
        if not (math.isfinite(scale) and scale > 0):
            scale = 1.0
        jitter = _JITTER_START * scale
        factored = False
        while jitter <= _JITTER_MAX * scale:
            for i in range(n):
                Ky[i, i] += jitter
            factored = _cholesky(Ky, L, info)
            for i in range(n):
                Ky[i, i] -= jitter
            if factored:
                break
            jitter *= 10.0
        if not factored:
            return np.inf, False
    c, beta, _ = _profiled_mean(L, y, m, has_m, constant)  # eq. 16, clipped
    r = np.empty(n)
    for i in range(n):
        r[i] = y[i] - c - beta * m[i] if has_m else y[i] - c
    alpha = np.empty(n)
    _solve(L, r, alpha)  # Ky^-1 (y - c - beta m)
    quad, log_det = 0.0, 0.0
    for i in range(n):
        quad += r[i] * alpha[i]
        log_det += math.log(L[i, i])
    lml = -0.5 * quad - log_det - 0.5 * n * _LOG_2PI  # eq. 15
    _inverse_from_factor(L, info)  # Ky^-1 (dpotri), over L's lower triangle
    if info[0] != 0:
        return np.inf, False
    # d lml / d theta = 1/2 sum(W * dKy/dtheta), W = alpha alpha^T - Ky^-1 (gp._objective; envelope theorem),
    # summed over the lower triangle, the strict part twice.
    sum_wk, trace_w = 0.0, 0.0
    sum_wkd = np.zeros(p)
    for i in range(n):
        for j in range(i + 1):
            w = alpha[i] * alpha[j] - L[i, j]
            weight = 1.0 if i == j else 2.0
            wk = weight * w * Kf[i, j]
            sum_wk += wk
            for q in range(p):
                sum_wkd[q] += wk * D2[q, i, j]
            if i == j:
                trace_w += w
    grad[0] = -0.5 * sum_wk  # dKy/dlog sf2 = Kf
    for q in range(p):
        grad[q + 1] = -0.5 * sum_wkd[q] * inv_l2[q]  # dKy/dlog l_q = Kf * D2_q / l_q^2
    grad[p + 1] = -0.5 * sn2 * trace_w  # dKy/dlog sn2 = sn2 I
    return -lml, True


@numba.njit(cache=True, nogil=True)
def _minimize(
    x0, lo, hi, D2, y, m, has_m, constant, ftol, gtol, max_iterations
):  # pragma: no cover - compiled
    """quasi_newton.projected_quasi_newton of :func:`negative_lml_and_grad` inside [lo, hi] from x0:
    (x, value, ok, evaluations). ok is False when the objective failed at the start."""
    P = x0.shape[0]
    x_eval = np.empty(P)
    value = np.empty(1)
    gradient = np.empty(P)
    x = np.empty(P)
    status = np.empty(2)
    evaluations = 0
    for _ in projected_quasi_newton(
        x0, lo, hi, ftol, gtol, max_iterations, x_eval, value, gradient, x, status
    ):
        f, ok = negative_lml_and_grad(x_eval, D2, y, m, has_m, constant, gradient)
        value[0] = f if ok else np.inf
        evaluations += 1
    return x, status[0], status[1] > 0.0, evaluations


@numba.njit(cache=True, nogil=True)
def minimize_from_starts(
    starts, lo, hi, D2, y, m, has_m, constant, ftol, gtol, max_iterations
):  # pragma: no cover - compiled
    """:func:`_minimize` from each row of ``starts``: the best optimum (x, value) and the evaluations of all
    starts; value is inf when every start failed."""
    best_x = starts[0].copy()
    best_f = np.inf
    total = 0
    for s in range(starts.shape[0]):
        x, f, ok, evaluations = _minimize(
            starts[s], lo, hi, D2, y, m, has_m, constant, ftol, gtol, max_iterations
        )
        total += evaluations
        if ok and math.isfinite(f) and f < best_f:
            best_x, best_f = x, f
    return best_x, best_f, total


def warm_up() -> None:
    """Compile the fit (or load it from numba's cache) now rather than in the first ask: the Dockerfile and
    the test suite call it."""
    from mboa.service.optimizer.gp import fit_gp

    fit_gp(np.array([[0.0], [0.5], [1.0]]), np.array([0.0, 1.0, 0.0]), restarts=1)
