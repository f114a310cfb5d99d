"""Tests for mboa.client.features: the declared feature vocabulary (docs/design.md section 3), parsed and evaluated
without executing anything a client sends."""

from __future__ import annotations

import numpy as np
import pytest

from mboa.client.features import FeatureError, FeatureSet, parse_feature, validate_features

S, A = 3, 2
ALL_SOURCES = ("s", "a", "s'", "ds")

# Every feature kind, next to the numpy expression it must equal (s, a, n = state, action, next state).
REFERENCE = {
    "1": lambda s, a, n: np.ones(s.shape[:-1]),
    "s[0]": lambda s, a, n: s[..., 0],
    "s[1]": lambda s, a, n: s[..., 1],
    "s[2]": lambda s, a, n: s[..., 2],
    "a[0]": lambda s, a, n: a[..., 0],
    "a[1]": lambda s, a, n: a[..., 1],
    "s'[1]": lambda s, a, n: n[..., 1],
    "ds[2]": lambda s, a, n: n[..., 2] - s[..., 2],
    "sin(s[0])": lambda s, a, n: np.sin(s[..., 0]),
    "sin(s[2])": lambda s, a, n: np.sin(s[..., 2]),
    "cos(a[0])": lambda s, a, n: np.cos(a[..., 0]),
    "cos(s[1])": lambda s, a, n: np.cos(s[..., 1]),
    "sin(a[1])": lambda s, a, n: np.sin(a[..., 1]),
    "cos(s'[0])": lambda s, a, n: np.cos(n[..., 0]),
    "sin(ds[0])": lambda s, a, n: np.sin(n[..., 0] - s[..., 0]),
    "|s[0]|": lambda s, a, n: np.abs(s[..., 0]),
    "|s[1]|": lambda s, a, n: np.abs(s[..., 1]),
    "|ds[2]|": lambda s, a, n: np.abs(n[..., 2] - s[..., 2]),
    "|a[0]|": lambda s, a, n: np.abs(a[..., 0]),
    "|sin(s[0])|": lambda s, a, n: np.abs(np.sin(s[..., 0])),
    "|cos(s'[2])|": lambda s, a, n: np.abs(np.cos(n[..., 2])),
    "s[0]*a[0]": lambda s, a, n: s[..., 0] * a[..., 0],
    "s[0]*s[0]": lambda s, a, n: s[..., 0] * s[..., 0],
    "s[1]*s[1]": lambda s, a, n: s[..., 1] ** 2,
    "a[0]*a[1]": lambda s, a, n: a[..., 0] * a[..., 1],
    "s'[0]*ds[2]": lambda s, a, n: n[..., 0] * (n[..., 2] - s[..., 2]),
    "sin(s[2])*cos(ds[1])": lambda s, a, n: np.sin(s[..., 2]) * np.cos(n[..., 1] - s[..., 1]),
    "cos(a[1])*s[0]": lambda s, a, n: np.cos(a[..., 1]) * s[..., 0],
}


