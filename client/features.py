"""The declared feature vocabulary: parsing and vectorized evaluation.

Features are declared as short strings and evaluated by the server and the workers alike; nothing a
client sends is ever executed as code. The grammar (docs/design.md section 3, docs/gymnasium.md):

    feature  := "1"                              a constant
              | "|" term "|"                     the absolute value of one term
              | factor ["*" factor ["*" factor]] a term, or a product of at most three terms
    factor   := term | term "^2"                 a term or its square (a square counts as two terms)
    term     := base | "sin(" [scale "*"] base ")" | "cos(" [scale "*"] base ")"
    base     := source "[" index "]"             index: at most four ASCII digits
    scale    := a decimal number, e.g. 3, 0.5, -2, 1e-3: finite and not zero
    source   := "s"   the state s_{t-1}          "a"  the action a_{t-1}
              | "s'"  the next state s_t         "ds" the change of state s_t - s_{t-1}

So ``"s[2]"`` is the third state variable, ``"|ds[2]|"`` the absolute change of it over one step,
``"s[0]*a[0]"`` a product, ``"s[1]^2"`` a square (the same as ``"s[1]*s[1]"``), ``"s[0]*s[1]*a[0]"`` a
product of three, and ``"cos(3*s[0])"`` the cosine of a scaled term (mountain car's hill force). Spaces are
ignored. These are the ``f(s, a)`` and ``f(s, a, s')`` of the linear models of eq. 18, the policy features
``phi(s)``, the quantities that termination rules test and the terms of a termination rule's reward.

The limits, and what to write instead (docs/gymnasium.md, "The feature vocabulary"): no sums inside sin or
cos (expand: sin(x + y) = sin x cos y + cos x sin y, two products); no nesting (sin(sin(x))); no powers
but the square (a cube is ``s[0]^2*s[0]``, a higher power is not expressible); at most three terms in a
product; an absolute value holds one term and stands alone; a plain term takes no scale (its weight in the
linear model scales it). A string outside the grammar is refused with the position (counted from 0, in the
string as given) where it stops being a feature, and why.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

SOURCES = ("s", "a", "s'", "ds")
FUNCTIONS = ("id", "sin", "cos")
MAX_PRODUCT_TERMS = 3

# [0-9], not \d (which takes any Unicode digit), and \Z, not $ (which takes a trailing newline). Every
# pattern is matched at a position of the feature text (``pattern.match(text, position)``).
_BASE_RE = re.compile(r"(s'|ds|s|a)\[([0-9]+)\]")
_FUNCTION_RE = re.compile(r"(sin|cos)\(")
_OTHER_FUNCTION_RE = re.compile(r"([A-Za-z_][A-Za-z_0-9]*)\(")
_SCALE_RE = re.compile(r"(-?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?)\*")
_SQUARE_RE = re.compile(r"\^2(?![0-9])")
_MAX_INDEX_DIGITS = 4

KIND_CONSTANT, KIND_TERM, KIND_ABS, KIND_PRODUCT = 0, 1, 2, 3

_SYNTAX = (
    "a feature is '1', a term such as 's[0]', 'a[0]', \"s'[0]\", 'ds[0]', 'sin(s[0])' or 'cos(3*s[0])', "
    "its absolute value '|s[0]|', a square 's[0]^2', or a product of up to three terms 's[0]*s[1]*a[0]'"
)


class FeatureError(ValueError):
    """A feature string that is not in the vocabulary, or refers to a dimension that does not exist."""


def _format_scale(scale: float) -> str:
    text = repr(float(scale))
    return text[:-2] if text.endswith(".0") else text


@dataclass(frozen=True)
class Term:
    """A base term: ``function(scale * source[index])``; the scale is 1 unless the function is sin or cos."""

    source: str
    index: int
    function: str = "id"
    scale: float = 1.0

    def __str__(self) -> str:
        base = f"{self.source}[{self.index}]"
        if self.function == "id":
            return base
        if self.scale == 1.0:
            return f"{self.function}({base})"
        return f"{self.function}({_format_scale(self.scale)}*{base})"


@dataclass(frozen=True)
class Feature:
    """One parsed feature: a constant, a term, the absolute value of a term, or a product.

    A product is written as factors, each a term or its square: ``terms`` holds the factors' terms and
    ``powers`` their powers (1 or 2), so that ``s[1]^2`` and ``s[1]*s[1]`` print as they were written.
    ``factors`` is the product spelled out, one term per multiplication (at most three).
    """

    kind: int
    terms: tuple[Term, ...]
    powers: tuple[int, ...] = ()

    @property
    def factors(self) -> tuple[Term, ...]:
        if self.kind != KIND_PRODUCT:
            return self.terms
        return tuple(term for term, power in zip(self.terms, self.powers, strict=True) for _ in range(power))

    def __str__(self) -> str:
        if self.kind == KIND_CONSTANT:
            return "1"
        if self.kind == KIND_TERM:
            return str(self.terms[0])
        if self.kind == KIND_ABS:
            return f"|{self.terms[0]}|"
        return "*".join(
            f"{term}^2" if power == 2 else str(term)
            for term, power in zip(self.terms, self.powers, strict=True)
        )


class _Parser:
    """A reader of one feature string, position by position, with the regular expressions above.

    Spaces are dropped first; ``_origin`` maps a position of the compact text back to the string as given,
    so that an error names the position the user wrote.
    """

    def __init__(self, text: str):
        self.text = text
        self.origin = [k for k, char in enumerate(text) if char != " "]
        self.compact = text.replace(" ", "")
        self.position = 0

    def fail(self, reason: str, position: int | None = None) -> FeatureError:
        position = self.position if position is None else position
        where = self.origin[position] if position < len(self.origin) else len(self.text)
        rest = self.text[where:]
        at = f"at position {where} ({rest!r})" if rest else f"at position {where} (the end)"
        return FeatureError(f"{self.text!r} is not a feature: {at}: {reason}; {_SYNTAX}")

    def at_end(self) -> bool:
        return self.position == len(self.compact)

    def peek(self, literal: str) -> bool:
        return self.compact.startswith(literal, self.position)

    def base(self, context: str) -> tuple[str, int]:
        match = _BASE_RE.match(self.compact, self.position)
        if match is None:
            raise self.fail(f"expected {context}")
        source, digits = match.groups()
        if len(digits) > _MAX_INDEX_DIGITS:
            raise self.fail(f"an index has at most {_MAX_INDEX_DIGITS} digits", match.start(2))
        self.position = match.end()
        return source, int(digits)

    def term(self) -> Term:
        start = self.position
        if (match := _FUNCTION_RE.match(self.compact, start)) is not None:
            function = match.group(1)
            self.position = match.end()
            scale = 1.0
            if (number := _SCALE_RE.match(self.compact, self.position)) is not None:
                scale = float(number.group(1))
                if not math.isfinite(scale) or scale == 0.0:
                    raise self.fail(f"the scale of {function} must be finite and not zero")
                self.position = number.end()
            source, index = self.base(
                f"a base term such as 's[0]' or a scaled one such as '2*s[0]' inside {function}(...) "
                "(no sums, no nesting)"
            )
            if not self.peek(")"):
                raise self.fail(f"expected ')' closing {function}(")
            self.position += 1
            return Term(source, index, function, scale)
        if (match := _OTHER_FUNCTION_RE.match(self.compact, start)) is not None:
            raise self.fail(f"unknown function {match.group(1)!r}: only sin and cos")
        if _SCALE_RE.match(self.compact, start) is not None:
            raise self.fail(
                "a scale is written only inside sin or cos; a plain term's weight in the model scales it"
            )
        source, index = self.base("a term such as 's[0]', 'a[0]', \"s'[0]\", 'ds[0]' or 'sin(s[0])'")
        return Term(source, index)

    def feature(self) -> Feature:
        if not self.compact:
            raise self.fail("the feature is empty")
        if self.compact == "1":
            return Feature(KIND_CONSTANT, ())
        if self.peek("|"):
            self.position += 1
            term = self.term()
            if not self.peek("|"):
                raise self.fail("expected '|' closing the absolute value of one term")
            self.position += 1
            if not self.at_end():
                raise self.fail("an absolute value stands alone (it is not a factor of a product)")
            return Feature(KIND_ABS, (term,))
        terms: list[Term] = []
        powers: list[int] = []
        while True:
            factor_start = self.position
            term = self.term()
            power = 1
            if self.peek("^"):
                if _SQUARE_RE.match(self.compact, self.position) is None:
                    raise self.fail("the only power is the square '^2' (a cube is 's[0]^2*s[0]')")
                self.position += 2
                power = 2
            if sum(powers) + power > MAX_PRODUCT_TERMS:
                raise self.fail(
                    f"a product has at most {MAX_PRODUCT_TERMS} terms (a square counts as two)", factor_start
                )
            terms.append(term)
            powers.append(power)
            if self.at_end():
                break
            if not self.peek("*"):
                raise self.fail("expected '*' between the factors of a product, or the end of the feature")
            self.position += 1
            if self.at_end():
                raise self.fail("expected a factor after '*'")
        if len(terms) == 1 and powers[0] == 1:
            return Feature(KIND_TERM, (terms[0],))
        return Feature(KIND_PRODUCT, tuple(terms), tuple(powers))


def parse_feature(text: str) -> Feature:
    """Parse one feature string; raise FeatureError saying where (the position in ``text``) and why not."""
    if not isinstance(text, str):
        raise FeatureError(f"a feature must be a string, got {type(text).__name__}")
    return _Parser(text).feature()


class FeatureSet:
    """A compiled list of features, evaluated with a handful of numpy calls for any batch shape.

    Parameters
    ----------
    texts
        The feature strings.
    state_size, action_size
        The dimensions that indices are checked against.
    allowed_sources
        The sources the features may use (e.g. a transition model may not look at the next state).
    """

    def __init__(self, texts: list[str], state_size: int, action_size: int, allowed_sources: tuple[str, ...]):
        self.texts = list(texts)
        self.features = [parse_feature(t) for t in texts]
        sizes = {"s": state_size, "s'": state_size, "ds": state_size, "a": action_size}
        terms: list[Term] = []
        for text, feature in zip(self.texts, self.features, strict=True):
            for term in feature.terms:
                if term.source not in allowed_sources:
                    raise FeatureError(
                        f"{text!r} uses {term.source!r}, but only {', '.join(map(repr, allowed_sources))} "
                        "may be used here"
                    )
                if term.index >= sizes[term.source]:
                    raise FeatureError(
                        f"{text!r}: index {term.index} is out of range for {term.source!r} of size "
                        f"{sizes[term.source]}"
                    )
                if term not in terms:
                    terms.append(term)
        # Group the distinct terms by (source, function) so each group is one fancy-indexing call (and one
        # multiplication by its scales, when a sin or cos term is scaled).
        groups: dict[tuple[str, str], list[Term]] = {}
        for term in terms:
            groups.setdefault((term.source, term.function), []).append(term)
        self._groups = []
        for (src, fn), members in groups.items():
            scales = np.array([t.scale for t in members])
            self._groups.append(
                (src, fn, np.array([t.index for t in members]), None if np.all(scales == 1.0) else scales)
            )
        order = [t for members in groups.values() for t in members]
        position = {term: k for k, term in enumerate(order)}
        kinds = np.array([f.kind for f in self.features], dtype=int)
        factor_positions = [[position[t] for t in f.factors] for f in self.features]
        first = np.array([p[0] if p else 0 for p in factor_positions], dtype=int)
        second = np.array([p[1] if len(p) >= 2 else 0 for p in factor_positions], dtype=int)
        third = np.array([p[2] if len(p) == 3 else 0 for p in factor_positions], dtype=int)
        n_factors = np.array([len(p) for p in factor_positions], dtype=int)
        pair = (kinds == KIND_PRODUCT) & (n_factors == 2)
        triple = (kinds == KIND_PRODUCT) & (n_factors == 3)
        self._constant = np.flatnonzero(kinds == KIND_CONSTANT)
        self._linear = (np.flatnonzero(kinds == KIND_TERM), first[kinds == KIND_TERM])
        self._absolute = (np.flatnonzero(kinds == KIND_ABS), first[kinds == KIND_ABS])
        self._product = (np.flatnonzero(pair), first[pair], second[pair])
        self._triple_product = (np.flatnonzero(triple), first[triple], second[triple], third[triple])
        # The common case, every feature a plain term or the constant, needs no output scatter.
        self._plain = len(self._absolute[0]) == 0 and not pair.any() and not triple.any()
        self.sources = {t.source for t in terms}

    def __len__(self) -> int:
        return len(self.features)

    def __call__(
        self,
        s: np.ndarray | None = None,
        a: np.ndarray | None = None,
        s_next: np.ndarray | None = None,
    ) -> np.ndarray:
        """Evaluate every feature; inputs have shape (..., size); the result has shape (..., n_features)."""
        arrays = {"s": s, "a": a, "s'": s_next}
        if "ds" in self.sources:
            arrays["ds"] = s_next - s
        shape = next(x.shape[:-1] for x in (s, a, s_next) if x is not None)
        columns = []
        for source, function, index, scales in self._groups:
            values = arrays[source][..., index]
            if scales is not None:
                values = values * scales
            if function == "sin":
                values = np.sin(values)
            elif function == "cos":
                values = np.cos(values)
            columns.append(values)
        terms = (
            np.concatenate(columns, axis=-1)
            if len(columns) > 1
            else (columns[0] if columns else np.empty(shape + (0,)))
        )
        out = np.empty(shape + (len(self.features),))
        if len(self._constant):
            out[..., self._constant] = 1.0
        target, source_index = self._linear
        if len(target):
            out[..., target] = terms[..., source_index]
        if not self._plain:
            target, source_index = self._absolute
            if len(target):
                out[..., target] = np.abs(terms[..., source_index])
            target, left, right = self._product
            if len(target):
                out[..., target] = terms[..., left] * terms[..., right]
            target, left, middle, right = self._triple_product
            if len(target):
                out[..., target] = terms[..., left] * terms[..., middle] * terms[..., right]
        return out


def validate_features(
    texts: list[str], state_size: int, action_size: int, allowed_sources: tuple[str, ...]
) -> None:
    """Raise FeatureError naming the first feature (by position) that is not valid."""
    for position, text in enumerate(texts):
        try:
            FeatureSet([text], state_size, action_size, allowed_sources)
        except FeatureError as error:
            raise FeatureError(f"[{position}] {error}") from None


class LinearCombination:
    """``features(s, a, s') @ weights`` evaluated without forming the feature matrix.

    The hot path of a model rollout (eq. 11 through the linear models of eq. 18): every base term without
    sin/cos is a linear function of u = [s, a, s'] (ds = s' - s), so the plain terms and the constant fold
    into one matrix product, the absolute values into ``|u @ A| @ W_abs``, the products of two terms
    (squares included) into ``((u @ P) * (u @ Q)) @ W_prod`` and those of three into
    ``((u @ P) * (u @ Q) * (u @ R)) @ W_triple``. Feature sets with sin/cos terms fall back to the general
    evaluation (vectorized as well).

    Parameters
    ----------
    features
        The compiled feature set.
    weights
        Shape (n_features,) or (n_features, K).
    """

    def __init__(self, features: FeatureSet, weights: np.ndarray):
        weights = np.asarray(weights, dtype=float)
        self._vector = weights.ndim == 1
        weights = weights.reshape(len(features), 1 if weights.ndim == 1 else weights.shape[-1])
        self._features, self._weights = features, weights
        self._general = any(t.function != "id" for f in features.features for t in f.terms)
        if self._general:
            return
        sizes = {"s": 0, "a": 0, "s'": 0}
        for f in features.features:
            for t in f.factors:
                for src in ("s", "s'") if t.source == "ds" else (t.source,):
                    sizes[src] = max(sizes[src], t.index + 1)
        # Which raw inputs make up u, and the offset of each in it. Full widths are taken from the inputs
        # at call time, so record only which sources are needed.
        self._sources = [src for src in ("s", "a", "s'") if sizes[src] > 0]
        self._pick = tuple(("s", "a", "s'").index(src) for src in self._sources)
        self._max_index = sizes
        self._layout: dict[str, int] | None = None
        self._built_for: tuple[int, ...] | None = None

    def _build(self, widths: dict[str, int]) -> None:
        offsets, total = {}, 0
        for src in self._sources:
            offsets[src], total = total, total + widths[src]

        def column(term: Term) -> np.ndarray:
            e = np.zeros(total)
            if term.source == "ds":
                e[offsets["s'"] + term.index] += 1.0
                e[offsets["s"] + term.index] -= 1.0
            else:
                e[offsets[term.source] + term.index] = 1.0
            return e

        K = self._weights.shape[1]
        linear, constant = np.zeros((total, K)), np.zeros(K)
        abs_args, abs_weights, left, right, prod_weights = [], [], [], [], []
        triple_factors: tuple[list[np.ndarray], ...] = ([], [], [])
        triple_weights = []
        for f, w in zip(self._features.features, self._weights, strict=True):
            if f.kind == KIND_CONSTANT:
                constant += w
            elif f.kind == KIND_TERM:
                linear += np.outer(column(f.terms[0]), w)
            elif f.kind == KIND_ABS:
                abs_args.append(column(f.terms[0]))
                abs_weights.append(w)
            elif len(f.factors) == 2:
                left.append(column(f.factors[0]))
                right.append(column(f.factors[1]))
                prod_weights.append(w)
            else:
                for columns, term in zip(triple_factors, f.factors, strict=True):
                    columns.append(column(term))
                triple_weights.append(w)
        # The constant rides along as a column of ones at the end of u, so it costs no extra addition.
        self._with_ones = bool(np.any(constant))
        if self._with_ones:
            linear = np.vstack([linear, constant[None, :]])
        self._linear = linear if np.any(linear) else None
        self._constant = constant
        self._ones: np.ndarray | None = None
        self._abs = (np.array(abs_args).T, np.array(abs_weights)) if abs_args else None
        self._prod = (np.array(left).T, np.array(right).T, np.array(prod_weights)) if left else None
        self._triple = (
            tuple(np.array(columns).T for columns in triple_factors) + (np.array(triple_weights),)
            if triple_weights
            else None
        )

    def __call__(self, s=None, a=None, s_next=None) -> np.ndarray:
        if self._general:
            out = self._features(s=s, a=a, s_next=s_next) @ self._weights
            return out[..., 0] if self._vector else out
        given = (s, a, s_next)
        parts = [given[k] for k in self._pick]
        if self._built_for is None:
            self._build({src: p.shape[-1] for src, p in zip(self._sources, parts, strict=True)})
            self._built_for = tuple(p.shape[-1] for p in parts)
        if not parts:
            shape = next(x.shape[:-1] for x in given if x is not None)
            out = np.broadcast_to(self._constant, shape + self._constant.shape).copy()
            return out[..., 0] if self._vector else out
        if self._with_ones:
            ones = self._ones  # read once: another thread may replace the cached column meanwhile
            if ones is None or ones.shape[:-1] != parts[0].shape[:-1]:
                ones = self._ones = np.ones(parts[0].shape[:-1] + (1,))
            u = np.concatenate(parts + [ones], axis=-1)
            raw = u[..., :-1]
        else:
            u = raw = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)
        out = None if self._linear is None else u @ self._linear
        if self._abs is not None:
            piece = np.abs(raw @ self._abs[0]) @ self._abs[1]
            out = piece if out is None else out + piece
        if self._prod is not None:
            piece = ((raw @ self._prod[0]) * (raw @ self._prod[1])) @ self._prod[2]
            out = piece if out is None else out + piece
        if self._triple is not None:
            P, Q, R, W = self._triple
            piece = ((raw @ P) * (raw @ Q) * (raw @ R)) @ W
            out = piece if out is None else out + piece
        if out is None:
            out = np.zeros(raw.shape[:-1] + self._constant.shape)
        return out[..., 0] if self._vector else out
