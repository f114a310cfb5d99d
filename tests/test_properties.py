"""Property tests (hypothesis) of what a client can send: the spec validator, the feature vocabulary and the
trajectory codecs (the binary MBW1 tell of ``mboa.client.wire`` and the JSON ``Trajectory``/``TellRequest``).

What must hold for any input, not only the ones a test author thought of:
- a generated spec (a valid preset with random parts replaced, removed or added) either validates or raises
  pydantic's ``ValidationError``, never anything else; a spec that validates round-trips through its JSON;
- a feature built from the declared vocabulary is accepted and evaluates to what the vocabulary says;
  arbitrary text is accepted only when it is in the vocabulary, and is never executed (an audit hook
  watches for ``compile``/``exec``, processes and files while it is parsed);
- encode_tell/decode_tell round-trip any finite arrays bit for bit; arbitrary bytes, every truncation and
  every mutation of a valid payload give ``WireError`` (status 400 or 422) or a valid tell, nothing else;
  the JSON models the same with ``ValidationError``.

Example counts are bounded and generation derandomized, so the file is deterministic and quick.
"""

from __future__ import annotations

import json
import math
import re
import struct
import sys
import threading
from contextlib import contextmanager

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import ValidationError

from mboa.client.features import FeatureError, FeatureSet, parse_feature
from mboa.client.schema import (
    POLICY_SOURCES,
    REWARD_SOURCES,
    TRANSITION_SOURCES,
    StudySpec,
    TellRequest,
    Trajectory,
)
from mboa.client.wire import MAGIC, WireError, decode_tell, decode_trajectory, encode_tell
from mboa.sims import acrobot, arm, cartpole, mountain_car

PROPERTY = settings(
    max_examples=150,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)
FEW = settings(PROPERTY, max_examples=60)

# -- never executed: an audit hook that records what parsing a feature must never do -------------------------
FORBIDDEN_EVENTS = (
    "compile",
    "exec",
    "open",
    "os.system",
    "os.exec",
    "os.posix_spawn",
    "os.spawn",
    "os.fork",
    "subprocess.Popen",
    "socket.connect",
    "ctypes.dlopen",
)
_watch = threading.local()


def _audit(event: str, args) -> None:
    seen = getattr(_watch, "events", None)
    if seen is not None and event.startswith(FORBIDDEN_EVENTS):
        seen.append(event)


sys.addaudithook(_audit)  # audit hooks cannot be removed: this one records only inside watched()


@contextmanager
def watched():
    """Yields the list of forbidden audit events raised in this thread inside the block."""
    _watch.events = []
    try:
        yield _watch.events
    finally:
        _watch.events = None


# -- the feature vocabulary, generated from its grammar with a reference evaluation --------------------------
SIZES = {"s": 4, "a": 2, "s'": 4, "ds": 4}


def term_strategy(sources: tuple[str, ...], sizes: dict[str, int]):
    """(text, evaluate(values) -> array) of a base term, optionally under sin or cos."""

    def build(source: str):
        return st.tuples(st.integers(0, sizes[source] - 1), st.sampled_from(["id", "sin", "cos"])).map(
            lambda p: _term(source, *p)
        )

    return st.sampled_from(sources).flatmap(build)


def _term(source: str, index: int, function: str):
    base = f"{source}[{index}]"
    text = base if function == "id" else f"{function}({base})"
    apply = {"id": lambda x: x, "sin": np.sin, "cos": np.cos}[function]
    return text, lambda values: apply(values[source][..., index])


def feature_strategy(sources: tuple[str, ...], sizes: dict[str, int] = SIZES):
    """(text, evaluate) of a feature: ``1``, a term, ``|term|`` or ``term*term``, with random spaces."""
    term = term_strategy(sources, sizes)
    constant = st.just(("1", lambda values: np.ones(values["s"].shape[:-1])))
    absolute = term.map(lambda t: (f"|{t[0]}|", lambda values, f=t[1]: np.abs(f(values))))
    product = st.tuples(term, term).map(
        lambda ts: (f"{ts[0][0]}*{ts[1][0]}", lambda values, f=ts[0][1], g=ts[1][1]: f(values) * g(values))
    )
    feature = st.one_of(constant, term, absolute, product)
    return st.tuples(feature, st.lists(st.integers(0, 40), max_size=4)).map(_with_spaces)


