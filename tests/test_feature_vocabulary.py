"""The wider feature vocabulary (issue 8, item 3): scaled sin and cos, squares, products of three terms, and a
termination reward that is a feature sum of the reached state. Every form is parsed (never executed) and
evaluates to the direct numpy computation; a malformed one is refused naming the position and the reason."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from mboa.client.features import (
    KIND_PRODUCT,
    KIND_TERM,
    FeatureError,
    FeatureSet,
    LinearCombination,
    parse_feature,
    validate_features,
)
from mboa.client.policies import Policy
from mboa.client.schema import (
    REWARD_SOURCES,
    TRANSITION_SOURCES,
    PolicySpec,
    StudySpec,
    TerminationRule,
    compile_model_features,
    compile_termination_reward_features,
)
from mboa.service.optimizer.models import LinearModel
from mboa.service.optimizer.rollouts import CommonRandomNumbers, Termination, model_mean

S, A = 3, 2
ALL_SOURCES = ("s", "a", "s'", "ds")

# Every new form, next to the numpy expression it must equal (s, a, n = state, action, next state).
NEW_FORMS = {
    "cos(3*s[0])": lambda s, a, n: np.cos(3 * s[..., 0]),
    "sin(0.5*s[2])": lambda s, a, n: np.sin(0.5 * s[..., 2]),
    "sin(-2*a[1])": lambda s, a, n: np.sin(-2 * a[..., 1]),
    "cos(0.001*s'[1])": lambda s, a, n: np.cos(1e-3 * n[..., 1]),
    "sin(2.5*ds[0])": lambda s, a, n: np.sin(2.5 * (n[..., 0] - s[..., 0])),
    "|cos(3*s[1])|": lambda s, a, n: np.abs(np.cos(3 * s[..., 1])),
    "s[1]^2": lambda s, a, n: s[..., 1] * s[..., 1],
    "ds[2]^2": lambda s, a, n: (n[..., 2] - s[..., 2]) ** 2,
    "cos(3*s[0])^2": lambda s, a, n: np.cos(3 * s[..., 0]) ** 2,
    "s[0]*s[1]*a[0]": lambda s, a, n: s[..., 0] * s[..., 1] * a[..., 0],
    "s[0]^2*s[1]": lambda s, a, n: s[..., 0] ** 2 * s[..., 1],
    "a[1]*s[2]^2": lambda s, a, n: a[..., 1] * s[..., 2] ** 2,
    "s[0]^2*s[0]": lambda s, a, n: s[..., 0] ** 3,
    "sin(3*s[0])*cos(s[1])*a[0]": lambda s, a, n: np.sin(3 * s[..., 0]) * np.cos(s[..., 1]) * a[..., 0],
    "ds[0]*s'[1]*s[2]": lambda s, a, n: (n[..., 0] - s[..., 0]) * n[..., 1] * s[..., 2],
    "s[1]*cos(0.25*s[1])^2": lambda s, a, n: s[..., 1] * np.cos(0.25 * s[..., 1]) ** 2,
}


_PLAIN = {
    "1": lambda s, a, n: np.ones(s.shape[:-1]),
    "s[2]": lambda s, a, n: s[..., 2],
    "|ds[1]|": lambda s, a, n: np.abs(n[..., 1] - s[..., 1]),
    "s'[2]*a[0]": lambda s, a, n: n[..., 2] * a[..., 0],
    "sin(0.5*s[2])*a[0]": lambda s, a, n: np.sin(0.5 * s[..., 2]) * a[..., 0],
    "s[0]*s[1]*s[2]": lambda s, a, n: s[..., 0] * s[..., 1] * s[..., 2],
}
REFERENCE = {**NEW_FORMS, **_PLAIN}


def _arrays(batch: tuple[int, ...], seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return tuple(rng.normal(scale=2.0, size=batch + (size,)) for size in (S, A, S))


@pytest.mark.parametrize("text", list(NEW_FORMS))
def test_each_new_form_parses_round_trips_and_equals_its_numpy_expression(text: str) -> None:
    feature = parse_feature(text)
    assert str(feature) == text, f"{text!r} prints as {feature}"
    assert parse_feature(str(feature)) == feature
    s, a, n = _arrays((40,))
    out = FeatureSet([text], S, A, ALL_SOURCES)(s=s, a=a, s_next=n)
    assert out.shape == (40, 1)
    np.testing.assert_allclose(out[:, 0], NEW_FORMS[text](s, a, n), rtol=1e-14, atol=1e-14, err_msg=text)


def test_spaces_are_ignored_and_a_scale_prints_in_its_shortest_form() -> None:
    assert str(parse_feature(" cos( 3 * s[0] ) ^2 * a[0] ")) == "cos(3*s[0])^2*a[0]"
    assert str(parse_feature("sin(1*s[0])")) == "sin(s[0])", "a scale of 1 is no scale"
    assert str(parse_feature("sin(3.0*s[0])")) == "sin(3*s[0])"
    assert str(parse_feature("cos(.5*s[0])")) == "cos(0.5*s[0])"
    assert parse_feature("cos(1E2*s[0])").terms[0].scale == 100.0


def test_a_square_is_exactly_the_product_of_a_term_with_itself() -> None:
    square, product = parse_feature("s[1]^2"), parse_feature("s[1]*s[1]")
    assert square.kind == product.kind == KIND_PRODUCT and square.factors == product.factors
    s, a, n = _arrays((25,), seed=1)
    values = FeatureSet(["s[1]^2", "s[1]*s[1]"], S, A, ("s",))(s=s)
    np.testing.assert_array_equal(values[:, 0], values[:, 1])
    np.testing.assert_array_equal(values[:, 0], s[:, 1] * s[:, 1])


@pytest.mark.parametrize("batch", [(), (9,), (4, 5)], ids=["single", "B", "MxN"])
def test_all_forms_together_with_the_old_ones_for_any_batch_shape(batch) -> None:
    texts = ["1", "s[0]", "|a[0]|", "s[0]*a[1]", "sin(s[2])"] + list(NEW_FORMS)
    old = {
        "1": lambda s, a, n: np.ones(s.shape[:-1]),
        "s[0]": lambda s, a, n: s[..., 0],
        "|a[0]|": lambda s, a, n: np.abs(a[..., 0]),
        "s[0]*a[1]": lambda s, a, n: s[..., 0] * a[..., 1],
        "sin(s[2])": lambda s, a, n: np.sin(s[..., 2]),
    }
    reference = {**old, **NEW_FORMS}
    s, a, n = _arrays(batch, seed=2)
    out = FeatureSet(texts, S, A, ALL_SOURCES)(s=s, a=a, s_next=n)
    expected = np.stack([reference[t](s, a, n) for t in texts], axis=-1)
    np.testing.assert_allclose(out, expected, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize(
    "texts",
    [
        ["s[0]*s[1]*a[0]", "s[1]^2", "1", "s[2]"],  # the compiled path: a triple product and a square
        ["ds[0]*s'[1]*s[2]", "s[0]^2*s[0]", "|ds[1]|", "s'[2]*a[0]"],
        ["cos(3*s[0])", "sin(0.5*s[2])*a[0]", "s[1]^2", "s[0]*s[1]*s[2]"],  # sin/cos: the general path
    ],
)
@pytest.mark.parametrize("width", [1, 3])
def test_a_compiled_weighted_sum_of_new_forms_equals_features_times_weights(texts, width) -> None:
    rng = np.random.default_rng(width + len(texts[0]))
    features = FeatureSet(texts, S, A, ALL_SOURCES)
    weights = rng.normal(size=(len(texts), width)) if width > 1 else rng.normal(size=len(texts))
    combination = LinearCombination(features, weights)
    for rows in (8, 3):
        s, a, n = rng.normal(size=(rows, S)), rng.normal(size=(rows, A)), rng.normal(size=(rows, S))
        direct = np.stack([REFERENCE[t](s, a, n) for t in texts], axis=-1)
        np.testing.assert_allclose(combination(s=s, a=a, s_next=n), direct @ weights, rtol=1e-12, atol=1e-12)


def test_a_policy_with_new_forms_acts_on_them_and_has_no_affine_form() -> None:
    spec = PolicySpec(
        family="linear_gaussian",
        observation_size=3,
        features=["1", "cos(3*s[0])", "s[1]^2", "s[0]*s[1]*s[2]"],
        action_low=[-5.0],
        action_high=[5.0],
    )
    policy = Policy(spec)
    assert policy.linear_form(np.zeros((1, 4))) is None
    theta = np.array([0.1, -0.4, 0.3, 0.2])
    s = np.random.default_rng(3).normal(size=(6, 3))
    direct = 0.1 - 0.4 * np.cos(3 * s[:, 0]) + 0.3 * s[:, 1] ** 2 + 0.2 * s[:, 0] * s[:, 1] * s[:, 2]
    np.testing.assert_allclose(
        policy.act(theta, s, np.zeros((6, 1)))[:, 0], np.clip(direct, -5, 5), rtol=1e-13
    )


def test_the_old_forms_keep_their_kinds() -> None:
    assert parse_feature("sin(s[0])").kind == KIND_TERM
    assert parse_feature("s[0]*a[0]").powers == (1, 1)


# (text, position in the text as given, words of the reason)
MALFORMED = [
    ("s[0]*s[1]*s[2]*s[3]", 15, "at most 3 terms"),
    ("s[0]^2*s[1]^2", 7, "at most 3 terms"),
    ("s[1]^3", 4, "only power is the square"),
    ("s[1]**2", 5, "expected a term"),
    ("3*s[0]", 0, "scale is written only inside sin or cos"),
    ("cos(0*s[0])", 4, "finite and not zero"),
    ("cos(1e999*s[0])", 4, "finite and not zero"),
    ("cos(3*s[0]", 10, "expected ')'"),
    ("cos(s[0]+s[1])", 8, "expected ')'"),
    ("sin(cos(s[0]))", 4, "no nesting"),
    ("tan(3*s[0])", 0, "unknown function 'tan'"),
    ("cos(3 * x[0])", 8, "base term"),
    ("|s[0]|*a[0]", 6, "stands alone"),
    ("|s[0]*a[0]|", 5, "closing the absolute value"),
    ("s[0]*", 5, "after '*'"),
    ("s[0] s[1]", 5, "expected '*'"),
    ("s[12345]", 2, "at most 4 digits"),
    ("", 0, "empty"),
]


@pytest.mark.parametrize(("text", "position", "reason"), MALFORMED)
def test_a_malformed_form_is_refused_naming_the_position_and_the_reason(text, position, reason) -> None:
    with pytest.raises(FeatureError) as info:
        parse_feature(text)
    message = str(info.value)
    assert repr(text) in message, message
    assert f"at position {position} " in message, f"{text!r}: expected position {position}: {message}"
    assert reason in message, f"{text!r}: the reason {reason!r} is missing: {message}"
    with pytest.raises(FeatureError):
        FeatureSet([text], S, A, ALL_SOURCES)


def test_a_list_of_features_names_the_bad_one_and_the_position_in_it() -> None:
    with pytest.raises(FeatureError) as info:
        validate_features(["1", "cos(3*s[0])", "s[0]*s[1]*s[2]*a[0]"], S, A, ("s", "a"))
    message = str(info.value)
    assert message.startswith("[2] ") and "at position 15 " in message, message


def test_indices_and_sources_of_new_forms_are_checked() -> None:
    with pytest.raises(FeatureError, match="out of range"):
        FeatureSet(["s[0]*s[1]*s[3]"], S, A, ("s",))
    with pytest.raises(FeatureError, match="'a'"):
        FeatureSet(["cos(2*a[0])"], S, A, ("s",))
    with pytest.raises(FeatureError, match="out of range"):
        FeatureSet(["s[5]^2"], S, A, ("s",))


# -- a termination reward that is a feature sum of the reached state ------------------------------------------


def _counting_model(state_size: int = 1) -> LinearModel:
    """s' = s + 1 in every dimension, reward 0 on every step the rules do not end."""
    return LinearModel(
        transition_features=FeatureSet(["1"], state_size, 1, TRANSITION_SOURCES),
        reward_features=FeatureSet(["1"], state_size, 1, REWARD_SOURCES),
        transition_weights=np.ones((state_size, 1)),
        reward_weights=np.zeros(1),
        transition_residual_std=np.zeros(state_size),
        reward_residual_std=0.0,
        n_transitions=0,
    )


