"""HTTP under hostile input, on a real ``mboa serve`` process and SQLite file: bodies over their limit (413,
chunked too), a binary tell's step count refused before its arrays are sent, malformed JSON (400), an
internal error (500 as JSON), a full ask queue (429 with Retry-After), and /healthz answering while a large
tell is parsed."""

from __future__ import annotations

import http.client
import json
import re
import select
import socket
import sqlite3
import struct
import threading
import time
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest

from mboa.client.schema import StudySpec, Trajectory
from mboa.client.wire import decode_trajectory, encode_tell
from mboa.sims.cartpole import preset
from tests.conftest import episode, small_spec, trajectory_rows
from tests.test_http_security import ask, create, tell_body, trials

JSON = {"content-type": "application/json"}
BINARY = {"content-type": "application/octet-stream"}


def short_spec(name: str = "pole", horizon: int = 5) -> StudySpec:
    """A cart-pole study whose episodes are at most ``horizon`` steps: its tells are small."""
    return small_spec(name, model={**preset().model.model_dump(), "horizon": horizon})


def chunks(data: bytes, size: int = 256 * 1024):
    """``data`` as a generator: httpx sends it chunked, without a Content-Length."""
    for start in range(0, len(data), size):
        yield data[start : start + size]


def read_reply(connection: socket.socket) -> tuple[int, bytes]:
    """(status, body) of a raw HTTP/1.1 reply with a Content-Length; raises TimeoutError if none comes."""
    data = b""
    while b"\r\n\r\n" not in data:
        data += connection.recv(65536) or _closed()
    head, _, body = data.partition(b"\r\n\r\n")
    length = int(re.search(rb"(?i)content-length:\s*(\d+)", head).group(1))
    while len(body) < length:
        body += connection.recv(65536) or _closed()
    return int(head.split(b" ", 2)[1]), body


def _closed() -> bytes:
    raise ConnectionError("the server closed the connection before its reply was complete")


# -- body limits ----------------------------------------------------------------------------------------------
def test_a_body_over_its_limit_is_413_chunked_or_declared_and_changes_nothing(server):
    assert create(server.url, short_spec()).status_code == 201
    trial = ask(server.url, "pole")
    padding = b'{"return": 1.0, "pad": "' + b"x" * (5 * 1024 * 1024) + b'"}'
    assert short_spec().episode_steps == 5  # the study's tells are at most about 66 KiB
    tell = f"{server.url}/v1/studies/pole/trials/{trial['id']}/tell"
    for what, url, body in [
        ("a create", f"{server.url}/v1/studies", padding),
        ("an ask", f"{server.url}/v1/studies/pole/ask", padding),
        ("a heartbeat", f"{server.url}/v1/studies/pole/trials/{trial['id']}/heartbeat", padding),
        ("a tell over the study's bound", tell, padding[: 1024 * 1024]),
    ]:
        for how, content in [("chunked", chunks(body)), ("with a Content-Length", body)]:
            reply = httpx.post(url, content=content, headers=JSON, timeout=30)
            assert reply.status_code == 413, f"{what} {how}: {reply.status_code} {reply.text[:200]}"
            assert reply.json()["code"] == "too_large"
    binary = b"MBW1" + struct.pack("<I", 10) + b"x" * (1024 * 1024)
    reply = httpx.post(tell, content=chunks(binary), headers=BINARY, timeout=30)
    assert reply.status_code in (400, 413), reply.text  # an unreadable header, or too long: never read
    assert [(t["state"], t["lease_deadline"]) for t in trials(server.url, "pole")] == [
        ("running", trial["lease_deadline"])
    ]
    assert [s["name"] for s in httpx.get(f"{server.url}/v1/studies").json()] == ["pole"]
    _, whole = episode(short_spec(), trial["theta"])
    states, actions, rewards = whole.arrays()
    trajectory = Trajectory.from_arrays(states[:6], actions[:5], rewards[:5], False)
    reply = httpx.post(tell, json=tell_body(float(rewards[:5].sum()), trajectory, trial["secret"]))
    assert reply.status_code == 200, f"the good tell after the refused ones: {reply.text}"