def _with_spaces(pair):
    (text, evaluate), positions = pair
    for position in sorted(positions, reverse=True):
        position = min(position, len(text))
        text = text[:position] + " " + text[position:]
    return text, evaluate


# An independent recognizer of the grammar in mboa.client.features' docstring (ASCII, whole string).
_REF_BASE = r"(?:s'|ds|s|a)\[[0-9]{1,4}\]"
_REF_SCALE = r"-?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
_REF_TERM = rf"(?:(?:sin|cos)\((?:{_REF_SCALE}\*)?{_REF_BASE}\)|{_REF_BASE})"
# At most three terms in a product, a square counting as two: T, T^2, T*T, T*T^2, T^2*T, T*T*T.
_REF_PRODUCT = (
    rf"{_REF_TERM}(?:\^2)?|{_REF_TERM}\*{_REF_TERM}(?:\^2)?|{_REF_TERM}\^2\*{_REF_TERM}"
    rf"|{_REF_TERM}\*{_REF_TERM}\*{_REF_TERM}"
)
_REF_FEATURE = re.compile(rf"1|\|{_REF_TERM}\||{_REF_PRODUCT}", re.ASCII)
_REF_SCALES = re.compile(rf"\(({_REF_SCALE})\*", re.ASCII)


def in_reference_vocabulary(compact: str) -> bool:
    """The grammar, and its one rule on numbers: a scale inside sin or cos is finite and not zero."""
    if _REF_FEATURE.fullmatch(compact) is None:
        return False
    return all(np.isfinite(float(x)) and float(x) != 0.0 for x in _REF_SCALES.findall(compact))


# Text near the grammar (its own tokens, Python's, and characters that regular expressions treat specially),
# mixed with arbitrary text.
TOKENS = [
    "s", "a", "s'", "ds", "[", "]", "(", ")", "|", "*", "sin", "cos", "exp", "1", "0", "3", "12", "9999",
    "10000", "-1", " ", "\t", "\n", "\r", "\x00", "٣", "１", ".", ",", "+", "/", "'", '"', ";", "__import__",
    "('os')", ".system", "(\"touch /tmp/mboa-fuzz\")", "eval", "exec", "lambda", ":", "open", "$", "^", "\\",
]  # fmt: skip
near_text = st.lists(st.sampled_from(TOKENS), min_size=1, max_size=10).map("".join)


@st.composite
def edited_features(draw):
    """A feature of the vocabulary with a few tokens inserted, characters replaced or removed."""
    text = draw(feature_strategy(("s", "a", "s'", "ds")))[0]
    for _ in range(draw(st.integers(1, 3))):
        position = draw(st.integers(0, len(text)))
        action = draw(st.sampled_from(["insert", "replace", "delete", "append", "prepend"]))
        token = draw(st.one_of(st.sampled_from(TOKENS), st.characters()))
        if action == "insert":
            text = text[:position] + token + text[position:]
        elif action == "replace":
            text = text[:position] + token + text[position + 1 :]
        elif action == "append":
            text = text + token
        elif action == "prepend":
            text = token + text
        else:
            text = text[:position] + text[position + 1 :]
    return text


any_text = st.one_of(near_text, edited_features(), st.text(max_size=40))


def sample_values(seed: int, n: int = 5) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    s, s_next = rng.normal(size=(n, SIZES["s"])), rng.normal(size=(n, SIZES["s"]))
    return {"s": s, "a": rng.normal(size=(n, SIZES["a"])), "s'": s_next, "ds": s_next - s}


@PROPERTY
@given(feature_strategy(("s", "a", "s'", "ds")), st.integers(0, 2**32 - 1))
def test_a_feature_of_the_vocabulary_is_accepted_and_evaluates_as_declared(feature, seed):
    text, evaluate = feature
    values = sample_values(seed)
    with watched() as events:
        features = FeatureSet([text], SIZES["s"], SIZES["a"], ("s", "a", "s'", "ds"))
    assert events == []
    got = features(s=values["s"], a=values["a"], s_next=values["s'"])
    assert got.shape == (5, 1)
    np.testing.assert_array_equal(got[:, 0], evaluate(values))