def _termination(rules: list[TerminationRule], state_size: int = 1) -> Termination:
    spec = _spec_with(rules, state_size)
    _, _, termination_features = compile_model_features(spec)
    return Termination.from_rules(termination_features, rules, compile_termination_reward_features(spec))


def _spec_with(rules, state_size: int = 1) -> StudySpec:
    return StudySpec.model_validate(
        {
            "name": "termination-reward",
            "policy": {
                "family": "linear_gaussian",
                "observation_size": state_size,
                "features": ["1"],
                "action_low": [-1.0],
                "action_high": [1.0],
            },
            "model": {
                "transition_features": ["1"],
                "reward_features": ["1"],
                "horizon": 50,
                "termination": [r if isinstance(r, dict) else r.model_dump() for r in rules],
            },
        }
    )


def _rollout(termination: Termination, initial: list[list[float]], horizon: int = 50) -> np.ndarray:
    policy = Policy(_spec_with([], len(initial[0])).policy)
    returns = []
    for start in initial:  # one rollout each, to read each one's return
        one = CommonRandomNumbers(np.asarray([start], dtype=float), np.zeros((horizon, 1, 1)))
        returns.append(model_mean(np.zeros((1, 1)), _counting_model(len(start)), policy, termination, one)[0])
    return np.array(returns)


