"""The test functions of ``bench/peers.py``'s regret suite: their definitions, boxes, minima and minimizers.

Every function takes points on the last axis (an array of shape ``(..., d)``) and returns the values of
shape ``(...)``, in minimization form. The definitions, boxes and minima are those of the Virtual Library
of Simulation Experiments (S. Surjanovic and D. Bingham, https://www.sfu.ca/~ssurjano/optimization.html);
where a minimum or minimizer stated there is rounded, the value here is refined numerically (scipy, from
the stated point) and the docstring says so.

The suite has three halves (:attr:`Problem.half`):

- ``development``: the functions the optimizer's settings were chosen on (Branin, Hartmann-6, Levy-8,
  Styblinski-Tang-4, Rosenbrock-4);
- ``held-out``: functions not looked at while tuning (Ackley-5 on an asymmetric box, Michalewicz-5,
  Hartmann-3, Shekel-10, Dixon-Price-10);
- ``transform``: Hartmann-6 shifted and scaled, whose regrets are reported in Hartmann-6's own units
  (:attr:`Problem.unit`), so a method whose search does not depend on the units of the value gives the same
  rows as on plain Hartmann-6.

Each problem's :attr:`Problem.threshold` is the regret of the best of about 1000 uniformly random points:
the 0.1th percentile of ``(f - minimum) / unit`` over 200 000 uniform points of its box
(``np.random.default_rng([20261225, d])``), computed on first use.

    python -m mboa.bench.functions    # the suite as a Markdown table, thresholds included
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

HALVES = ("development", "held-out", "transform")
THRESHOLD_POINTS = 200_000
THRESHOLD_QUANTILE = 0.001  # the best of about 1000 random points
THRESHOLD_SEED = 20261225


# -- the functions -----------------------------------------------------------------------------------------
def branin(x: np.ndarray) -> np.ndarray:
    """Branin-Hoo (VLSE, Surjanovic & Bingham) on [-5, 10] x [0, 15]; minimum 0.397887 at (-pi, 12.275),
    (pi, 2.275) and (9.42478, 2.475)."""
    x = np.asarray(x, dtype=float)
    x1, x2 = x[..., 0], x[..., 1]
    b, c, t = 5.1 / (4 * np.pi**2), 5 / np.pi, 1 / (8 * np.pi)
    return (x2 - b * x1**2 + c * x1 - 6) ** 2 + 10 * (1 - t) * np.cos(x1) + 10


_HARTMANN_ALPHA = np.array([1.0, 1.2, 3.0, 3.2])
_H3_A = np.array([[3.0, 10, 30], [0.1, 10, 35], [3.0, 10, 30], [0.1, 10, 35]])
_H3_P = 1e-4 * np.array([[3689, 1170, 2673], [4699, 4387, 7470], [1091, 8732, 5547], [381, 5743, 8828]])
_H6_A = np.array(
    [
        [10, 3, 17, 3.5, 1.7, 8],
        [0.05, 10, 17, 0.1, 8, 14],
        [3, 3.5, 1.7, 10, 17, 8],
        [17, 8, 0.05, 10, 0.1, 14],
    ]
)
_H6_P = 1e-4 * np.array(
    [
        [1312, 1696, 5569, 124, 8283, 5886],
        [2329, 4135, 8307, 3736, 1004, 9991],
        [2348, 1451, 3522, 2883, 3047, 6650],
        [4047, 8828, 8732, 5743, 1091, 381],
    ]
)


def _hartmann(x: np.ndarray, A: np.ndarray, P: np.ndarray) -> np.ndarray:
    inner = np.sum(A * (np.asarray(x, dtype=float)[..., None, :] - P) ** 2, axis=-1)
    return -np.sum(_HARTMANN_ALPHA * np.exp(-inner), axis=-1)


def hartmann3(x: np.ndarray) -> np.ndarray:
    """Hartmann-3 (VLSE, Surjanovic & Bingham) on [0, 1]^3; minimum -3.86278 at (0.114614, 0.555649,
    0.852547) as stated there, refined: -3.8627797873 at (0.1145889, 0.5556489, 0.8525470)."""
    return _hartmann(x, _H3_A, _H3_P)


def hartmann6(x: np.ndarray) -> np.ndarray:
    """Hartmann-6 (VLSE, Surjanovic & Bingham) on [0, 1]^6; minimum -3.32237 at (0.20169, 0.150011,
    0.476874, 0.275332, 0.311652, 0.6573)."""
    return _hartmann(x, _H6_A, _H6_P)


HARTMANN6_MINIMUM = -3.32236801141551
HARTMANN6_SHIFT = 3.32237  # hartmann6_plus3 adds it: its minimum is about 0 (2.0e-6)


def hartmann6_plus3(x: np.ndarray) -> np.ndarray:
    """Hartmann-6 plus 3.32237: the minimum is about 0 (2.0e-6), at Hartmann-6's minimizer."""
    return hartmann6(x) + HARTMANN6_SHIFT