def _arrays(batch: tuple[int, ...], seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (
        rng.normal(scale=2.0, size=batch + (S,)),
        rng.normal(scale=2.0, size=batch + (A,)),
        rng.normal(scale=2.0, size=batch + (S,)),
    )


def _expected(texts: list[str], s: np.ndarray, a: np.ndarray, n: np.ndarray) -> np.ndarray:
    return np.stack([REFERENCE[t](s, a, n) for t in texts], axis=-1)


@pytest.mark.parametrize("text", list(REFERENCE))
def test_each_feature_kind_equals_its_numpy_expression(text: str) -> None:
    s, a, n = _arrays((50,))
    out = FeatureSet([text], S, A, ALL_SOURCES)(s=s, a=a, s_next=n)
    assert out.shape == (50, 1), f"{text!r}: output shape {out.shape}, expected (50, 1)"
    np.testing.assert_allclose(
        out[:, 0], REFERENCE[text](s, a, n), rtol=1e-15, atol=0, err_msg=f"{text!r} evaluates wrongly"
    )


@pytest.mark.parametrize("batch", [(), (7,), (4, 5), (2, 3, 4)], ids=["single", "B", "MxN", "3d"])
def test_all_features_together_for_any_batch_shape(batch: tuple[int, ...]) -> None:
    texts = list(REFERENCE)
    s, a, n = _arrays(batch, seed=1)
    out = FeatureSet(texts, S, A, ALL_SOURCES)(s=s, a=a, s_next=n)
    assert out.shape == batch + (len(texts),), f"batch {batch}: shape {out.shape}"
    np.testing.assert_allclose(
        out, _expected(texts, s, a, n), rtol=1e-15, atol=0, err_msg=f"batch {batch}: wrong values"
    )


def test_output_columns_follow_the_order_of_the_texts() -> None:
    texts = list(REFERENCE)
    s, a, n = _arrays((11,), seed=2)
    for seed in range(5):
        order = list(np.random.default_rng(seed).permutation(texts))
        out = FeatureSet(order, S, A, ALL_SOURCES)(s=s, a=a, s_next=n)
        np.testing.assert_allclose(
            out, _expected(order, s, a, n), rtol=1e-15, atol=0, err_msg=f"column order wrong for {order}"
        )


def test_interleaved_sources_keep_their_columns() -> None:
    # Terms are grouped by source internally; the output must still be in declaration order.
    texts = ["a[1]", "s[2]", "sin(s[0])", "a[0]", "s[0]", "1", "cos(a[0])", "s[1]"]
    s, a, n = _arrays((6,), seed=3)
    out = FeatureSet(texts, S, A, ("s", "a"))(s=s, a=a)
    np.testing.assert_allclose(out, _expected(texts, s, a, n), rtol=1e-15, atol=0, err_msg="plain-term path")


def test_constant_column_is_one() -> None:
    s, a, n = _arrays((4, 3), seed=4)
    only = FeatureSet(["1"], S, A, ("s",))(s=s)
    assert only.shape == (4, 3, 1), f"constant-only feature set has shape {only.shape}"
    assert np.all(only == 1.0), "the constant feature '1' is not 1 everywhere"
    mixed = FeatureSet(["s[0]", "1", "|s[1]|", "1"], S, A, ("s",))(s=s)
    assert np.all(mixed[..., 1] == 1.0) and np.all(mixed[..., 3] == 1.0), "constant columns are not 1"
    np.testing.assert_array_equal(mixed[..., 0], s[..., 0], err_msg="column next to the constant is wrong")


def test_duplicate_features_are_allowed_and_evaluated_each_time() -> None:
    texts = ["s[0]", "s[0]", "|s[0]|", "s[0]*s[0]", "s[0]", "sin(s[0])", "sin(s[0])"]
    s, a, n = _arrays((9,), seed=5)
    fs = FeatureSet(texts, S, A, ("s",))
    assert len(fs) == len(texts), f"len(FeatureSet) = {len(fs)}, expected {len(texts)} (duplicates count)"
    out = fs(s=s)
    np.testing.assert_allclose(out, _expected(texts, s, a, n), rtol=1e-15, atol=0, err_msg="duplicates")


def test_spaces_are_ignored_and_parsing_round_trips() -> None:
    assert str(parse_feature("s[0] * a[0]")) == "s[0]*a[0]", "spaces around '*' should be ignored"
    for text in REFERENCE:
        assert str(parse_feature(text)) == text, f"parse_feature({text!r}) prints as {parse_feature(text)}"


def test_ds_needs_state_and_next_state_only() -> None:
    s, _, n = _arrays((5,), seed=6)
    out = FeatureSet(["ds[0]", "|ds[1]|"], S, A, ALL_SOURCES)(s=s, s_next=n)
    np.testing.assert_allclose(out[:, 0], n[:, 0] - s[:, 0], rtol=1e-15, err_msg="ds[0] != s'[0] - s[0]")
    np.testing.assert_allclose(out[:, 1], np.abs(n[:, 1] - s[:, 1]), rtol=1e-15, err_msg="|ds[1]|")


INVALID = [
    "s[",
    "x[0]",
    "s[0]+s[1]",
    "__import__('os')",
    "s[0]*s[1]*s[2]*s[3]",  # a product has at most three terms (tests/test_feature_vocabulary.py)
    "||s[0]||",
    "",
    "2",
    "s[-1]",
    "S[0]",
    "sin(s[0]",
    "tan(s[0])",
    "sin(sin(s[0]))",
    "|s[0]|*a[0]",
    "s[0]a[0]",
    "exp(s[0])",
    "s[0]**2",
]


@pytest.mark.parametrize("text", INVALID)
def test_strings_outside_the_vocabulary_raise_feature_error(text: str) -> None:
    with pytest.raises(FeatureError) as info:
        parse_feature(text)
    message = str(info.value)
    assert repr(text) in message, f"the error for {text!r} does not quote it: {message!r}"
    assert "s[0]" in message, f"the error for {text!r} gives no example of a valid feature: {message!r}"
    with pytest.raises(FeatureError):
        FeatureSet([text], S, A, ALL_SOURCES)


def test_feature_error_is_a_value_error_and_non_strings_are_rejected() -> None:
    assert issubclass(FeatureError, ValueError), "FeatureError should be a ValueError"
    for bad in (0, 1, None, ["s[0]"]):
        with pytest.raises(FeatureError, match="string"):
            parse_feature(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("text", "size"),
    [
        ("s[3]", 3),
        ("a[2]", 2),
        ("s'[3]", 3),
        ("ds[10]", 3),
        ("|s[5]|", 3),
        ("s[0]*a[2]", 2),
        ("cos(s[3])", 3),
    ],
)
def test_out_of_range_index_raises_naming_the_feature(text: str, size: int) -> None:
    with pytest.raises(FeatureError) as info:
        FeatureSet(["s[0]", text], S, A, ALL_SOURCES)
    message = str(info.value)
    assert repr(text) in message, f"out-of-range error does not name {text!r}: {message!r}"
    assert str(size) in message and "range" in message, f"error does not give the size {size}: {message!r}"


@pytest.mark.parametrize(
    ("text", "allowed", "bad_source"),
    [
        ("s'[0]", ("s", "a"), "s'"),
        ("ds[1]", ("s", "a"), "ds"),
        ("|s'[2]|", ("s", "a"), "s'"),
        ("s[0]*a[0]", ("s",), "a"),
        ("sin(a[1])", ("s",), "a"),
        ("a[0]*ds[0]", ("s", "a"), "ds"),
    ],
)
def test_disallowed_source_raises_naming_the_feature(
    text: str, allowed: tuple[str, ...], bad_source: str
) -> None:
    with pytest.raises(FeatureError) as info:
        FeatureSet([text], S, A, allowed)
    message = str(info.value)
    assert repr(text) in message, f"disallowed-source error does not name {text!r}: {message!r}"
    assert repr(bad_source) in message, f"the error does not say which source ({bad_source!r}): {message!r}"


def test_validate_features_reports_the_position_of_the_bad_feature() -> None:
    validate_features(["1", "s[0]", "a[1]"], S, A, ("s", "a"))  # valid: no error
    with pytest.raises(FeatureError) as info:
        validate_features(["1", "s[0]", "s'[0]"], S, A, ("s", "a"))
    assert str(info.value).startswith("[2]"), f"position of the bad feature missing: {info.value}"
    assert "s'[0]" in str(info.value), f"the bad feature is not named: {info.value}"