@settings(PROPERTY, max_examples=400)
@given(any_text)
@example("__import__('os').system('touch /tmp/mboa-fuzz')")
@example("s[0]\n")  # "$" also matches before a final newline
@example("s[٣]")  # an Arabic-Indic digit is a "\d"
def test_arbitrary_text_is_accepted_only_in_the_vocabulary_and_never_executed(text):
    with watched() as events:
        try:
            feature = parse_feature(text)
        except FeatureError:
            feature = None
    assert events == [], f"parsing {text!r} raised the audit events {events}"
    compact = text.replace(" ", "")
    in_vocabulary = in_reference_vocabulary(compact)
    assert (feature is not None) == in_vocabulary, (
        f"{text!r}: parsed as {feature}, grammar says {in_vocabulary}"
    )
    if feature is not None:  # the canonical form names the same feature
        assert parse_feature(str(feature)) == feature


@PROPERTY
@given(st.lists(any_text, min_size=1, max_size=3), st.sampled_from(["policy", "transition", "reward"]))
def test_a_spec_with_arbitrary_feature_text_validates_or_is_refused(texts, where):
    data = cartpole.preset(name="text").model_dump(mode="json")
    key = {"policy": ("policy", "features"), "transition": ("model", "transition_features")}
    section, field = key.get(where, ("model", "reward_features"))
    data[section][field] = texts
    with watched() as events:
        try:
            StudySpec.model_validate(data)
            accepted = True
        except ValidationError:
            accepted = False
    assert events == []
    sources = {"policy": POLICY_SOURCES, "transition": TRANSITION_SOURCES}.get(where, REWARD_SOURCES)
    if accepted:
        for text in texts:
            FeatureSet([text], 4, 1, sources)  # every accepted text is a feature of the allowed sources


def policy_features(size: int):
    return st.lists(feature_strategy(POLICY_SOURCES, {"s": size}), min_size=1, max_size=6)


@FEW
@given(
    st.integers(1, 6).flatmap(
        lambda size: st.tuples(
            st.just(size),
            policy_features(size),
            st.lists(feature_strategy(TRANSITION_SOURCES, {"s": size, "a": 1}), min_size=1, max_size=6),
            st.lists(
                feature_strategy(REWARD_SOURCES, {"s": size, "a": 1, "s'": size, "ds": size}),
                min_size=1,
                max_size=6,
            ),
        )
    )
)
def test_a_spec_of_vocabulary_features_validates_and_round_trips(generated):
    size, policy, transition, reward = generated
    data = cartpole.preset(name="vocabulary").model_dump(mode="json")
    data["policy"].update(
        observation_size=size, observation_scale=None, features=[text for text, _ in policy]
    )
    data["model"].update(
        transition_features=[text for text, _ in transition],
        reward_features=[text for text, _ in reward],
        termination=[{"feature": "|s[0]|", "above": 1.0}],
    )
    spec = StudySpec.model_validate(data)
    assert spec.n_params == len(policy)
    assert StudySpec.model_validate_json(spec.model_dump_json()) == spec


# -- the spec validator: valid presets with random parts replaced, removed or added --------------------------
PRESETS = [
    cartpole.preset(name="cartpole").model_dump(mode="json"),
    cartpole.preset(name="cartpole-boa", algorithm="boa", model=None).model_dump(mode="json"),
    mountain_car.preset(name="mountain-car").model_dump(mode="json"),
    arm.preset(name="arm").model_dump(mode="json"),
    acrobot.preset(name="acrobot").model_dump(mode="json"),
]