def hartmann6_minus10(x: np.ndarray) -> np.ndarray:
    """Hartmann-6 minus 10: minimum -13.32237, at Hartmann-6's minimizer."""
    return hartmann6(x) - 10.0


def hartmann6_times100(x: np.ndarray) -> np.ndarray:
    """100 times Hartmann-6: minimum -332.237, at Hartmann-6's minimizer."""
    return 100.0 * hartmann6(x)


def hartmann6_times001(x: np.ndarray) -> np.ndarray:
    """0.01 times Hartmann-6: minimum -0.0332237, at Hartmann-6's minimizer."""
    return 0.01 * hartmann6(x)


def levy(x: np.ndarray) -> np.ndarray:
    """Levy (VLSE, Surjanovic & Bingham) in any dimension on [-10, 10]^d; minimum 0 at (1, ..., 1)."""
    w = 1 + (np.asarray(x, dtype=float) - 1) / 4
    first = np.sin(np.pi * w[..., 0]) ** 2
    middle = np.sum((w[..., :-1] - 1) ** 2 * (1 + 10 * np.sin(np.pi * w[..., :-1] + 1) ** 2), axis=-1)
    last = (w[..., -1] - 1) ** 2 * (1 + np.sin(2 * np.pi * w[..., -1]) ** 2)
    return first + middle + last


STYBLINSKI_TANG_MINIMUM_PER_COORDINATE = -39.16616570377141
STYBLINSKI_TANG_MINIMIZER = -2.9035340377558394


def styblinski_tang(x: np.ndarray) -> np.ndarray:
    """Styblinski-Tang (VLSE, Surjanovic & Bingham) in any dimension on [-5, 5]^d; minimum -39.16599 d at
    x_i = -2.903534 as stated there, refined: -39.1661657 d (the function is a sum of one-dimensional
    terms, each minimized at -2.90353404)."""
    x = np.asarray(x, dtype=float)
    return 0.5 * np.sum(x**4 - 16 * x**2 + 5 * x, axis=-1)


def rosenbrock(x: np.ndarray) -> np.ndarray:
    """Rosenbrock (VLSE, Surjanovic & Bingham) in any dimension, here on [-5, 10]^d; minimum 0 at
    (1, ..., 1)."""
    x = np.asarray(x, dtype=float)
    return np.sum(100 * (x[..., 1:] - x[..., :-1] ** 2) ** 2 + (x[..., :-1] - 1) ** 2, axis=-1)


def ackley(x: np.ndarray, a: float = 20.0, b: float = 0.2, c: float = 2 * np.pi) -> np.ndarray:
    """Ackley (VLSE, Surjanovic & Bingham; a = 20, b = 0.2, c = 2 pi) in any dimension; minimum 0 at the
    origin. VLSE's box is [-32.768, 32.768]^d; the suite's is [-10, 30]^d, so the minimizer is not the
    box's center (where a DIRECT search starts)."""
    x = np.asarray(x, dtype=float)
    root_mean_square = np.sqrt(np.mean(x**2, axis=-1))
    return -a * np.exp(-b * root_mean_square) - np.exp(np.mean(np.cos(c * x), axis=-1)) + a + np.e


MICHALEWICZ_STEEPNESS = 10
# Coordinate-wise minimizers: the function is a sum of one-dimensional terms, so its minimizer on [0, pi]^d
# is that of each term, found on a grid of 2 000 001 points of [0, pi] and refined (scipy's bounded
# minimize_scalar); their sum for d = 5, -4.6876582, is VLSE's stated minimum -4.687658.
MICHALEWICZ_MINIMIZER = np.array(
    [2.2029055201716035, 1.5707963267948966, 1.2849915705494115, 1.9230584698654392, 1.7204697725658575]
)


def michalewicz(x: np.ndarray, m: int = MICHALEWICZ_STEEPNESS) -> np.ndarray:
    """Michalewicz (VLSE, Surjanovic & Bingham; steepness m = 10) in any dimension on [0, pi]^d; for d = 5
    minimum -4.687658 (stated there without a minimizer), at (2.202906, 1.570796, 1.284992, 1.923058,
    1.720470): each coordinate minimizes its own term, the function being their sum."""
    x = np.asarray(x, dtype=float)
    i = np.arange(1, x.shape[-1] + 1)
    return -np.sum(np.sin(x) * np.sin(i * x**2 / np.pi) ** (2 * m), axis=-1)


