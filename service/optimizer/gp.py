"""Gaussian-process regression for BOA and MBOA (Wilson, Fern & Tadepalli, ECML 2010, sections 2-3, 4.1).

What this module holds:

- the squared-exponential kernel of eq. 17, ``k(a, b) = sf2 * exp(-0.5 * rho * |a - b|^2)`` with
  ``rho = 1 / length**2`` and a signal variance ``sf2`` (the paper's kernel has ``sf2 = 1`` and a hand-tuned
  ``rho``; we fit both), with one length scale (``"se"``, as in the paper) or one per input dimension
  (``"se_ard"``); and the Matern kernel of smoothness 5/2 on the same scaled distance,
  ``k(a, b) = sf2 * (1 + s + s^2 / 3) * exp(-s)`` with ``s = sqrt(5) |a - b| / length`` (``"matern52"``,
  ``"matern52_ard"``; not in the paper: Rasmussen & Williams 2006, eq. 4.17, the kernel of Snoek et al.
  2012 and of Optuna's GPSampler), whose samples are twice differentiable where the se kernel's are
  infinitely so;
- the log marginal likelihood of eq. 15, written properly: ``y ~ N(beta * m, K + noise * I)``, where the
  paper's ``K^-1`` in the quadratic form is read as ``(K + noise I)^-1`` to match its determinant term;
- the closed-form beta of eq. 16 (the weight of the model-based mean of eq. 14), clipped to [0, 1];
- maximum-marginal-likelihood fitting of the hyperparameters (with beta profiled out for MBOA), or maximum a
  posteriori under a prior on them (prior.py), using L-BFGS-B and analytic gradients, each evaluation from
  one Cholesky factor of ``K + noise I``: eq. 15 by
  triangular solves, and the ``(K + noise I)^-1`` its gradient needs by LAPACK ``dpotri`` from the same
  factor (no solve against the identity);
- the GP posterior: mean eq. 12 with beta (section 3.3; eq. 8 when there is no prior mean) and
  variance eq. 13 (= eq. 9).

Conventions: inputs live in ``[-1, 1]^d`` (paper, 4.1). Targets ``y`` and the prior mean ``m`` are expected
to be pre-scaled by the caller to O(1), by dividing both by one positive constant (this leaves beta of
eq. 16 unchanged). All matrices are factorized by Cholesky; when ``K + noise I`` is numerically not positive
definite a small diagonal jitter is added (see :data:`JITTER_START`). Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.linalg import LinAlgError, cho_solve, cholesky, lapack, solve_triangular
from scipy.optimize import minimize
from scipy.spatial.distance import cdist

from mboa.service.optimizer.prior import log_prior

__all__ = [
    "KERNELS",
    "LENGTH_SCALE_BOUNDS",
    "SIGNAL_VARIANCE_BOUNDS",
    "NOISE_VARIANCE_BOUNDS",
    "Hyperparameters",
    "GPFit",
    "GPPosterior",
    "kernel_matrix",
    "kernel_family",
    "log_marginal_likelihood",
    "profiled_beta",
    "profiled_mean",
    "fit_gp",
    "at_bounds",
    "best_of_starts",
    "fixed_gp_fit",
]

KERNELS: tuple[str, ...] = ("se", "se_ard", "matern52", "matern52_ard")
#: The kernels' profiles k / sf2 as functions of the scaled squared distance r2 = sum_k (a_k - b_k)^2 / l_k^2.
FAMILIES: tuple[str, ...] = ("se", "matern52")
_SQRT5 = float(np.sqrt(5.0))


def kernel_family(kernel: str) -> str:
    """``"se"`` or ``"matern52"``: the profile of a kernel name of :data:`KERNELS` (``_ard`` dropped)."""
    if kernel not in KERNELS:
        raise ValueError(f"unknown kernel {kernel!r}; expected one of {KERNELS}")
    return kernel.removesuffix("_ard")


def _is_ard(kernel: str) -> bool:
    return kernel.endswith("_ard")


def profile(r2: np.ndarray, family: str) -> np.ndarray:
    """k / sf2 at scaled squared distances ``r2``: eq. 17's ``exp(-r2 / 2)`` (se) or the Matern 5/2 profile
    ``(1 + s + s^2 / 3) exp(-s)``, ``s = sqrt(5 r2)`` (Rasmussen & Williams, eq. 4.17)."""
    if family == "se":
        return np.exp(-0.5 * r2)
    s = _SQRT5 * np.sqrt(r2)
    return (1.0 + s + s * s / 3.0) * np.exp(-s)


# --- Hyperparameter bounds (the box searched by fit_gp, in log space) ---------------------------------------
#: Length scale. Inputs live in [-1, 1]^d, so the box is 2 wide per dimension. 0.01 (1/200 of the width) is
#: below anything a realistic number of episodes (n <= ~1000) can resolve: there the kernel is already
#: white noise at the sample spacing. 100 is 50x the width: at 100 the correlation across the whole box is
#: >= exp(-0.5 * (2 sqrt(d) / 100)^2) > 0.99 for d <= 10, i.e. the GP is effectively constant / quadratic;
#: it lies above the centre of the dimension-scaled prior (prior.py, 8.2 sqrt(d) in our units) for every d
#: up to 100, so that prior is not cut off by the box.
LENGTH_SCALE_BOUNDS: tuple[float, float] = (0.01, 100.0)
#: Signal variance. y is pre-scaled to O(1) by the caller, so a signal standard deviation between 0.01 and
#: 100 covers everything from "almost no residual left" (a good MBOA model) to a badly mis-scaled target.
SIGNAL_VARIANCE_BOUNDS: tuple[float, float] = (1e-4, 1e4)
#: Noise variance. Episodic returns are Monte-Carlo noisy; with y of O(1) a noise standard deviation of
#: 1e-3 (variance 1e-6) is below any meaningful resolution, while allowing smaller values only worsens the
#: conditioning of K + noise I (ratio signal / noise <= 1e10 here) without changing predictions. The upper
#: bound 10 (sd ~3) allows "everything is noise" for O(1) data.
NOISE_VARIANCE_BOUNDS: tuple[float, float] = (1e-6, 10.0)

#: Jitter policy: when the Cholesky factorization of K + noise I fails, ``JITTER_START * mean(diag)`` is
#: added to the diagonal and multiplied by 10 until the factorization succeeds or the jitter would exceed
#: ``JITTER_MAX * mean(diag)``, at which point the failure is raised. Inside the bounds above this is only
#: reached for (near-)duplicate inputs with a tiny noise variance; the jitter then acts as extra noise.
JITTER_START: float = 1e-10
JITTER_MAX: float = 1e-3

#: L-BFGS-B's relative tolerance on eq. 15 between iterations: a fit stops when a step improves the
#: likelihood by less than ``LIKELIHOOD_FTOL * max(1, |eq. 15|)``. At 1e-12 (before) a fit at 400 trials could
#: spend three quarters of its evaluations on steps of ~1e-8 nats, the rounding noise of eq. 15 there (a
#: Branin fit: 99 evaluations, within 1e-6 nats of its optimum after 24; 26 at 1e-10). On the 90 fits of
#: docs/results/gp_fit_tolerance.md (25-400 trials) it saved 6-29 % of the evaluations, and eq. 15 at the
#: fitted hyperparameters moved by at most 6.9e-8 nats.
LIKELIHOOD_FTOL: float = 1e-10
_LOG_2PI = float(np.log(2.0 * np.pi))


# --- Hyperparameters and kernel (eq. 17) --------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Hyperparameters:
    """GP kernel hyperparameters.

    Attributes
    ----------
    signal_variance : float
        ``sf2``, the prior variance of the latent function (eq. 17 has ``sf2 = 1``).
    length_scales : numpy.ndarray
        Shape ``(1,)`` for ``"se"`` (eq. 17's single ``rho = 1 / length**2``) or ``(d,)`` for ``"se_ard"``.
        Stored as a read-only float array.
    noise_variance : float
        Observation-noise variance added to the diagonal of K.
    family : {"se", "matern52"}
        The kernel's profile (:func:`profile`): eq. 17's squared exponential (the default) or Matern 5/2.
    """

    signal_variance: float
    length_scales: np.ndarray
    noise_variance: float
    family: str = "se"

    def __post_init__(self) -> None:
        ls = np.array(self.length_scales, dtype=float).reshape(-1)
        if ls.size == 0 or not np.all(np.isfinite(ls)) or np.any(ls <= 0):
            raise ValueError(f"length_scales must be a non-empty vector of positive numbers, got {ls!r}")
        ls.setflags(write=False)
        object.__setattr__(self, "length_scales", ls)
        for name in ("signal_variance", "noise_variance"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite non-negative number, got {value!r}")
            object.__setattr__(self, name, value)
        if self.signal_variance <= 0:
            raise ValueError("signal_variance must be positive")
        if self.family not in FAMILIES:
            raise ValueError(f"unknown kernel family {self.family!r}; expected one of {FAMILIES}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Hyperparameters):
            return NotImplemented
        return (
            self.signal_variance == other.signal_variance
            and self.noise_variance == other.noise_variance
            and np.array_equal(self.length_scales, other.length_scales)
            and self.family == other.family
        )

    def __hash__(self) -> int:
        return hash(
            (self.signal_variance, tuple(self.length_scales.tolist()), self.noise_variance, self.family)
        )

    @property
    def kernel(self) -> str:
        """The kernel's name in :data:`KERNELS`: the family, with ``_ard`` where there are several length
        scales."""
        return self.family if self.length_scales.size == 1 else f"{self.family}_ard"

    @property
    def rho(self) -> np.ndarray:
        """Eq. 17's scaling parameter(s), ``rho = 1 / length_scales**2``."""
        return 1.0 / self.length_scales**2


def kernel_matrix(XA: np.ndarray, XB: np.ndarray, hp: Hyperparameters) -> np.ndarray:
    """The kernel matrix: ``signal_variance * profile(sum(((a - b) / length_scales)**2))``, eq. 17 with
    ``rho = 1 / length**2`` for the se family, Matern 5/2 for ``hp.family`` "matern52" (:func:`profile`).
    A length-scale vector of shape ``(1,)`` gives the isotropic kernel (``"se"``, ``"matern52"``), one of
    shape ``(d,)`` the ARD kernel (``"se_ard"``, ``"matern52_ard"``).

    Parameters
    ----------
    XA : numpy.ndarray, shape (na, d)
    XB : numpy.ndarray, shape (nb, d)
    hp : Hyperparameters

    Returns
    -------
    numpy.ndarray, shape (na, nb)
    """
    XA = _as_matrix(XA, "XA")
    XB = _as_matrix(XB, "XB")
    if XA.shape[1] != XB.shape[1]:
        raise ValueError(f"XA and XB have different dimensions: {XA.shape[1]} != {XB.shape[1]}")
    _check_length_scales(hp, XA.shape[1])
    # cdist computes differences directly (no |a|^2 + |b|^2 - 2ab cancellation), so k(x, x) = sf2 exactly.
    sq = cdist(XA / hp.length_scales, XB / hp.length_scales, "sqeuclidean")
    return hp.signal_variance * profile(sq, hp.family)


# --- Linear algebra helpers ---------------------------------------------------------------------------------
def _as_matrix(X: np.ndarray, name: str) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array of shape (n, d), got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return X


def _as_vector(v: np.ndarray | None, n: int, name: str) -> np.ndarray:
    if v is None:
        return np.zeros(n)
    v = np.asarray(v, dtype=float).reshape(-1)
    if v.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return v


def _check_length_scales(hp: Hyperparameters, d: int) -> None:
    if hp.length_scales.size not in (1, d):
        raise ValueError(
            f"length_scales has {hp.length_scales.size} entries, expected 1 (isotropic) or {d} (ARD)"
        )


def _cholesky_with_jitter(Ky: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of ``Ky``, adding diagonal jitter if needed (see :data:`JITTER_START`)."""
    try:
        return cholesky(Ky, lower=True, check_finite=False)
    except LinAlgError:
        pass
    scale = float(np.mean(np.diag(Ky))) if Ky.size else 1.0
    scale = scale if np.isfinite(scale) and scale > 0 else 1.0
    jitter = JITTER_START * scale
    while jitter <= JITTER_MAX * scale:
        try:
            return cholesky(Ky + jitter * np.eye(Ky.shape[0]), lower=True, check_finite=False)
        except LinAlgError:
            jitter *= 10.0
    raise LinAlgError("K + noise I is not positive definite even with jitter")


def _factor(X: np.ndarray, hp: Hyperparameters) -> tuple[np.ndarray, bool]:
    """``cho_solve``-ready factor ``(L, True)`` of ``Ky = K + noise I``."""
    Ky = kernel_matrix(X, X, hp)
    Ky[np.diag_indices_from(Ky)] += hp.noise_variance
    return _cholesky_with_jitter(Ky), True


# --- beta (eq. 14-16) and the likelihood (eq. 15) -----------------------------------------------------------
def profiled_beta(
    chol_factor: tuple[np.ndarray, bool] | Callable[[np.ndarray], np.ndarray],
    y: np.ndarray,
    prior_mean: np.ndarray,
) -> tuple[float, bool]:
    """Maximum-likelihood weight of the model-based mean (eq. 16), clipped to [0, 1].

    ``beta = y^T Ky^-1 m / (m^T Ky^-1 m)`` with ``Ky = K + noise I``: the stationary point of eq. 15 in beta.
    The clipping to [0, 1] is the range implied by eq. 14 (a convex combination); since eq. 15 is a concave
    quadratic in beta, the clipped value is the constrained maximizer.

    Parameters
    ----------
    chol_factor : tuple (numpy.ndarray, bool) or callable
        Cholesky factor of ``Ky`` as accepted by :func:`scipy.linalg.cho_solve`, e.g. ``(L, True)`` from
        ``scipy.linalg.cholesky(Ky, lower=True)`` or the output of ``scipy.linalg.cho_factor(Ky)``; or a
        function ``v -> Ky^-1 v`` (the behaviour kernel solves by an eigendecomposition).
    y : numpy.ndarray, shape (n,)
        Observed (scaled) returns.
    prior_mean : numpy.ndarray, shape (n,)
        Model-based mean ``m(D, theta_i)`` (eq. 11) at the observed points, on the same scale as ``y``.

    Returns
    -------
    beta : float
        In [0, 1].
    was_clipped : bool
        True when eq. 16 fell outside [0, 1], or when ``m^T Ky^-1 m`` is ~0 (``m`` all zeros), in which case
        ``beta = 0``.
    """
    y = np.asarray(y, dtype=float).reshape(-1)
    m = np.asarray(prior_mean, dtype=float).reshape(-1)
    scale = float(np.max(np.abs(m))) if m.size else 0.0
    if not np.isfinite(scale) or scale == 0.0:
        return 0.0, True
    # Scale-invariant evaluation of eq. 16: with m_s = m / max|m|, m_s^T Ky^-1 m_s >= 1 / lambda_max(Ky) > 0.
    m_s = m / scale
    Kinv_m = chol_factor(m_s) if callable(chol_factor) else cho_solve(chol_factor, m_s, check_finite=False)
    denom = float(m_s @ Kinv_m)
    if not np.isfinite(denom) or denom <= 0.0:
        return 0.0, True
    raw = float(y @ Kinv_m) / denom / scale
    if not np.isfinite(raw):
        return (1.0 if raw > 0 else 0.0), True
    beta = min(max(raw, 0.0), 1.0)
    return beta, beta != raw


def profiled_mean(
    chol_factor: tuple[np.ndarray, bool] | Callable[[np.ndarray], np.ndarray],
    y: np.ndarray,
    prior_mean: np.ndarray | None,
    constant: bool,
) -> tuple[float, float, bool]:
    """The prior mean's coefficients that maximize eq. 15 at given hyperparameters: ``(c, beta, clipped)``.

    The mean is ``c + beta * m`` (eq. 14 with f a GP of constant mean, ``c`` standing for (1 - beta) times
    it). Without ``constant``, c = 0 and beta is :func:`profiled_beta` (eq. 16; 0 without ``prior_mean``).
    With it, c is free and the pair is the generalized least-squares fit of y on [1, m] under Ky (the
    stationary point of eq. 15): ``c = 1^T Ky^-1 y / 1^T Ky^-1 1`` without m; with m, the 2 x 2 normal
    equations, beta clipped to [0, 1] and c the best at that beta (eq. 15 is a concave quadratic in (c,
    beta), so the clipped pair is the constrained maximizer). Where m is constant over the data (up to
    round-off) beta is not identifiable from c and is 0, reported as clipped.
    """
    if not constant:
        if prior_mean is None:
            return 0.0, 0.0, False
        beta, clipped = profiled_beta(chol_factor, y, prior_mean)  # eq. 16
        return 0.0, beta, clipped
    y = np.asarray(y, dtype=float).reshape(-1)

    def solve(v: np.ndarray) -> np.ndarray:  # Ky^-1 v
        return chol_factor(v) if callable(chol_factor) else cho_solve(chol_factor, v, check_finite=False)

    kinv_1 = solve(np.ones_like(y))
    s11, s1y = float(np.sum(kinv_1)), float(y @ kinv_1)
    if prior_mean is None:
        return s1y / s11, 0.0, False
    m = np.asarray(prior_mean, dtype=float).reshape(-1)
    scale = float(np.max(np.abs(m))) if m.size else 0.0
    if not np.isfinite(scale) or scale == 0.0:
        return s1y / s11, 0.0, True
    m_s = m / scale  # scale-invariant, as in profiled_beta
    kinv_m = solve(m_s)
    s1m, smm, smy = float(np.sum(kinv_m)), float(m_s @ kinv_m), float(y @ kinv_m)
    determinant = s11 * smm - s1m**2  # >= 0 (Cauchy-Schwarz in the Ky^-1 inner product)
    if not np.isfinite(determinant) or determinant <= 1e-12 * s11 * smm:
        return s1y / s11, 0.0, True
    raw = (s11 * smy - s1m * s1y) / determinant / scale
    beta = min(max(raw, 0.0), 1.0) if np.isfinite(raw) else (1.0 if raw > 0 else 0.0)
    c = (s1y - beta * scale * s1m) / s11  # the best c at that beta
    return float(c), float(beta), beta != raw


def log_marginal_likelihood(
    X: np.ndarray,
    y: np.ndarray,
    prior_mean: np.ndarray | None,
    hp: Hyperparameters,
    beta: float,
    constant: float = 0.0,
) -> float:
    """Log marginal likelihood of eq. 15, written properly.

    ``log N(y; c + beta * m, Ky) = -1/2 r^T Ky^-1 r - 1/2 log|Ky| - n/2 log(2 pi)`` with
    ``r = y - c - beta m`` and ``Ky = K + noise I`` (the paper writes ``K^-1`` in the quadratic form; it is
    the same ``Ky`` as in the determinant; c = 0 in the paper).

    Parameters
    ----------
    X : numpy.ndarray, shape (n, d)
    y : numpy.ndarray, shape (n,)
    prior_mean : numpy.ndarray of shape (n,) or None
        ``m`` at ``X``; None means zero (BOA).
    hp : Hyperparameters
    beta : float
    constant : float
        c, the prior mean's constant (``gp.mean: constant``); 0 for the paper's mean.

    Returns
    -------
    float
    """
    X = _as_matrix(X, "X")
    n = X.shape[0]
    y = _as_vector(y, n, "y")
    m = _as_vector(prior_mean, n, "prior_mean")
    L, lower = _factor(X, hp)
    r = y - constant - beta * m
    alpha = cho_solve((L, lower), r, check_finite=False)
    return float(-0.5 * r @ alpha - np.sum(np.log(np.diag(L))) - 0.5 * n * _LOG_2PI)


# --- Fitting (maximum of eq. 15, beta profiled by eq. 16) ---------------------------------------------------
@dataclass(frozen=True)
class GPFit:
    """Result of :func:`fit_gp`.

    Attributes
    ----------
    hyperparameters : Hyperparameters
    beta : float
        Eq. 16 at the fitted hyperparameters, clipped to [0, 1]; 0.0 when there is no prior mean (BOA).
    beta_clipped : bool
        Whether eq. 16 was clipped (always False for BOA).
    log_marginal_likelihood : float
        Eq. 15 at (hyperparameters, beta, constant).
    constant : float
        c of the prior mean c + beta * m (:func:`profiled_mean`): 0 unless fitted with a constant mean.
    log_prior : float
        The hyperparameter prior's log density (prior.py) at the fit; 0 for maximum likelihood.
    at_bounds : tuple of str
        The hyperparameters the fit left on a bound of its box (:func:`at_bounds`); empty for fixed ones.
    """

    hyperparameters: Hyperparameters
    beta: float
    beta_clipped: bool
    log_marginal_likelihood: float
    constant: float = 0.0
    log_prior: float = 0.0
    at_bounds: tuple[str, ...] = ()


def _pairwise_sq_diffs(X: np.ndarray, kernel: str) -> np.ndarray:
    """Squared differences for the gradient: shape (n, n, 1) summed over dimensions for an isotropic kernel,
    (n, n, d) per dimension for an ARD one."""
    X = _as_matrix(X, "X")
    kernel_family(kernel)  # a known name
    if not _is_ard(kernel):
        return cdist(X, X, "sqeuclidean")[:, :, None]
    return (X[:, None, :] - X[None, :, :]) ** 2


def _theta_to_hp(theta: np.ndarray, family: str = "se") -> Hyperparameters:
    """theta = [log signal_variance, log length_scales..., log noise_variance]."""
    return Hyperparameters(float(np.exp(theta[0])), np.exp(theta[1:-1]), float(np.exp(theta[-1])), family)


def _hp_to_theta(hp: Hyperparameters) -> np.ndarray:
    return np.concatenate(
        [[np.log(hp.signal_variance)], np.log(hp.length_scales), [np.log(hp.noise_variance)]]
    )


class _PairTerms:
    """What every likelihood evaluation of one fit shares, computed once per :func:`fit_gp` call.

    ``D2`` holds the squared input differences, ``|x_i - x_j|^2`` of shape (n, n) for an isotropic kernel and
    the per-dimension ``(x_ik - x_jk)^2`` flattened to shape (n * n, d) for an ARD one, so that the scaled
    distance r2 is one scaling or one matrix-vector product, never an (n, n, d) einsum.
    ``weights`` is 1 on the diagonal, 2 above it and 0 below: for symmetric ``S`` and ``B``, ``sum(S * B) =
    sum(U * weights * B)`` whenever ``U`` agrees with ``S`` on and above the diagonal, which is all LAPACK's
    ``dpotri`` returns of ``Ky^-1``; ``weighted_D2`` is ``weights * D2``. ``Kf`` and ``Ky`` are buffers
    reused by every evaluation; ``G`` (Matern only) the length scales' gradient weight (``signal_kernel``).
    """

    def __init__(self, X: np.ndarray, kernel: str) -> None:
        self.family = kernel_family(kernel)
        D2 = _pairwise_sq_diffs(X, kernel)
        n, p = D2.shape[0], D2.shape[2]
        self.n, self.n_length = n, p
        self.D2 = D2[:, :, 0] if p == 1 else D2.reshape(n * n, p)
        self.weights = np.triu(np.full((n, n), 2.0), 1)
        self.weights[np.diag_indices(n)] = 1.0
        if p == 1:
            self.weighted_D2 = self.weights * self.D2
        else:
            self.weighted_D2 = (self.weights[:, :, None] * D2).reshape(n * n, p)
        self.Kf = np.empty((n, n))
        self.Ky = np.empty((n, n))
        self.G = self.Kf if self.family == "se" else np.empty((n, n))

    def signal_kernel(self, sf2: float, inv_l2: np.ndarray) -> np.ndarray:
        """``Kf = sf2 * profile(r2)``, ``r2 = sum_k rho_k D2_k`` (``rho_k = 1 / l_k^2``; eq. 17 times sf2 for
        se), in ``self.Kf``; and ``G = -2 sf2 profile'(r2)`` in ``self.G``, so that dKf / dlog l_k =
        G * rho_k * D2_k: G is Kf itself for se, ``(5/3) sf2 (1 + s) exp(-s)`` for Matern 5/2."""
        Kf = self.Kf
        if self.n_length == 1:
            np.multiply(self.D2, inv_l2[0], out=Kf)
        else:
            np.matmul(self.D2, inv_l2, out=Kf.reshape(-1))
        if self.family == "se":
            Kf *= -0.5
            np.exp(Kf, out=Kf)
            Kf *= sf2
            return Kf
        s = np.sqrt(Kf, out=Kf)
        s *= _SQRT5
        decay = np.exp(-s)
        np.multiply(decay, (5.0 / 3.0) * sf2 * (1.0 + s), out=self.G)
        np.multiply(decay, sf2 * (1.0 + s + s * s / 3.0), out=Kf)
        return Kf

    def symmetric_sums(self, U: np.ndarray) -> tuple[float, np.ndarray]:
        """``sum_ij S_ij`` and ``sum_ij S_ij D2_ijk`` for every length scale k, for the symmetric ``S`` that
        ``U`` holds on and above its diagonal (below it is ignored)."""
        total = float(np.vdot(U, self.weights))
        if self.n_length == 1:
            return total, np.array([np.vdot(U, self.weighted_D2)])
        return total, U.reshape(-1) @ self.weighted_D2


def _lower_factor_in_place(Ky: np.ndarray, Kf: np.ndarray, sn2: float) -> np.ndarray:
    """Lower Cholesky factor of the symmetric ``Ky = Kf + sn2 I`` by LAPACK ``dpotrf``, overwriting ``Ky``.

    Returns a Fortran-ordered view of ``Ky``'s memory whose lower triangle is ``L`` (the strict upper triangle
    keeps ``Ky``'s values). When ``Ky`` is numerically not positive definite, the jitter of
    :func:`_cholesky_with_jitter` is added exactly as there (``Ky`` is rebuilt from ``Kf`` first).
    """
    # Ky is symmetric, so its C-ordered memory read in Fortran order (Ky.T) is Ky itself: no copy.
    c, info = lapack.dpotrf(Ky.T, lower=1, clean=0, overwrite_a=1)
    if info == 0:
        return c
    if info < 0:
        raise ValueError(f"dpotrf: illegal argument {-info}")
    np.copyto(Ky, Kf)
    Ky[np.diag_indices_from(Ky)] += sn2
    return np.asfortranarray(_cholesky_with_jitter(Ky))


def _objective(
    theta: np.ndarray,
    terms: _PairTerms,
    y: np.ndarray,
    prior_mean: np.ndarray | None,
    constant_mean: bool = False,
) -> tuple[float, np.ndarray, float, bool, float]:
    """Negative profiled log marginal likelihood (eq. 15), its gradient in theta, the profiled beta (eq. 16),
    whether it was clipped, and the profiled constant c (:func:`profiled_mean`; 0 without ``constant_mean``).

    ``theta = [log sf2, log l_1..l_p, log noise]``; ``terms`` is the :class:`_PairTerms` of the inputs. One
    Cholesky factorization ``Ky = L L^T`` gives the likelihood; ``Ky^-1``, which the gradient needs, comes
    from the same factor by ``dpotri`` (a third of the cost of solving ``L L^T Z = I``).
    """
    n = y.shape[0]
    sf2 = np.exp(theta[0])
    inv_l2 = np.exp(-2.0 * theta[1:-1])
    sn2 = np.exp(theta[-1])
    Kf = terms.signal_kernel(sf2, inv_l2)  # eq. 17 times sf2
    Ky = terms.Ky
    np.copyto(Ky, Kf)
    Ky.reshape(-1)[:: n + 1] += sn2  # Ky = K + noise I
    L = _lower_factor_in_place(Ky, Kf, sn2)
    factor = (L, True)
    c, beta, clipped = profiled_mean(factor, y, prior_mean, constant_mean)  # eq. 16, clipped
    r = y - c if prior_mean is None else y - c - beta * prior_mean
    alpha = cho_solve(factor, r, check_finite=False)  # Ky^-1 (y - c - beta m)
    lml = -0.5 * r @ alpha - np.sum(np.log(np.diag(L))) - 0.5 * n * _LOG_2PI  # eq. 15
    # d lml / d theta_j = 1/2 tr((alpha alpha^T - Ky^-1) dKy/dtheta_j) = 1/2 sum(W * dKy/dtheta_j) at fixed
    # (c, beta), W = alpha alpha^T - Ky^-1. By the envelope theorem this is also the gradient of the profiled
    # function max_(c, beta) lml: in the interior its derivatives in c and beta are 0, and where beta is
    # clipped it is locally constant (and c the best at it). dpotri overwrites L's triangle with Ky^-1's; seen
    # in C order (.T) it is the upper triangle.
    Kinv, info = lapack.dpotri(L, lower=1, overwrite_c=1)
    if info != 0:
        raise LinAlgError(f"dpotri failed (info {info})")
    U = Kinv.T  # C-ordered; on and above the diagonal equal to Ky^-1 (below: finite leftovers of Ky)
    trace_W = alpha @ alpha - np.trace(U)
    np.subtract(np.outer(alpha, alpha), U, out=U)  # W on and above the diagonal
    if terms.family == "se":
        U *= Kf  # W * Kf on and above the diagonal (G is Kf)
        sum_WK, sum_WG_D2 = terms.symmetric_sums(U)
    else:
        sum_WK = float(np.vdot(U * Kf, terms.weights))
        U *= terms.G
        _, sum_WG_D2 = terms.symmetric_sums(U)
    grad = np.empty_like(theta)
    grad[0] = 0.5 * sum_WK  # dKy/dlog sf2 = Kf
    grad[1:-1] = 0.5 * sum_WG_D2 * inv_l2  # dKy/dlog l_k = G * D2_k / l_k^2 (G = Kf for se)
    grad[-1] = 0.5 * sn2 * trace_W  # dKy/dlog sn2 = sn2 I
    return -float(lml), -grad, beta, clipped, c


def _negative_log_posterior_and_grad(
    theta: np.ndarray,
    terms: _PairTerms,
    y: np.ndarray,
    prior_mean: np.ndarray | None,
    constant_mean: bool,
    prior: str,
    dimension: int,
) -> tuple[float, np.ndarray]:
    """Minus (the profiled, when ``prior_mean`` is given or ``constant_mean``, eq. 15 plus the log prior of
    prior.py) and its analytic gradient in ``theta = [log sf2, log l_1..l_p, log noise]``: the function
    L-BFGS-B minimizes in :func:`fit_gp` (``prior`` "none": the paper's maximum likelihood)."""
    theta = np.asarray(theta, dtype=float)
    value, grad, *_ = _objective(theta, terms, y, prior_mean, constant_mean)
    if prior == "none":
        return value, grad
    prior_value, prior_grad = log_prior(theta, prior, dimension)
    return value - prior_value, grad - prior_grad


def at_bounds(theta: np.ndarray, bounds: np.ndarray) -> tuple[str, ...]:
    """The hyperparameters of ``theta`` that sit on a bound of the fit's box (within 1e-6 in log units), as
    ``"signal_variance_low"``, ``"length_scale_high"``, ``"length_scale_3_low"`` (se_ard) or
    ``"noise_variance_low"``: a fit there is limited by the box, not by the data."""
    p = len(theta) - 2
    names = ["signal_variance"] + (["length_scale"] if p == 1 else [f"length_scale_{k}" for k in range(p)])
    names.append("noise_variance")
    hits = []
    for name, value, (low, high) in zip(names, theta, bounds, strict=True):
        if value <= low + 1e-6:
            hits.append(f"{name}_low")
        elif value >= high - 1e-6:
            hits.append(f"{name}_high")
    return tuple(hits)


def _log_bounds(n_length: int) -> np.ndarray:
    rows = [SIGNAL_VARIANCE_BOUNDS] + [LENGTH_SCALE_BOUNDS] * n_length + [NOISE_VARIANCE_BOUNDS]
    return np.log(np.array(rows, dtype=float))


def _default_theta(
    X: np.ndarray,
    y: np.ndarray,
    prior_mean: np.ndarray | None,
    n_length: int,
    constant_mean: bool = False,
) -> np.ndarray:
    """A sensible starting point: signal variance = mean square of the residual after a least-squares beta
    (and, with ``constant_mean``, after its mean), noise = 1 % of it, length scale 0.5 sqrt(d) (about 60 % of
    the mean distance between random points of [-1, 1]^d)."""
    d = X.shape[1]
    r = y
    if prior_mean is not None and np.any(prior_mean):
        b = float(np.clip((y @ prior_mean) / (prior_mean @ prior_mean), 0.0, 1.0))
        r = y - b * prior_mean
    if constant_mean and r.size:
        r = r - np.mean(r)
    sf2 = float(np.mean(r**2)) if r.size else 1.0
    sf2 = sf2 if np.isfinite(sf2) and sf2 > 1e-3 else 1.0
    return np.concatenate([[np.log(sf2)], np.full(n_length, np.log(0.5 * np.sqrt(d))), [np.log(0.01 * sf2)]])


def _initial_theta(initial: GPFit | Hyperparameters, n_length: int) -> np.ndarray:
    hp = initial.hyperparameters if isinstance(initial, GPFit) else initial
    ls = hp.length_scales
    if ls.size != n_length:  # switching kernels: repeat a single scale / take the geometric mean
        ls = np.full(n_length, np.exp(np.mean(np.log(ls))))
    return _hp_to_theta(Hyperparameters(hp.signal_variance, ls, max(hp.noise_variance, 1e-300)))


def fit_gp(
    X: np.ndarray,
    y: np.ndarray,
    prior_mean: np.ndarray | None = None,
    *,
    kernel: str = "se",
    restarts: int = 5,
    rng: np.random.Generator | int | None = None,
    initial: GPFit | Hyperparameters | None = None,
    constant_mean: bool = False,
    prior: str = "none",
    subset: int | None = None,
) -> GPFit:
    """Fit hyperparameters by maximum marginal likelihood (eq. 15), or maximum a posteriori under one of
    prior.py's priors, profiling beta (eq. 16) for MBOA.

    L-BFGS-B with analytic gradients over ``log signal_variance``, ``log length_scales`` and
    ``log noise_variance`` inside the box :data:`SIGNAL_VARIANCE_BOUNDS`, :data:`LENGTH_SCALE_BOUNDS`,
    :data:`NOISE_VARIANCE_BOUNDS`, from ``restarts`` starting points; the best optimum is returned.
    When ``prior_mean`` is given, beta is eq. 16 clipped to [0, 1] for every hyperparameter setting, so the
    function maximized is ``max_beta L(hp, beta)``.

    Parameters
    ----------
    X : numpy.ndarray, shape (n, d)
        Inputs, expected in [-1, 1]^d. ``n >= 1``.
    y : numpy.ndarray, shape (n,)
        Returns, pre-scaled by the caller to O(1).
    prior_mean : numpy.ndarray of shape (n,) or None
        Model-based mean at ``X`` (eq. 11), on the same scale as ``y`` (MBOA). None means BOA: zero mean,
        beta = 0.
    kernel : {"se", "se_ard", "matern52", "matern52_ard"}
        eq. 17's squared exponential or Matern 5/2 (:func:`profile`), with one length scale or one per
        dimension.
    restarts : int
        Number of starting points (>= 1). The first is ``initial`` if given (a warm start from a previous
        fit, clipped into the bounds), else :func:`_default_theta`; the others are drawn log-uniformly
        inside the bounds from ``rng``.
    rng : numpy.random.Generator, int or None
        Source of the random starting points (passed to :func:`numpy.random.default_rng`).
    initial : GPFit or Hyperparameters or None
        Warm start. A length-scale vector of the wrong size (kernel switched) is replaced by its geometric
        mean repeated.
    constant_mean : bool
        The prior mean is c + beta * m with the constant c profiled too (:func:`profiled_mean`); without it
        c = 0, the paper's.
    prior : {"none", "gamma", "lognormal"}
        The hyperparameter prior (prior.py) whose log density is added to eq. 15; "none" (the default here):
        maximum likelihood, the paper's.
    subset : int or None
        With more than ``subset`` observations, the hyperparameters are fitted to ``subset`` of them drawn
        without replacement from ``rng`` (after the restarts' points), the subset-of-data estimate of
        Rasmussen & Williams (2006, section 8.3.2): each evaluation then costs a Cholesky factor of that
        size instead of n. beta, c and the returned log marginal likelihood are then eq. 16 and eq. 15 on
        all n at the fitted hyperparameters. None: every observation.

    Returns
    -------
    GPFit
    """
    if kernel not in KERNELS:
        raise ValueError(f"unknown kernel {kernel!r}; expected one of {KERNELS}")
    if restarts < 1:
        raise ValueError("restarts must be >= 1")
    X = _as_matrix(X, "X")
    n, d = X.shape
    if n < 1:
        raise ValueError("fit_gp needs at least one observation")
    y = _as_vector(y, n, "y")
    m = None if prior_mean is None else _as_vector(prior_mean, n, "prior_mean")
    family = kernel_family(kernel)
    n_length = d if _is_ard(kernel) else 1
    bounds = _log_bounds(n_length)
    gen = np.random.default_rng(rng)

    default = initial is None
    first = _default_theta(X, y, m, n_length, constant_mean) if default else _initial_theta(initial, n_length)
    starts = [first]
    starts += list(gen.uniform(bounds[:, 0], bounds[:, 1], size=(restarts - 1, bounds.shape[0])))

    fitted = np.arange(n)
    if subset is not None and n > subset:
        fitted = np.sort(gen.choice(n, size=subset, replace=False))
    m_fitted = None if m is None else m[fitted]
    terms = _PairTerms(X[fitted], kernel)
    best_theta = best_of_starts(
        _negative_log_posterior_and_grad,
        (terms, y[fitted], m_fitted, constant_mean, prior, d),
        starts,
        bounds,
    )
    if len(fitted) < n:
        terms = _PairTerms(X, kernel)  # eq. 15-16 on every observation at the fitted hyperparameters
    value, _, beta, clipped, c = _objective(best_theta, terms, y, m, constant_mean)
    return GPFit(
        hyperparameters=_theta_to_hp(best_theta, family),
        beta=float(beta),
        beta_clipped=bool(clipped),
        log_marginal_likelihood=-value,
        constant=float(c),
        log_prior=log_prior(best_theta, prior, d)[0],
        at_bounds=at_bounds(best_theta, bounds),
    )


def best_of_starts(
    negative_lml_and_grad: Callable[..., tuple[float, np.ndarray]],
    args: tuple,
    starts: list[np.ndarray],
    bounds: np.ndarray,
) -> np.ndarray:
    """The maximum of eq. 15 over the log hyperparameters: L-BFGS-B from every start (clipped into
    ``bounds``) on ``negative_lml_and_grad(theta, *args)``, the best optimum found, clipped into ``bounds``.

    Raises
    ------
    LinAlgError
        When no start gave a finite optimum.
    """
    best_theta, best_value = None, np.inf
    for theta0 in starts:
        theta0 = np.clip(theta0, bounds[:, 0], bounds[:, 1])
        try:
            res = minimize(
                negative_lml_and_grad,
                theta0,
                args=args,
                jac=True,
                method="L-BFGS-B",
                bounds=bounds,
                options={"maxiter": 500, "ftol": LIKELIHOOD_FTOL, "gtol": 1e-7},
            )
        except LinAlgError:
            continue
        if np.isfinite(res.fun) and res.fun < best_value:
            best_theta, best_value = np.clip(res.x, bounds[:, 0], bounds[:, 1]), float(res.fun)
    if best_theta is None:
        raise LinAlgError("marginal-likelihood optimization failed from every starting point")
    return best_theta


def fixed_gp_fit(
    X: np.ndarray,
    y: np.ndarray,
    prior_mean: np.ndarray | None,
    hp: Hyperparameters,
    constant_mean: bool = False,
) -> GPFit:
    """A :class:`GPFit` for given (not fitted) hyperparameters: beta by eq. 16 (clipped), likelihood eq. 15.

    For studies whose GP hyperparameters are fixed (as the paper hand-tuned rho per task). ``hp`` is used
    as given, without clipping into the fitting bounds.

    Parameters
    ----------
    X : numpy.ndarray, shape (n, d)
    y : numpy.ndarray, shape (n,)
    prior_mean : numpy.ndarray of shape (n,) or None
        ``m`` at ``X`` (MBOA), or None (BOA: beta = 0, not clipped).
    hp : Hyperparameters

    Returns
    -------
    GPFit
    """
    X = _as_matrix(X, "X")
    n, d = X.shape
    if n < 1:
        raise ValueError("fixed_gp_fit needs at least one observation")
    _check_length_scales(hp, d)
    y = _as_vector(y, n, "y")
    if prior_mean is not None:
        prior_mean = _as_vector(prior_mean, n, "prior_mean")
    c, beta, clipped = profiled_mean(_factor(X, hp), y, prior_mean, constant_mean)  # eq. 16, clipped
    lml = log_marginal_likelihood(X, y, prior_mean, hp, beta, c)  # eq. 15
    return GPFit(hp, beta=float(beta), beta_clipped=bool(clipped), log_marginal_likelihood=lml, constant=c)


# --- Posterior (eq. 12-13) ----------------------------------------------------------------------------------
class GPPosterior:
    """GP posterior conditioned on data, with prior mean ``constant + beta * m(x)`` (eq. 14; constant 0 in
    the paper) or ``constant`` alone.

    Parameters
    ----------
    X : numpy.ndarray, shape (n, d)
    y : numpy.ndarray, shape (n,)
    prior_mean : numpy.ndarray of shape (n,) or None
        ``m`` at ``X``; None means zeros (BOA).
    hp : Hyperparameters
    beta : float
        Weight of the prior mean (eq. 16). Ignored (treated as 0) when ``prior_mean`` is None.
    constant : float
        c of the prior mean (:func:`profiled_mean`).
    """

    def __init__(
        self,
        X: np.ndarray,
        y: np.ndarray,
        prior_mean: np.ndarray | None,
        hp: Hyperparameters,
        beta: float,
        constant: float = 0.0,
    ) -> None:
        self.X = _as_matrix(X, "X")
        n, d = self.X.shape
        _check_length_scales(hp, d)
        self.y = _as_vector(y, n, "y")
        self.has_prior_mean = prior_mean is not None
        self.prior_mean = _as_vector(prior_mean, n, "prior_mean")
        self.hp = hp
        self.beta = float(beta) if self.has_prior_mean else 0.0
        self.constant = float(constant)
        self.chol = _factor(self.X, hp)  # (L, lower) of Ky = K + noise I
        # Ky^-1 (y - c - beta m(X)), shared by every prediction (eq. 12)
        residual = self.y - self.constant - self.beta * self.prior_mean
        self.alpha = cho_solve(self.chol, residual, check_finite=False)

    @cached_property
    def kernel_inputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What ``acquisition_kernel`` reads: the inputs divided by the length scales (as :func:`kernel_matrix`
        divides them), the inverse length scale of each dimension and the lower factor of K + noise I, all
        C-ordered."""
        d = self.X.shape[1]
        inverse = np.ascontiguousarray(np.broadcast_to(1.0 / self.hp.length_scales, (d,)))
        scaled = np.ascontiguousarray(self.X / self.hp.length_scales)
        return scaled, inverse, np.ascontiguousarray(self.chol[0])

    def predict(
        self, X_new: np.ndarray, prior_mean_new: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and latent-function variance at new points.

        mean = ``c + beta m(x) + k(x, X) Ky^-1 (y - c - beta m(X))`` (eq. 12 with beta, section 3.3; eq. 8 for
        BOA; c = 0 in the paper);
        var = ``k(x, x) - k(x, X) Ky^-1 k(X, x)`` (eq. 13 = eq. 9), the variance of f(x): observation noise is
        not added. Clipped at >= 0 against round-off.

        Parameters
        ----------
        X_new : numpy.ndarray, shape (q, d)
        prior_mean_new : numpy.ndarray of shape (q,) or None
            ``m`` at ``X_new``. Required when the posterior has a prior mean and ``beta != 0``.

        Returns
        -------
        mean, var : numpy.ndarray, shape (q,)
        """
        X_new = _as_matrix(X_new, "X_new")
        if X_new.shape[1] != self.X.shape[1]:
            raise ValueError(f"X_new has {X_new.shape[1]} columns, expected {self.X.shape[1]}")
        q = X_new.shape[0]
        if prior_mean_new is None and self.beta != 0.0:
            raise ValueError("prior_mean_new is required: the posterior has a prior mean with beta != 0")
        m_new = _as_vector(prior_mean_new, q, "prior_mean_new")
        Ks = kernel_matrix(X_new, self.X, self.hp)  # k(x, X), shape (q, n)
        mean = self.constant + self.beta * m_new + Ks @ self.alpha  # eq. 12
        V = solve_triangular(self.chol[0], Ks.T, lower=True, check_finite=False)
        var = self.hp.signal_variance - np.sum(V * V, axis=0)  # eq. 13, k(x, x) = signal_variance
        return mean, np.maximum(var, 0.0)