def test_a_binary_tell_of_too_many_steps_is_refused_before_its_arrays_are_sent(server):
    """Only the MBW1 header goes out (the body is chunked and left open): the reply comes at once."""
    create(server.url, short_spec())
    trial = ask(server.url, "pole")
    address = urlsplit(server.url)
    for steps, expected in [(6, 422), (10**9, 422)]:
        header = json.dumps(
            {
                "return": 1.0,
                "dtype": "<f8",
                "terminated": False,
                "shapes": {"states": [steps + 1, 4], "actions": [steps, 1], "rewards": [steps]},
                "secret": trial["secret"],
            }
        ).encode()
        first = b"MBW1" + struct.pack("<I", len(header)) + header
        with socket.create_connection((address.hostname, address.port), timeout=30) as connection:
            connection.sendall(
                f"POST /v1/studies/pole/trials/{trial['id']}/tell HTTP/1.1\r\n"
                f"Host: {address.netloc}\r\nContent-Type: application/octet-stream\r\n"
                "Transfer-Encoding: chunked\r\n\r\n".encode()
                + f"{len(first):x}\r\n".encode()
                + first
                + b"\r\n"
            )
            status, reply = read_reply(connection)  # times out (30 s) if the server waits for the arrays
        assert status == expected, reply[:300]
        assert json.loads(reply)["code"] == "invalid" and "horizon" in json.loads(reply)["detail"], reply
    assert [t["state"] for t in trials(server.url, "pole")] == ["running"]


# -- malformed input and internal errors ----------------------------------------------------------------------
def test_a_malformed_json_body_is_400_bad_request(server):
    create(server.url, small_spec())
    trial = ask(server.url, "pole")
    for path in [
        "/v1/studies",
        "/v1/studies/pole/ask",
        "/v1/studies/pole/trials",
        f"/v1/studies/pole/trials/{trial['id']}/tell",
        f"/v1/studies/pole/trials/{trial['id']}/heartbeat",
        f"/v1/studies/pole/trials/{trial['id']}/fail",
    ]:
        # Not JSON at all, as pydantic's parser (the tell's and Zenoh's) reads it, on every route alike: cut
        # off, not UTF-8, empty, a byte-order mark, an unpaired surrogate, trailing bytes.
        unparseable = (
            b"{return: 1",
            b'{"return": 1.0',
            b"\xff\xfe",
            b"[1, 2",
            b"",
            b"  \n",
            b"\xef\xbb\xbf{}",
            b'{"worker_id": "\\ud800"}',
            b"{} {}",
        )
        for body in unparseable:
            reply = httpx.post(f"{server.url}{path}", content=body, headers=JSON)
            assert reply.status_code == 400, f"{path} {body!r}: {reply.status_code} {reply.text[:200]}"
            assert reply.json()["code"] == "bad_request"
            assert isinstance(reply.json()["detail"], str) and "\n" not in reply.json()["detail"]
        # JSON that is not a valid body stays 422, on every route.
        for body in (b"[]", b"null", b"NaN", b'"text"'):
            reply = httpx.post(f"{server.url}{path}", content=body, headers=JSON)
            assert reply.status_code == 422, f"{path} {body!r}: {reply.status_code} {reply.text[:200]}"
            assert reply.json()["code"] == "invalid"
    tell = f"{server.url}/v1/studies/pole/trials/{trial['id']}/tell"
    reply = httpx.post(tell, content=b'{"return": NaN}', headers=JSON)
    assert reply.status_code == 422 and reply.json()["code"] == "invalid", "JSON that parses but is invalid"
    assert reply.json()["detail"][0]["loc"] == ["body", "return"]
    for body in (b"MBW1\x05\x00\x00\x00{nope", b"", b"MBW1"):
        reply = httpx.post(tell, content=body, headers=BINARY)
        assert reply.status_code == 400 and reply.json()["code"] == "bad_request", (body, reply.text)
    assert [t["state"] for t in trials(server.url, "pole")] == ["running"]


def test_an_internal_error_is_500_json_and_its_traceback_is_logged(server):
    """The store failing under the server (its trajectory table gone) is an error no handler knows."""
    spec = small_spec()
    create(server.url, spec)
    trial = ask(server.url, "pole")
    ret, trajectory = episode(spec, trial["theta"])
    httpx.post(
        f"{server.url}/v1/studies/pole/trials/{trial['id']}/tell",
        json=tell_body(ret, trajectory, trial["secret"]),
    )
    with sqlite3.connect(server.db_path) as db:
        db.execute("ALTER TABLE trajectories RENAME TO trajectories_gone")
    reply = httpx.get(f"{server.url}/v1/studies/pole/trials/{trial['id']}/trajectory")
    assert reply.status_code == 500, reply.text
    assert reply.headers["content-type"] == "application/json"
    assert reply.json() == {"detail": "internal error (OperationalError)", "code": "internal"}
    assert "trajectories" not in reply.text, "the reply must not describe the server's internals"
    deadline = time.monotonic() + 10
    while "Traceback" not in server.log_path.read_text() and time.monotonic() < deadline:
        time.sleep(0.1)
    log = server.log_path.read_text()
    assert "Traceback" in log and "OperationalError" in log and "/trajectory" in log, log[-2000:]
    assert httpx.get(f"{server.url}/healthz").status_code == 200, "the server goes on"


