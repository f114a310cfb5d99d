"""The declared feature vocabulary: parsing and vectorized evaluation.

Features are declared as short strings and evaluated by the server and the workers alike; nothing a
client sends is ever executed as code. The grammar (docs/design.md section 3):

    feature  := "1"                      a constant
              | term                     a base term
              | "|" term "|"             its absolute value
              | term "*" term            the product of two base terms
    term     := base | "sin(" base ")" | "cos(" base ")"
    base     := source "[" index "]"
    source   := "s"   the state s_{t-1}          "a"  the action a_{t-1}
              | "s'"  the next state s_t         "ds" the change of state s_t - s_{t-1}

So ``"s[2]"`` is the third state variable, ``"|ds[2]|"`` the absolute change of it over one step,
``"s[0]*a[0]"`` a product and ``"cos(s[1])"`` a trigonometric term. These are the ``f(s, a)`` and
``f(s, a, s')`` of the linear models of eq. 18, the policy features ``phi(s)`` and the quantities that
termination rules test.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

SOURCES = ("s", "a", "s'", "ds")
FUNCTIONS = ("id", "sin", "cos")

# [0-9], not \d (which takes any Unicode digit), and \Z, not $ (which takes a trailing newline).
_BASE = r"(s'|ds|s|a)\[([0-9]{1,4})\]"
_TERM = rf"(?:(sin|cos)\({_BASE}\)|{_BASE})"
_TERM_RE = re.compile(rf"^{_TERM}\Z")
_ABS_RE = re.compile(rf"^\|({_TERM})\|\Z")
_PRODUCT_RE = re.compile(rf"^({_TERM})\*({_TERM})\Z")

KIND_CONSTANT, KIND_TERM, KIND_ABS, KIND_PRODUCT = 0, 1, 2, 3


class FeatureError(ValueError):
    """A feature string that is not in the vocabulary, or refers to a dimension that does not exist."""


@dataclass(frozen=True)
class Term:
    """A base term: ``function(source[index])``."""

    source: str
    index: int
    function: str = "id"

    def __str__(self) -> str:
        base = f"{self.source}[{self.index}]"
        return base if self.function == "id" else f"{self.function}({base})"


def _parse_term(text: str) -> Term:
    match = _TERM_RE.match(text)
    if match is None:
        raise FeatureError(
            f"{text!r} is not a base term (expected e.g. 's[0]', 'a[0]', \"s'[1]\", 'ds[2]', 'sin(s[2])')"
        )
    function, fsource, findex, source, index = match.groups()
    if function is not None:
        return Term(fsource, int(findex), function)
    return Term(source, int(index))


@dataclass(frozen=True)
class Feature:
    """One parsed feature: a constant, a term, the absolute value of a term, or a product of two terms."""

    kind: int
    terms: tuple[Term, ...]

    def __str__(self) -> str:
        if self.kind == KIND_CONSTANT:
            return "1"
        if self.kind == KIND_TERM:
            return str(self.terms[0])
        if self.kind == KIND_ABS:
            return f"|{self.terms[0]}|"
        return f"{self.terms[0]}*{self.terms[1]}"


def parse_feature(text: str) -> Feature:
    """Parse one feature string; raise FeatureError saying what is wrong."""
    if not isinstance(text, str):
        raise FeatureError(f"a feature must be a string, got {type(text).__name__}")
    compact = text.replace(" ", "")
    if compact == "1":
        return Feature(KIND_CONSTANT, ())
    if (match := _ABS_RE.match(compact)) is not None:
        return Feature(KIND_ABS, (_parse_term(match.group(1)),))
    if (match := _PRODUCT_RE.match(compact)) is not None:
        return Feature(KIND_PRODUCT, (_parse_term(match.group(1)), _parse_term(match.group(7))))
    if _TERM_RE.match(compact):
        return Feature(KIND_TERM, (_parse_term(compact),))
    raise FeatureError(
        f"{text!r} is not a feature: use '1', a term such as 's[0]', 'a[0]', \"s'[0]\", 'ds[0]', "
        "'sin(s[0])', 'cos(s[0])', its absolute value '|s[0]|', or a product 's[0]*a[0]'"
    )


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
        # Group the distinct terms by (source, function) so each group is one fancy-indexing call.
        groups: dict[tuple[str, str], list[int]] = {}
        for term in terms:
            groups.setdefault((term.source, term.function), []).append(term.index)
        self._groups = [(src, fn, np.array(idx)) for (src, fn), idx in groups.items()]
        order = [Term(src, int(i), fn) for (src, fn), idx in groups.items() for i in idx]
        position = {term: k for k, term in enumerate(order)}
        kinds = np.array([f.kind for f in self.features], dtype=int)
        first = np.array([position[f.terms[0]] if f.terms else 0 for f in self.features], dtype=int)
        second = np.array(
            [position[f.terms[1]] if len(f.terms) == 2 else 0 for f in self.features], dtype=int
        )
        self._constant = np.flatnonzero(kinds == KIND_CONSTANT)
        self._linear = (np.flatnonzero(kinds == KIND_TERM), first[kinds == KIND_TERM])
        self._absolute = (np.flatnonzero(kinds == KIND_ABS), first[kinds == KIND_ABS])
        self._product = (
            np.flatnonzero(kinds == KIND_PRODUCT),
            first[kinds == KIND_PRODUCT],
            second[kinds == KIND_PRODUCT],
        )
        # The common case, every feature a plain term or the constant, needs no output scatter.
        self._plain = len(self._absolute[0]) == 0 and len(self._product[0]) == 0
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
        for source, function, index in self._groups:
            values = arrays[source][..., index]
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
    into one matrix product, the absolute values into ``|u @ A| @ W_abs`` and the products into
    ``((u @ P) * (u @ Q)) @ W_prod``. Feature sets with sin/cos terms fall back to the general evaluation.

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
            for t in f.terms:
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
        for f, w in zip(self._features.features, self._weights, strict=True):
            if f.kind == KIND_CONSTANT:
                constant += w
            elif f.kind == KIND_TERM:
                linear += np.outer(column(f.terms[0]), w)
            elif f.kind == KIND_ABS:
                abs_args.append(column(f.terms[0]))
                abs_weights.append(w)
            else:
                left.append(column(f.terms[0]))
                right.append(column(f.terms[1]))
                prod_weights.append(w)
        # The constant rides along as a column of ones at the end of u, so it costs no extra addition.
        self._with_ones = bool(np.any(constant))
        if self._with_ones:
            linear = np.vstack([linear, constant[None, :]])
        self._linear = linear if np.any(linear) else None
        self._constant = constant
        self._ones: np.ndarray | None = None
        self._abs = (np.array(abs_args).T, np.array(abs_weights)) if abs_args else None
        self._prod = (np.array(left).T, np.array(right).T, np.array(prod_weights)) if left else None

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
        if out is None:
            out = np.zeros(raw.shape[:-1] + self._constant.shape)
        return out[..., 0] if self._vector else out