json_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(),  # NaN and infinities included: they must be refused
    st.text(max_size=20),
    st.sampled_from(
        ["se", "se_ard", "boa", "mboa", "log_ei", "linear_gaussian", "logistic", "fixed", "s[0]"]
    ),
)
json_values = st.recursive(
    json_scalars,
    lambda children: st.one_of(
        st.lists(children, max_size=4), st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=12,
)


def paths(value, prefix=()):
    """Every path into a JSON tree (the root excluded)."""
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in items:
        yield prefix + (key,)
        yield from paths(child, prefix + (key,))


def _numeric_variant(value):
    if isinstance(value, bool) or not isinstance(value, int | float):
        return json_values
    return st.one_of(
        st.sampled_from([0, -1, 1, 2**63, -(2**63), 10**9]),
        st.floats(-1e6, 1e6).map(lambda f: value * f if value else f),
        st.integers(-3, 3).map(lambda k: value + k),
    )


@st.composite
def mutated_specs(draw):
    """A preset's JSON with 1-4 random edits: a value replaced (by a related number or any JSON), a key
    removed, an unknown key added, a list grown or emptied."""
    data = json.loads(json.dumps(draw(st.sampled_from(PRESETS))))
    for _ in range(draw(st.integers(1, 4))):
        where = list(paths(data))
        path = draw(st.sampled_from(where))
        parent = data
        for key in path[:-1]:
            parent = parent[key]
        key, old = path[-1], parent[path[-1]]
        action = draw(st.sampled_from(["replace", "related", "remove", "add", "grow", "empty"]))
        if action == "replace":
            parent[key] = draw(json_values)
        elif action == "related":
            parent[key] = draw(_numeric_variant(old))
        elif action == "remove":
            parent.pop(key) if isinstance(parent, dict) else parent.pop(key)
        elif action == "add" and isinstance(parent, dict):
            parent[draw(st.text(max_size=10))] = draw(json_values)
        elif action == "grow" and isinstance(old, list):
            old.extend(draw(st.lists(st.one_of(st.sampled_from(old or [0]), json_values), max_size=3)))
        elif action == "empty" and isinstance(old, list | dict):
            old.clear()
    return data


@settings(PROPERTY, max_examples=300)
@given(mutated_specs())
def test_a_generated_spec_validates_or_raises_validation_error_and_round_trips(data):
    try:
        spec = StudySpec.model_validate(data)
    except ValidationError:
        return
    text = spec.model_dump_json()
    assert StudySpec.model_validate_json(text) == spec
    assert json.loads(text) == spec.model_dump(mode="json")
    json.dumps(spec.model_dump(mode="json"), allow_nan=False)  # every number finite


@PROPERTY
@given(mutated_specs())
def test_a_generated_spec_as_json_text_validates_or_raises_validation_error(data):
    text = json.dumps(data)  # NaN and Infinity written as JavaScript constants
    try:
        spec = StudySpec.model_validate_json(text)
    except ValidationError:
        return
    assert StudySpec.model_validate_json(spec.model_dump_json()) == spec


# -- the binary tell (MBW1) ---------------------------------------------------------------------------------
finite = st.floats(allow_nan=False, allow_infinity=False)  # subnormals, -0.0 and the extremes included


@st.composite
def trajectories(draw, max_steps: int = 30):
    T, S, A = draw(st.integers(1, max_steps)), draw(st.integers(1, 6)), draw(st.integers(1, 3))
    states = draw(hnp.arrays(np.float64, (T + 1, S), elements=finite))
    actions = draw(hnp.arrays(np.float64, (T, A), elements=finite))
    rewards = draw(hnp.arrays(np.float64, (T,), elements=finite))
    return Trajectory.from_arrays(states, actions, rewards, draw(st.booleans()))


secrets_ = st.one_of(st.none(), st.text(max_size=256))


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a, dtype="<f8"), np.asarray(b, dtype="<f8")
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_valid_tell(tell: TellRequest) -> None:
    """A decoded tell that holds only what a valid one may: a finite return and a consistent trajectory."""
    assert isinstance(tell, TellRequest)
    assert math.isfinite(tell.return_)
    assert tell.secret is None or (isinstance(tell.secret, str) and len(tell.secret) <= 256)
    if tell.trajectory is not None:
        states, actions, rewards = tell.trajectory.arrays()
        T = len(rewards)
        assert T >= 1 and states.shape[0] == T + 1 and actions.shape[0] == T
        assert states.shape[1] >= 1 and actions.shape[1] >= 1
        assert all(np.isfinite(a).all() for a in (states, actions, rewards))
        assert isinstance(tell.trajectory.terminated, bool)