_SHEKEL_BETA = 0.1 * np.array([1, 2, 2, 4, 4, 6, 3, 7, 5, 5], dtype=float)
_SHEKEL_C = np.array(
    [
        [4, 1, 8, 6, 3, 2, 5, 8, 6, 7],
        [4, 1, 8, 6, 7, 9, 3, 1, 2, 3.6],
        [4, 1, 8, 6, 3, 2, 5, 8, 6, 7],
        [4, 1, 8, 6, 7, 9, 3, 1, 2, 3.6],
    ]
)


def shekel10(x: np.ndarray) -> np.ndarray:
    """Shekel with m = 10 (VLSE, Surjanovic & Bingham) on [0, 10]^4; minimum -10.5364 at (4, 4, 4, 4) as
    stated there, refined: -10.5364432 at (4.000747, 3.999509, 4.000747, 3.999509) (-10.5362837 at
    (4, 4, 4, 4))."""
    squared = np.sum((np.asarray(x, dtype=float)[..., :, None] - _SHEKEL_C) ** 2, axis=-2)
    return -np.sum(1 / (squared + _SHEKEL_BETA), axis=-1)


def dixon_price(x: np.ndarray) -> np.ndarray:
    """Dixon-Price (VLSE, Surjanovic & Bingham) in any dimension on [-10, 10]^d; minimum 0 at
    x_i = 2^(-(2^i - 2) / 2^i), i = 1..d (and at the points with any of x_2..x_d negated)."""
    x = np.asarray(x, dtype=float)
    i = np.arange(2, x.shape[-1] + 1)
    return (x[..., 0] - 1) ** 2 + np.sum(i * (2 * x[..., 1:] ** 2 - x[..., :-1]) ** 2, axis=-1)


def dixon_price_minimizer(dim: int) -> np.ndarray:
    """Dixon-Price's minimizer with positive coordinates: x_i = 2^(-(2^i - 2) / 2^i), i = 1..dim."""
    i = np.arange(1, dim + 1, dtype=float)
    return 2.0 ** (-(2.0**i - 2) / 2.0**i)


# -- the problems ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Problem:
    """A test function on its box with its known minimum, its minimizers (one per row; none known: zero
    rows), its trials in the regret suite, its half of the suite and the unit its regret is reported in
    (the regret is divided by it). ``transform_of`` names the plain problem a transform problem shifts or
    scales; its threshold is that problem's."""

    name: str
    function: Callable[[np.ndarray], np.ndarray]
    lower: np.ndarray
    upper: np.ndarray
    minimum: float
    minimizers: np.ndarray
    trials: int = 60
    half: str = "development"
    unit: float = 1.0
    transform_of: str | None = None

    @property
    def dim(self) -> int:
        return len(self.lower)

    def __call__(self, x) -> float:
        return float(self.function(np.asarray(x, dtype=float)))

    def regret(self, values) -> np.ndarray:
        """The simple regret after each of ``values`` (raw function values, in trial order), in plain units:
        (best so far - minimum) / unit."""
        return (np.minimum.accumulate(np.asarray(values, dtype=float), axis=-1) - self.minimum) / self.unit

    @cached_property
    def threshold(self) -> float:
        """The regret (plain units) of the best of about 1000 random points: the 0.1th percentile of
        (f - minimum) / unit over 200 000 uniform points of the box, seed [20261225, d]; a transform
        problem's is its plain problem's."""
        if self.transform_of is not None:
            return SUITE[self.transform_of].threshold
        rng = np.random.default_rng([THRESHOLD_SEED, self.dim])
        X = rng.uniform(self.lower, self.upper, (THRESHOLD_POINTS, self.dim))
        return float(np.quantile((self.function(X) - self.minimum) / self.unit, THRESHOLD_QUANTILE))


def _box(low: float, high: float, dim: int) -> tuple[np.ndarray, np.ndarray]:
    return np.full(dim, float(low)), np.full(dim, float(high))


_HARTMANN6_MINIMIZER = np.array([[0.20168952, 0.15001069, 0.47687398, 0.27533243, 0.31165162, 0.65730054]])


def _hartmann6_transform(name: str, function, minimum: float, unit: float = 1.0) -> Problem:
    return Problem(
        name,
        function,
        *_box(0, 1, 6),
        minimum,
        _HARTMANN6_MINIMIZER,
        half="transform",
        unit=unit,
        transform_of="hartmann6",
    )