# -- the ask queue ----------------------------------------------------------------------------------------------
def test_an_ask_over_the_queue_limit_is_429_with_retry_after(serve):
    """With one ask computing and one queued (--max-queued-asks 1), every further ask is refused at once."""
    server = serve("--max-queued-asks", "1", "--no-prefetch")
    spec = preset(name="pole", acquisition={"budget": 400})  # an ask computes for about a second
    create(server.url, spec)
    for k in range(2):
        trial = ask(server.url, "pole")
        ret, trajectory = episode(spec, trial["theta"], k)
        told = httpx.post(
            f"{server.url}/v1/studies/pole/trials/{trial['id']}/tell",
            json=tell_body(ret, trajectory, trial["secret"]),
        )
        assert told.status_code == 200, told.text
    replies: list[httpx.Response] = []
    lock = threading.Lock()

    def one_ask(k: int) -> None:
        reply = httpx.post(f"{server.url}/v1/studies/pole/ask", json={"worker_id": f"w{k}"}, timeout=120)
        with lock:
            replies.append(reply)

    threads = [threading.Thread(target=one_ask, args=(k,)) for k in range(5)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    refused = [r for r in replies if r.status_code == 429]
    answered = [r for r in replies if r.status_code == 200]
    assert len(refused) + len(answered) == 5, [(r.status_code, r.text[:100]) for r in replies]
    assert 1 <= len(answered) <= 2 and len(refused) >= 3, [r.status_code for r in replies]
    for reply in refused:
        assert reply.json()["code"] == "too_many_requests" and "max_queued_asks" in reply.json()["detail"]
        assert int(reply.headers["retry-after"]) >= 1
    assert len(trials(server.url, "pole")) == 2 + len(answered), "a refused ask made a trial"


# -- parsing off the event loop -----------------------------------------------------------------------------------
def big_spec() -> StudySpec:
    """A BOA study of 32 observations and episodes of up to 100 000 steps: a long tell is tens of MB."""
    return StudySpec(
        name="big",
        algorithm="boa",
        policy={
            "family": "linear_gaussian",
            "observation_size": 32,
            "features": ["s[0]", "s[1]"],
            "action_low": [-1.0],
            "action_high": [1.0],
        },
        max_episode_steps=100_000,
    )


def long_tell(steps: int, width: int, secret: str) -> bytes:
    """The JSON of a tell of ``steps`` steps (rows repeated: quick to make, as slow to parse as any)."""
    row = "[" + ",".join(f"{0.1234567 + k / 1000:.7f}" for k in range(width)) + "]"
    states = "[" + ",".join([row] * (steps + 1)) + "]"
    actions = "[" + ",".join(["[0.25]"] * steps) + "]"
    rewards = "[" + ",".join(["1.0"] * steps) + "]"
    return (
        f'{{"return": {float(steps)}, "secret": "{secret}", "trajectory": {{"states": {states}, "actions": {actions}, '
        f'"rewards": {rewards}, "terminated": false}}}}'
    ).encode()


def healthz_during(url: str, method: str, path: str, body: bytes | None = None) -> tuple[int, bytes]:
    """Send one request and, until its reply begins, ask /healthz again and again; assert that /healthz
    answered in the middle half of that time (so whatever the server did for the request did not hold its
    event loop). Returns the request's (status, body)."""
    address = urlsplit(url)
    connection = http.client.HTTPConnection(address.hostname, address.port, timeout=120)
    answered: list[float] = []
    with httpx.Client(base_url=url, timeout=30) as health:
        assert health.get("/healthz").status_code == 200  # the connection is open before the request
        connection.request(method, path, body, JSON if body is not None else {})
        sent = time.monotonic()  # a body is in the server's socket buffers, or read already
        while not select.select([connection.sock], [], [], 0)[0]:
            reply = health.get("/healthz")
            assert reply.status_code == 200
            if not select.select([connection.sock], [], [], 0)[0]:  # still no reply to the request
                answered.append(time.monotonic())
        replied = time.monotonic()
    response = connection.getresponse()
    status, content = response.status, response.read()
    connection.close()
    window = replied - sent
    middle = [t for t in answered if sent + window / 4 <= t <= sent + 3 * window / 4]
    assert len(middle) >= 3, (
        f"/healthz answered {len(answered)} times during the {window:.2f} s {method} {path} took, "
        f"{len(middle)} of them in its middle half"
    )
    return status, content


def test_healthz_answers_while_a_large_tell_is_parsed(server):
    """A ~30 MB tell with a wrong secret: once it is sent, the server has nothing to do until its reply (403)
    but parse it, and /healthz answers in the middle of that time: the parse does not hold the event loop."""
    assert create(server.url, big_spec()).status_code == 201
    trial = ask(server.url, "big")
    body = long_tell(100_000, 32, "not-the-secret")
    assert 20e6 < len(body) < 64 * 2**20
    tell = f"/v1/studies/big/trials/{trial['id']}/tell"
    # A first one, so that the second is timed on a server that has parsed one already (started what it
    # parses large bodies with).
    assert httpx.post(f"{server.url}{tell}", content=body, headers=JSON, timeout=120).status_code == 403
    status, reply = healthz_during(server.url, "POST", tell, body)
    assert status == 403 and json.loads(reply)["code"] == "forbidden", reply[:300]
    assert [t["state"] for t in trials(server.url, "big")] == ["running"]
    assert trajectory_rows(server.db_path, "big") == 0


def test_healthz_answers_while_a_long_trajectory_is_written_as_json(server):
    create(server.url, big_spec())
    trial = ask(server.url, "big")
    steps = 100_000
    states = np.round(np.random.default_rng(1).normal(size=(steps + 1, 32)), 3)
    trajectory = Trajectory.from_arrays(states, np.zeros((steps, 1)), np.ones(steps), False)
    path = f"/v1/studies/big/trials/{trial['id']}"
    told = httpx.post(
        f"{server.url}{path}/tell",
        content=encode_tell(float(steps), trajectory, trial["secret"]),
        headers=BINARY,
        timeout=120,
    )
    assert told.status_code == 200, told.text
    assert httpx.get(f"{server.url}{path}/trajectory", timeout=120).status_code == 200  # the first one
    status, reply = healthz_during(server.url, "GET", f"{path}/trajectory")
    assert status == 200 and np.array_equal(np.asarray(json.loads(reply)["states"]), states)


def test_long_tells_arriving_together_are_each_parsed_and_answered(server):
    """More long JSON tells at once than there are parse workers: they wait their turn, and each is answered
    (403 for a wrong secret, 422 for a bad row, 200 for the real one)."""
    create(server.url, big_spec())
    trial = ask(server.url, "big")
    tell = f"{server.url}/v1/studies/big/trials/{trial['id']}/tell"
    good = long_tell(20_000, 32, trial["secret"])
    bad_row = good.replace(b"[0.25]", b"[0.25, 1.0]", 1)  # one action row too wide
    bodies = [long_tell(20_000, 32, f"wrong-{k}") for k in range(4)] + [bad_row, good]
    assert all(len(body) > 1024 * 1024 for body in bodies)
    replies: dict[int, httpx.Response] = {}

    def send(k: int) -> None:
        replies[k] = httpx.post(tell, content=bodies[k], headers=JSON, timeout=120)

    threads = [threading.Thread(target=send, args=(k,)) for k in range(len(bodies))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    statuses = [replies[k].status_code for k in range(len(bodies))]
    assert statuses == [403, 403, 403, 403, 422, 200], [replies[k].text[:200] for k in range(len(bodies))]
    assert replies[4].json()["detail"][0]["loc"][:3] == ["body", "trajectory"]
    assert [t["state"] for t in trials(server.url, "big")] == ["complete"]


@pytest.mark.parametrize("encoding", ["json", "binary"])
def test_a_long_episode_within_the_studys_bound_is_told(server, encoding):
    """The body limit follows from the study: 100 000 steps of 32 observations are accepted as JSON and
    as MBW1, stored and read back."""
    create(server.url, big_spec())
    trial = ask(server.url, "big")
    steps = 100_000
    rng = np.random.default_rng(0)
    states = np.round(rng.normal(size=(steps + 1, 32)), 3)
    trajectory = Trajectory.from_arrays(states, np.zeros((steps, 1)), np.ones(steps), False)
    if encoding == "json":
        content, headers = json.dumps(tell_body(float(steps), trajectory, trial["secret"])).encode(), JSON
    else:
        content, headers = encode_tell(float(steps), trajectory, trial["secret"]), BINARY
    reply = httpx.post(
        f"{server.url}/v1/studies/big/trials/{trial['id']}/tell",
        content=content,
        headers=headers,
        timeout=120,
    )
    assert reply.status_code == 200, reply.text[:300]
    assert reply.json()["length"] == steps
    read = f"{server.url}/v1/studies/big/trials/{trial['id']}/trajectory"
    stored = httpx.get(read, timeout=120)
    assert stored.headers["content-type"] == "application/json"
    assert np.array_equal(np.asarray(stored.json()["states"]), states)
    for accept in ("application/octet-stream", "application/json;q=0.5, application/octet-stream"):
        stored = httpx.get(read, headers={"accept": accept}, timeout=120)
        assert stored.headers["content-type"] == "application/octet-stream", accept
        assert decode_trajectory(stored.content) == trajectory