def test_the_ending_step_is_rewarded_with_the_rules_feature_sum_at_the_reached_state() -> None:
    # From s = 0.25 the state counts up 1.25, 2.25, 3.25: the rule s > 3 ends the third step, whose reward is
    # 1 + 2 s'^2 - cos(3 s') at s' = 3.25, and the two steps before it earn 0.
    rule = TerminationRule(
        feature="s[0]",
        above=3.0,
        reward=1.0,
        reward_features=["s[0]^2", "cos(3*s[0])"],
        reward_weights=[2.0, -1.0],
    )
    got = _rollout(_termination([rule]), [[0.25], [2.5]])
    expected = [1 + 2 * 3.25**2 - np.cos(3 * 3.25), 1 + 2 * 3.5**2 - np.cos(3 * 3.5)]
    np.testing.assert_allclose(got, expected, rtol=1e-14)


def test_each_rule_gives_its_own_feature_sum_and_a_constant_rule_its_constant() -> None:
    rules = [
        TerminationRule(feature="s[0]", above=3.0, reward=-5.0),
        TerminationRule(
            feature="s[1]", above=2.0, reward_features=["s[0]*s[1]", "s[1]"], reward_weights=[1.0, 10.0]
        ),
    ]
    termination = _termination(rules, state_size=2)
    # From (0.5, 0): (1.5, 1), (2.5, 2), (3.5, 3): both fire at the third step; the first rule is the reward.
    # From (0, 0.5): (1, 1.5), (2, 2.5): the second rule fires at the second step, s' = (2, 2.5).
    got = _rollout(termination, [[0.5, 0.0], [0.0, 0.5]])
    np.testing.assert_allclose(got, [-5.0, 2 * 2.5 + 10 * 2.5], rtol=1e-14)
    ended, reward = termination.check(np.array([[2.0, 2.5], [3.5, 0.0], [0.0, 0.0]]))
    assert list(ended) == [True, True, False]
    np.testing.assert_allclose(reward[:2], [2 * 2.5 + 10 * 2.5, -5.0], rtol=1e-14)