def decode_or_refuse(payload: bytes) -> TellRequest | None:
    """decode_tell's result, checked; None when it refused with WireError 400 or 422. Anything else (another
    exception, another status) fails the test."""
    try:
        tell = decode_tell(payload)
    except WireError as error:
        assert error.status in (400, 422), f"status {error.status}: {error.detail}"
        assert error.code == ("bad_request" if error.status == 400 else "invalid")
        return None
    assert_valid_tell(tell)
    return tell


@PROPERTY
@given(finite, st.one_of(st.none(), trajectories()), secrets_)
def test_a_tell_round_trips_exactly(ret, trajectory, secret):
    tell = decode_tell(encode_tell(ret, trajectory, secret=secret))
    assert struct.pack("<d", tell.return_) == struct.pack("<d", ret)
    assert tell.secret == secret
    if trajectory is None:
        assert tell.trajectory is None
        return
    assert tell.trajectory.terminated == trajectory.terminated
    for got, sent in zip(tell.trajectory.arrays(), trajectory.arrays(), strict=True):
        assert same_bits(got, sent)
    stored = decode_trajectory(encode_tell(None, trajectory))
    assert all(same_bits(g, s) for g, s in zip(stored.arrays(), trajectory.arrays(), strict=True))


@PROPERTY
@given(
    st.one_of(
        st.binary(max_size=300),
        st.binary(max_size=300).map(lambda b: MAGIC + b),
        st.tuples(st.integers(0, 2**32 - 1), st.binary(max_size=300)).map(
            lambda p: MAGIC + struct.pack("<I", p[0]) + p[1]
        ),
    )
)
def test_arbitrary_bytes_are_refused_with_wire_error(payload):
    assert decode_or_refuse(payload) is None


header_values = st.one_of(json_values, finite, st.just("<f8"), st.booleans())


@st.composite
def headers(draw):
    """A header built from the right keys (and sometimes others) with arbitrary or nearly right values."""
    T, S, A = draw(st.integers(0, 4)), draw(st.integers(0, 3)), draw(st.integers(0, 3))
    right = {
        "return": draw(st.one_of(finite, header_values)),
        "dtype": draw(st.sampled_from(["<f8", "<f8", ">f8", "<f4", 8])),
        "terminated": draw(st.one_of(st.booleans(), header_values)),
        "shapes": draw(
            st.one_of(
                st.just({"states": [T + 1, S], "actions": [T, A], "rewards": [T]}),
                st.just(None),
                header_values,
                st.fixed_dictionaries(
                    {k: st.one_of(st.lists(st.integers(-2, 2**62), max_size=3), header_values)
                     for k in ("states", "actions", "rewards")}
                ),
            )
        ),
        "secret": draw(st.one_of(secrets_, header_values)),
    }  # fmt: skip
    keys = draw(st.sets(st.sampled_from(sorted(right))))
    header = {key: right[key] for key in keys}
    header.update(draw(st.dictionaries(st.text(max_size=6), header_values, max_size=2)))
    return header, 8 * ((T + 1) * S + T * A + T)