_SUITE = [
    Problem(
        "branin",
        branin,
        np.array([-5.0, 0.0]),
        np.array([10.0, 15.0]),
        0.397887357729738,
        np.array([[-np.pi, 12.275], [np.pi, 2.275], [3 * np.pi, 2.475]]),
    ),
    Problem("hartmann6", hartmann6, *_box(0, 1, 6), HARTMANN6_MINIMUM, _HARTMANN6_MINIMIZER),
    Problem("levy8", levy, *_box(-10, 10, 8), 0.0, np.ones((1, 8))),
    Problem(
        "styblinski_tang4",
        styblinski_tang,
        *_box(-5, 5, 4),
        4 * STYBLINSKI_TANG_MINIMUM_PER_COORDINATE,
        np.full((1, 4), STYBLINSKI_TANG_MINIMIZER),
    ),
    Problem("rosenbrock4", rosenbrock, *_box(-5, 10, 4), 0.0, np.ones((1, 4))),
    Problem("ackley5", ackley, *_box(-10, 30, 5), 0.0, np.zeros((1, 5)), half="held-out"),
    Problem(
        "michalewicz5",
        michalewicz,
        *_box(0, np.pi, 5),
        -4.687658179088148,
        MICHALEWICZ_MINIMIZER[None, :],
        half="held-out",
    ),
    Problem(
        "hartmann3",
        hartmann3,
        *_box(0, 1, 3),
        -3.862779787332663,
        np.array([[0.114588876522, 0.555648895021, 0.852546984853]]),
        half="held-out",
    ),
    Problem(
        "shekel10",
        shekel10,
        *_box(0, 10, 4),
        -10.53644315348353,
        np.array([[4.000746866659, 3.999509480868, 4.000746866998, 3.999509482242]]),
        half="held-out",
    ),
    Problem(
        "dixon_price10",
        dixon_price,
        *_box(-10, 10, 10),
        0.0,
        dixon_price_minimizer(10)[None, :],
        half="held-out",
    ),
    _hartmann6_transform("hartmann6_plus3", hartmann6_plus3, HARTMANN6_MINIMUM + HARTMANN6_SHIFT),
    _hartmann6_transform("hartmann6_minus10", hartmann6_minus10, HARTMANN6_MINIMUM - 10.0),
    _hartmann6_transform("hartmann6_times100", hartmann6_times100, 100.0 * HARTMANN6_MINIMUM, 100.0),
    _hartmann6_transform("hartmann6_times001", hartmann6_times001, 0.01 * HARTMANN6_MINIMUM, 0.01),
]
SUITE: dict[str, Problem] = {problem.name: problem for problem in _SUITE}
"""Every problem of the regret suite by name, development first, then held-out, then transform."""

LATENCY_FUNCTIONS = ("branin", "hartmann6", "levy8")
PROBLEMS: dict[str, Problem] = {name: SUITE[name] for name in LATENCY_FUNCTIONS}
"""Branin, Hartmann-6 and Levy-8: the latency part's default functions, and the point sets other benchmarks
and tests iterate over (``bench/gp_fit_tolerance.py``, ``tests/test_gp_fit_kernel.py``); the whole suite is
:data:`SUITE`."""


def problems_of_half(half: str) -> list[Problem]:
    """The suite's problems of one half (``development``, ``held-out``, ``transform``) or of ``all``."""
    if half != "all" and half not in HALVES:
        raise ValueError(f"unknown half {half!r}; expected one of {', '.join(HALVES)} or all")
    return [p for p in SUITE.values() if half in ("all", p.half)]


def to_domain(u: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """[-1, 1]^d (this project's search box) onto [lower, upper]."""
    return lower + (np.asarray(u, dtype=float) + 1) / 2 * (upper - lower)


def from_domain(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """[lower, upper] onto [-1, 1]^d, the inverse of :func:`to_domain`."""
    return 2 * (np.asarray(x, dtype=float) - lower) / (upper - lower) - 1


def suite_table(problems=None) -> str:
    """The problems (default: the suite) as a Markdown table: half, d, box, minimum, unit, threshold."""
    lines = [
        "| function | half | d | box | minimum | unit | threshold (regret of the best of ~1000 random) |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in SUITE.values() if problems is None else problems:
        if np.all(p.lower == p.lower[0]) and np.all(p.upper == p.upper[0]):
            box = f"[{p.lower[0]:.4g}, {p.upper[0]:.4g}]^{p.dim}"
        else:
            box = " x ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in zip(p.lower, p.upper, strict=True))
        lines.append(
            f"| {p.name} | {p.half} | {p.dim} | {box} | {p.minimum:.8g} | {p.unit:g} | {p.threshold:.4g} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print(suite_table())