def test_a_termination_reward_of_features_is_validated_with_the_field_and_position() -> None:
    with pytest.raises(ValidationError, match="one weight per feature"):
        TerminationRule(feature="s[0]", above=1.0, reward_features=["s[0]"], reward_weights=[])
    bad = {"feature": "s[0]", "above": 1.0, "reward_features": ["1", "s[0]^3"], "reward_weights": [1.0, 1.0]}
    with pytest.raises(ValidationError) as info:
        _spec_with([bad])
    assert "model.termination[0].reward_features[1]" in str(info.value) and "at position 4 " in str(
        info.value
    )
    action = {"feature": "s[0]", "above": 1.0, "reward_features": ["a[0]"], "reward_weights": [1.0]}
    with pytest.raises(ValidationError, match="may be used here"):
        _spec_with([action])
    with pytest.raises(ValidationError, match="finite"):
        TerminationRule(feature="s[0]", above=1.0, reward_features=["s[0]"], reward_weights=[float("nan")])


def test_the_constant_termination_reward_is_unchanged() -> None:
    rule = TerminationRule(feature="s[0]", above=3.0, reward=7.0)
    assert rule.reward_features == () and rule.reward_weights == ()
    termination = _termination([rule])
    assert termination.reward_features is None
    np.testing.assert_array_equal(_rollout(termination, [[0.25]]), [7.0])