@PROPERTY
@given(headers(), st.binary(max_size=64), st.booleans(), st.integers(-2, 2))
def test_a_payload_with_an_arbitrary_header_is_a_valid_tell_or_refused(generated, noise, exact, off):
    header, size = generated
    text = json.dumps(header).encode()  # NaN/Infinity as JavaScript constants: refused as not finite
    body = np.random.default_rng(len(text)).normal(size=max(size // 8 + off, 0)).tobytes() if exact else noise
    decode_or_refuse(MAGIC + struct.pack("<I", len(text)) + text + body)


def test_a_deeply_nested_header_is_refused_with_wire_error():
    """4 KiB of '[' (the header limit) must be an unreadable header (400), not a RecursionError."""
    for text in (b"[" * 4000, b'{"return": ' + b"[" * 4000, b"{" * 2000):
        payload = MAGIC + struct.pack("<I", len(text)) + text
        with pytest.raises(WireError) as refused:
            decode_tell(payload)
        assert refused.value.status == 400


@FEW
@given(finite, st.one_of(st.none(), trajectories(max_steps=4)), secrets_)
def test_every_truncation_and_extension_of_a_valid_tell_is_refused(ret, trajectory, secret):
    payload = encode_tell(ret, trajectory, secret=secret)
    for end in range(len(payload)):
        assert decode_or_refuse(payload[:end]) is None, f"the first {end} of {len(payload)} bytes decoded"
    for extra in (b"\x00", b" ", b"\x00" * 8, payload):
        assert decode_or_refuse(payload + extra) is None


@settings(PROPERTY, max_examples=300)
@given(
    finite,
    st.one_of(st.none(), trajectories(max_steps=6)),
    secrets_,
    st.lists(
        st.tuples(st.sampled_from(["set", "insert", "delete"]), st.integers(0, 10**6), st.integers(0, 255)),
        min_size=1,
        max_size=4,
    ),
)
def test_a_mutated_tell_is_a_valid_tell_or_refused(ret, trajectory, secret, edits):
    payload = bytearray(encode_tell(ret, trajectory, secret=secret))
    for action, position, value in edits:
        position %= len(payload) + (action == "insert")
        if action == "set":
            payload[position] = value
        elif action == "insert":
            payload.insert(position, value)
        elif len(payload) > 1:
            del payload[position]
    decode_or_refuse(bytes(payload))


# -- the JSON models ------------------------------------------------------------------------------------------
@PROPERTY
@given(trajectories(), finite, secrets_)
def test_a_json_trajectory_and_tell_round_trip_exactly(trajectory, ret, secret):
    again = Trajectory.model_validate_json(trajectory.model_dump_json())
    assert again.terminated == trajectory.terminated
    assert all(same_bits(g, s) for g, s in zip(again.arrays(), trajectory.arrays(), strict=True))
    tell = TellRequest(return_=ret, trajectory=trajectory, secret=secret)
    text = tell.model_dump_json(by_alias=True)
    decoded = TellRequest.model_validate_json(text)
    assert struct.pack("<d", decoded.return_) == struct.pack("<d", ret) and decoded.secret == secret
    assert all(same_bits(g, s) for g, s in zip(decoded.trajectory.arrays(), trajectory.arrays(), strict=True))


def validate_or_refuse(model, text: bytes | str):
    try:
        value = model.model_validate_json(text)
    except ValidationError:
        return None
    if model is TellRequest:
        assert_valid_tell(value)
    else:
        assert_valid_tell(TellRequest(return_=0.0, trajectory=value))
    return value


@PROPERTY
@given(st.one_of(st.binary(max_size=200), st.text(max_size=200), json_values.map(json.dumps)))
def test_arbitrary_json_bodies_are_refused_with_validation_error(body):
    for model in (Trajectory, TellRequest):
        validate_or_refuse(model, body)


@FEW
@given(finite, trajectories(max_steps=3), secrets_)
def test_every_truncation_of_a_json_tell_is_refused(ret, trajectory, secret):
    text = TellRequest(return_=ret, trajectory=trajectory, secret=secret).model_dump_json(by_alias=True)
    for end in range(len(text)):
        assert validate_or_refuse(TellRequest, text[:end]) is None, f"{text[:end]!r} validated"


@settings(PROPERTY, max_examples=300)
@given(
    finite,
    trajectories(max_steps=4),
    st.lists(
        st.tuples(st.sampled_from(["set", "insert", "delete"]), st.integers(0, 10**6), st.integers(0, 255)),
        min_size=1,
        max_size=4,
    ),
)
def test_a_mutated_json_tell_is_a_valid_tell_or_refused(ret, trajectory, edits):
    body = bytearray(TellRequest(return_=ret, trajectory=trajectory).model_dump_json(by_alias=True).encode())
    for action, position, value in edits:
        position %= len(body) + (action == "insert")
        if action == "set":
            body[position] = value
        elif action == "insert":
            body.insert(position, value)
        elif len(body) > 1:
            del body[position]
    validate_or_refuse(TellRequest, bytes(body))


@PROPERTY
@given(trajectories(max_steps=4), st.data())
def test_a_json_trajectory_with_random_parts_replaced_is_valid_or_refused(trajectory, data):
    tree = json.loads(trajectory.model_dump_json())
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(list(paths(tree))))
        parent = tree
        for key in path[:-1]:
            parent = parent[key]
        parent[path[-1]] = data.draw(st.one_of(json_values, st.sampled_from([1e308, -0.0, 5e-324, 2**64])))
    validate_or_refuse(Trajectory, json.dumps(tree))
