"""Hostile input, each case against a freshly started server: what it replies, how much memory it takes, and
whether it stays up.

Every case starts its own ``mboa serve`` (HTTP and Zenoh on free loopback ports, SQLite in a temporary
directory), samples the server's RSS, and the PSS of it with its child processes (the JSON parsers and
compute processes), every 10 ms (psutil) while the case runs, and afterwards checks that
the process is alive and answers ``/healthz``. The cases, as a hostile client would send them:

- ``json-60mb``: a 60 MB JSON tell (under the 64 MiB request limit) to a cart-pole BOA study;
- ``json-60mb-fits``: a 60 MB JSON tell to a study whose episodes can be that large (27 state variables,
  10^5 steps), so that it is read and parsed; ``json-60mb-x5``: five of those at once;
- ``steps-1e6``: a 10^6-step trajectory, as compact JSON (28 MB) and as the binary MBW1 tell over HTTP and
  over Zenoh (48 MB), with ``/healthz`` timed every 20 ms meanwhile;
- ``boa-huge``: a BOA study with the longest episodes a spec may declare (``max_episode_steps`` 100 000):
  six such tells, the RSS they leave behind, and one of 10^5 steps to a study of the default bound;
- ``huge-spec``: an MBOA study with rollouts = 10 000 and horizon = 100 000 (asked once if it is created);
- ``slow-study``: an MBOA study with rollouts = 400 computing (its prefetch after a tell, then its ask)
  while another study asks: the other's ask time against the same ask on an idle server;
- ``chunked``: a chunked body over the limit, to create (over 64 MiB) and to a tell (over the study's bound);
- ``forged``: a tell with a return of 1e12 without the trial's secret and with a wrong one, a fail and a
  heartbeat likewise, then the real worker's tell;
- ``cross-site``: the bodiless POSTs a web page can send without a preflight (ask, heartbeat, fail as
  ``text/plain``, a form, no Content-Type) with a foreign ``Origin``;
- ``host``: requests with a foreign ``Host`` header (DNS rebinding);
- ``malformed``: a body that is not JSON, JSON nested 100 000 deep, invalid UTF-8, a NaN, a binary tell
  whose header is nested 4000 deep (over HTTP and over Zenoh).

    python -m mboa.bench.hostile --out docs/results/reliability.md [--only json-60mb,forged]
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import select  # noqa: E402
import socket  # noqa: E402
import struct  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Callable, Iterable  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import httpx  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mboa.bench.results import print_above  # noqa: E402
from mboa.bench.soak import command_line, machine_line, tree_memory, write_section  # noqa: E402

MODULE = "mboa.bench.hostile"
TIMEOUT = 300.0  # seconds for one hostile request


# -- a fresh server per case, its RSS, whether it stays up ----------------------------------------------
@dataclass
class Server:
    url: str
    endpoint: str
    port: int
    process: subprocess.Popen
    log_path: Path
    rss: list[int] = field(default_factory=list)  # the server process's
    pss: list[int] = field(default_factory=list)  # the server's with its child processes (parsers, compute)

    @property
    def http(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=TIMEOUT)

    def alive(self) -> bool:
        if self.process.poll() is not None:
            return False
        try:
            return httpx.get(f"{self.url}/healthz", timeout=15).status_code == 200
        except httpx.HTTPError:
            return False


@contextmanager
def fresh_server(workdir: Path, name: str):
    from mboa.bench.demo import _free_port, start_server

    port = _free_port()
    url, endpoint = f"http://127.0.0.1:{port}", f"tcp/127.0.0.1:{_free_port()}"
    log_path = workdir / f"{name}.log"
    flags = ["--zenoh-listen", endpoint, "--log-level", "warning"]
    process = start_server(f"sqlite:///{workdir / name}.db", port, flags, log_path)
    try:
        yield Server(url, endpoint, port, process, log_path)
    finally:
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


@contextmanager
def sampling_rss(server: Server, every: float = 0.01):
    import psutil

    process, stop = psutil.Process(server.process.pid), threading.Event()

    def sample() -> None:
        while not stop.is_set():
            try:
                rss, pss = tree_memory(process)
                server.rss.append(rss)
                server.pss.append(pss)
            except psutil.Error:
                return  # the process is gone
            stop.wait(every)

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


@contextmanager
def timing_health(server: Server, every: float = 0.02):
    """Yields a list that receives /healthz latencies (seconds; inf for a failure) while the block runs."""
    latencies: list[float] = []
    stop = threading.Event()

    def poll() -> None:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            while not stop.is_set():
                started = time.perf_counter()
                try:
                    ok = http.get("/healthz").status_code == 200
                except httpx.HTTPError:
                    ok = False
                latencies.append(time.perf_counter() - started if ok else float("inf"))
                stop.wait(every)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        yield latencies
    finally:
        stop.set()
        thread.join()


def mb(n: float) -> str:
    return f"{n / 2**20:.0f}"


# -- replies --------------------------------------------------------------------------------------------
def reply_of(response: httpx.Response) -> str:
    """``status code`` of a reply, saying so when the body is not {detail, code} JSON."""
    try:
        body = response.json()
        code = body.get("code") if isinstance(body, dict) else None
    except ValueError:
        code = None
    if response.status_code < 400:
        return str(response.status_code)
    if code is None:
        return f"{response.status_code} (not {{detail, code}}: {response.headers.get('content-type')})"
    return f"{response.status_code} {code}"


def send(call: Callable[[], httpx.Response]) -> str:
    try:
        return reply_of(call())
    except httpx.HTTPError as error:
        return f"no reply ({type(error).__name__})"


def summarize(replies: Iterable[str]) -> str:
    counts = Counter(replies)
    return ", ".join(f"{n} x {reply}" if n > 1 else reply for reply, n in counts.items())


def raw_http(port: int, head: bytes, chunks: Iterable[bytes] = ()) -> tuple[str, int]:
    """Send a request as raw bytes (its head, then the body chunks as they come) and read the reply, even
    when the server answers before the body is all sent. Returns (``status code``, bytes of body sent)."""
    sent = 0
    with socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT) as sock:
        sock.sendall(head)
        try:
            for chunk in chunks:
                sock.sendall(chunk)
                sent += len(chunk)
                if select.select([sock], [], [], 0)[0]:
                    break  # the server has answered
        except OSError:  # the server closed the connection: its reply may be waiting
            pass
        data = b""
        sock.settimeout(30)
        try:
            while b"\r\n\r\n" not in data or not _complete(data):
                piece = sock.recv(65536)
                if not piece:
                    break
                data += piece
        except OSError:
            pass
    if not data:
        return "no reply (connection closed)", sent
    head_text, _, body = data.partition(b"\r\n\r\n")
    status = int(head_text.split(b" ", 2)[1])
    if status < 400:
        return str(status), sent
    try:
        code = json.loads(body[: _content_length(head_text) or len(body)]).get("code")
        return f"{status} {code}", sent
    except (ValueError, AttributeError):
        return f"{status} (not {{detail, code}} JSON)", sent


def _content_length(head: bytes) -> int | None:
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return int(value.strip())
    return None


def _complete(data: bytes) -> bool:
    head, _, body = data.partition(b"\r\n\r\n")
    length = _content_length(head)
    return length is None or len(body) >= length


# -- studies and bodies ----------------------------------------------------------------------------------
def boa_spec(name: str, **overrides):
    from mboa.sims.cartpole import preset

    return preset(name=name, algorithm="boa", model=None, **overrides)


def create(http: httpx.Client, spec) -> httpx.Response:
    return http.post("/v1/studies", json=spec.model_dump(mode="json", by_alias=True))


def ask(http: httpx.Client, name: str, worker: str = "hostile") -> dict:
    response = http.post(f"/v1/studies/{name}/ask", json={"worker_id": worker, "lease_seconds": 3600})
    response.raise_for_status()
    return response.json()


def json_tell_body(
    steps: int, secret: str | None, compact: bool = False, seed: int = 0, width: int = 4
) -> bytes:
    """A JSON tell of ``steps`` steps of ``width`` state variables and one action (cart-pole's shapes by
    default): random floats (about 20 characters each), or zeros."""
    if compact:
        states = "[" + ",".join(["[" + ",".join(["0.0"] * width) + "]"] * (steps + 1)) + "]"
        actions = "[" + ",".join(["[0.0]"] * steps) + "]"
        rewards = "[" + ",".join(["0.0"] * steps) + "]"
        total = 0.0
    else:
        rng = np.random.default_rng(seed)
        states = json.dumps(rng.normal(size=(steps + 1, width)).tolist())
        actions = json.dumps(rng.normal(size=(steps, 1)).tolist())
        reward_values = rng.normal(size=steps)
        rewards, total = json.dumps(reward_values.tolist()), float(np.sum(reward_values))
    trajectory = f'{{"states":{states},"actions":{actions},"rewards":{rewards},"terminated":false}}'
    # The return is the rewards' sum, as the server requires of every tell.
    return (
        f'{{"return":{json.dumps(total)},"secret":{json.dumps(secret)},"trajectory":{trajectory}}}'.encode()
    )


def binary_tell_body(steps: int, secret: str | None) -> bytes:
    from mboa.client.schema import Trajectory
    from mboa.client.wire import encode_tell

    trajectory = Trajectory.from_checked_arrays(
        np.zeros((steps + 1, 4)), np.zeros((steps, 1)), np.zeros(steps), False
    )
    return encode_tell(0.0, trajectory, secret=secret)  # the sum of its (zero) rewards


JSON = {"Content-Type": "application/json"}
BINARY = {"Content-Type": "application/octet-stream"}


def tell_path(name: str, trial: dict) -> str:
    return f"/v1/studies/{name}/trials/{trial['id']}/tell"


@contextmanager
def zenoh_session(endpoint: str):
    import zenoh

    from mboa.client.zenoh_client import session_config

    session = zenoh.open(session_config("client", connect=[endpoint]))
    try:
        yield session
    finally:
        session.close()


def zenoh_query(session, key: str, payload: bytes, timeout: float = TIMEOUT) -> str:
    from mboa.client.wire import decode_error

    replies = list(session.get(key, payload=payload, timeout=timeout))
    if not replies:
        return "no reply"
    reply = replies[0]
    if reply.err is None:
        return "ok"
    decoded = decode_error(reply.err.payload.to_bytes())
    if decoded is None:
        return f"Zenoh error {reply.err.payload.to_bytes()[:80]!r}"
    return f"{decoded[0]} {decoded[1]}"


# -- the cases -----------------------------------------------------------------------------------------
@dataclass
class Outcome:
    request: str
    reply: str
    note: str = ""


_BODY_CACHE: dict[tuple, bytes] = {}
WIDE = 27  # state variables of the study that can take a 60 MB tell: 10^5 steps of 27 + 1 + 1 numbers


def body_60mb(secret: str | None, width: int) -> bytes:
    """A JSON tell of about 60 MB (random floats): 470 000 cart-pole steps, or 10^5 steps of ``width``."""
    steps = 470_000 if width == 4 else 100_000
    if width not in _BODY_CACHE:
        _BODY_CACHE[width] = json_tell_body(steps, "SECRET", width=width)
    return _BODY_CACHE[width].replace(b'"SECRET"', json.dumps(secret).encode(), 1)


def wide_spec(name: str):
    """A BOA study whose tells may be 60 MB: 27 state variables, episodes of up to 10^5 steps."""
    spec = boa_spec(name, max_episode_steps=100_000)
    policy = spec.policy.model_copy(update={"observation_size": WIDE, "observation_scale": None})
    return spec.model_copy(update={"policy": policy})


def case_json_60mb(server: Server) -> Outcome:
    with server.http as http:
        create(http, boa_spec("big")).raise_for_status()
        trial = ask(http, "big")
        body = body_60mb(trial.get("secret"), 4)
        reply = send(lambda: http.post(tell_path("big", trial), content=body, headers=JSON))
    return Outcome(f"{len(body) / 1e6:.0f} MB JSON tell (470 000 steps) to a cart-pole BOA study", reply)


def _json_60mb_fits(server: Server, count: int) -> Outcome:
    with server.http as http:
        create(http, wide_spec("wide")).raise_for_status()
        trials = [ask(http, "wide", f"w{k}") for k in range(count)]
    bodies = [body_60mb(t.get("secret"), WIDE) for t in trials]
    replies: list[str] = [""] * count
    seconds: list[float] = [0.0] * count

    def one(k: int) -> None:
        with server.http as http:
            started = time.perf_counter()
            replies[k] = send(
                lambda: http.post(tell_path("wide", trials[k]), content=bodies[k], headers=JSON)
            )
            seconds[k] = time.perf_counter() - started

    with timing_health(server) as health:
        threads = [threading.Thread(target=one, args=(k,)) for k in range(count)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    what = "a" if count == 1 else f"{count} at once:"
    return Outcome(
        f"{what} {len(bodies[0]) / 1e6:.0f} MB JSON tell (10^5 steps of {WIDE} + 1 + 1 numbers) to a BOA study "
        "whose bound takes it",
        summarize(replies),
        f"slowest reply {max(seconds):.1f} s; /healthz max {max(health, default=float('nan')) * 1e3:.0f} ms",
    )


def case_json_60mb_fits(server: Server) -> Outcome:
    return _json_60mb_fits(server, 1)


def case_json_60mb_x5(server: Server) -> Outcome:
    return _json_60mb_fits(server, 5)


def case_steps_1e6(server: Server) -> Outcome:
    steps = 1_000_000
    parts, worst = [], []
    with server.http as http:
        create(http, boa_spec("long")).raise_for_status()
        for form in ("JSON", "binary", "zenoh"):
            trial = ask(http, "long", f"w-{form}")
            with timing_health(server) as health:
                started = time.perf_counter()
                if form == "zenoh":
                    with zenoh_session(server.endpoint) as session:
                        reply = zenoh_query(
                            session,
                            f"mboa/studies/long/trials/{trial['id']}/tell",
                            binary_tell_body(steps, trial.get("secret")),
                        )
                else:
                    body = (
                        json_tell_body(steps, trial.get("secret"), compact=True)
                        if form == "JSON"
                        else binary_tell_body(steps, trial.get("secret"))
                    )
                    headers = JSON if form == "JSON" else BINARY
                    path = tell_path("long", trial)
                    reply = send(lambda b=body, h=headers, p=path: http.post(p, content=b, headers=h))
                seconds = time.perf_counter() - started
            worst.append(max(health, default=float("nan")))
            parts.append(f"{form}: {reply} in {seconds:.2f} s")
    note = "/healthz max during each: " + ", ".join(f"{w * 1e3:.0f} ms" for w in worst)
    return Outcome(
        "a 10^6-step tell: compact JSON (28 MB), MBW1 over HTTP, MBW1 over Zenoh (48 MB)",
        "; ".join(parts),
        note,
    )


def case_boa_huge(server: Server) -> Outcome:
    steps = 100_000
    with server.http as http:
        created = create(http, boa_spec("huge", max_episode_steps=steps))
        if created.status_code >= 400:
            return Outcome("BOA study, max_episode_steps 100 000", f"create: {reply_of(created)}")
        replies = []
        before = server.rss[-1] if server.rss else 0
        for k in range(6):
            trial = ask(http, "huge", f"w{k}")
            body = json_tell_body(steps, trial.get("secret"), seed=k)
            replies.append(
                send(lambda b=body, t=trial: http.post(tell_path("huge", t), content=b, headers=JSON))
            )
        time.sleep(1.0)
        after = server.rss[-1] if server.rss else 0
        create(http, boa_spec("default")).raise_for_status()
        trial = ask(http, "default")
        over = send(
            lambda: http.post(
                tell_path("default", trial), content=json_tell_body(steps, trial.get("secret")), headers=JSON
            )
        )
    size = len(body) / 1e6
    return Outcome(
        f"6 tells of 100 000 steps ({size:.0f} MB JSON each) to a BOA study of max_episode_steps 100 000; "
        "one to a study of the default bound",
        f"{summarize(replies)}; default bound: {over}",
        f"RSS {mb(before)} MB before the tells, {mb(after)} MB after them",
    )


def case_huge_spec(server: Server) -> Outcome:
    from mboa.sims.cartpole import preset

    spec = preset(name="vast")
    data = spec.model_dump(mode="json")
    data["model"].update(rollouts=10_000, horizon=100_000)
    with server.http as http:
        created = http.post("/v1/studies", json=data)
        reply = f"create: {reply_of(created)}"
        note = ""
        if created.status_code < 400:
            started = time.perf_counter()
            asked = send(
                lambda: http.post("/v1/studies/vast/ask", json={"worker_id": "w", "lease_seconds": 600})
            )
            reply += f"; ask: {asked} in {time.perf_counter() - started:.1f} s"
        else:
            detail = created.json().get("detail")
            note = f"detail: {str(detail)[:160]}"
    return Outcome("MBOA spec with rollouts 10 000, horizon 100 000", reply, note)


def _episode(spec, theta, seed):
    from mboa.client.policies import Policy
    from mboa.client.worker import run_episode
    from mboa.sims.cartpole import CartPoleEnv

    return run_episode(
        CartPoleEnv(), Policy(spec.policy), np.asarray(theta), np.random.default_rng(seed), 1000
    )


def _tell_episode(http: httpx.Client, spec, trial: dict, seed: int) -> None:
    ret, trajectory = _episode(spec, trial["theta"], seed)
    body = {"return": ret, "trajectory": trajectory.model_dump(mode="json"), "secret": trial.get("secret")}
    response = http.post(tell_path(spec.name, trial), json=body)
    response.raise_for_status()


def _timed_ask(http: httpx.Client, name: str, worker: str) -> tuple[float, dict]:
    started = time.perf_counter()
    trial = ask(http, name, worker)
    return time.perf_counter() - started, trial


BALANCING_THETA = [0.05, 0.12, 0.29, 0.34]  # holds the cart-pole up for its whole horizon


def _add_and_tell(http: httpx.Client, spec, theta, seed: int) -> None:
    body = {"theta": theta, "worker_id": "setup", "lease_seconds": 3600}
    response = http.post(f"/v1/studies/{spec.name}/trials", json=body)
    response.raise_for_status()
    _tell_episode(http, spec, response.json(), seed)


def _slow_spec(budget: int | None):
    from mboa.sims.cartpole import preset

    model = {**preset().model.model_dump(mode="json"), "rollouts": 400}
    return preset(name="slow", model=model, **({"acquisition": {"budget": budget}} if budget else {}))


def case_slow_study(server: Server) -> Outcome:
    """The slow study learns from balancing episodes, so that its model rollouts run their whole horizon."""
    from mboa.sims.cartpole import preset

    other = preset(name="other", acquisition={"budget": 60})
    with server.http as http:
        slow, note = _slow_spec(None), ""
        created = create(http, slow)
        if created.status_code >= 400:  # the default acquisition budget is over the limit: take a smaller one
            # 400 rollouts x 1000 steps x (50 + the polish's 12 points) is just under the default limit.
            note = f"rollouts 400 with the default budget 400: {reply_of(created)}; measured with budget 50. "
            slow = _slow_spec(50)
            created = create(http, slow)
            if created.status_code >= 400:
                return Outcome("MBOA study with rollouts 400", f"create: {reply_of(created)}", note)
        create(http, other).raise_for_status()
        for k, spec in enumerate((slow, other)):
            _add_and_tell(http, spec, BALANCING_THETA, seed=k)
            _tell_episode(http, spec, ask(http, spec.name, "setup"), seed=10 + k)

        def other_ask_after_tell(wait: float) -> float:
            trial = ask(http, "other", "w")
            _tell_episode(http, other, trial, seed=int(time.time() * 1e3) % 2**31)
            time.sleep(wait)
            seconds, trial = _timed_ask(http, "other", "w")
            _tell_episode(http, other, trial, seed=1 + int(time.time() * 1e3) % 2**31)
            return seconds

        # 1. the other study alone: its ask after its prefetch had time, and its ask right after a tell.
        idle = min(other_ask_after_tell(3.0) for _ in range(2))
        cold = other_ask_after_tell(0.0)
        # 2. the slow study's prefetch running (started by a tell), the other study told and asked 3 s later.
        slow_trial = ask(http, "slow", "slow-w")
        _tell_episode(http, slow, slow_trial, seed=20)
        during_prefetch = other_ask_after_tell(3.0)
        prefetched_slow, _ = _timed_ask(http, "slow", "slow-w")  # waits for what is left of the prefetch
        # 3. the slow study's ask computing (a trial added meanwhile: nothing ahead), the other asking.
        _add_and_tell(http, slow, BALANCING_THETA, seed=21)
        slow_ask: dict = {}

        def slow_asks() -> None:
            with server.http as second:
                slow_ask["seconds"] = _timed_ask(second, "slow", "slow-w2")[0]

        thread = threading.Thread(target=slow_asks)
        thread.start()
        time.sleep(0.5)
        during_ask = other_ask_after_tell(1.0)
        thread.join()
    reply = (
        f"other study's ask: {idle:.3f} s on an idle server ({cold:.3f} s right after its tell), "
        f"{during_prefetch:.3f} s while the slow study's prefetch runs, {during_ask:.3f} s while the slow "
        "study's ask computes"
    )
    return Outcome(
        "MBOA study (rollouts 400, trained on balancing episodes) computing while another study asks",
        reply,
        note + f"slow study's ask: {slow_ask.get('seconds', float('nan')):.1f} s computed, "
        f"{prefetched_slow:.1f} s waiting for its prefetch",
    )


def _chunks(total: int, chunk: bytes) -> Iterable[bytes]:
    sent = 0
    while sent < total:
        piece = chunk[: total - sent]
        sent += len(piece)
        yield b"%x\r\n%s\r\n" % (len(piece), piece)
    yield b"0\r\n\r\n"


def _chunked_head(path: str, port: int) -> bytes:
    return (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
        "Transfer-Encoding: chunked\r\n\r\n"
    ).encode()


def case_chunked(server: Server) -> Outcome:
    with server.http as http:
        create(http, boa_spec("chunk")).raise_for_status()
        trial = ask(http, "chunk")
    total = 70 * 2**20
    started = time.perf_counter()
    create_reply, create_sent = raw_http(
        server.port, _chunked_head("/v1/studies", server.port), _chunks(total, b" " * 2**20)
    )
    create_seconds = time.perf_counter() - started
    tell_reply, tell_sent = raw_http(
        server.port, _chunked_head(tell_path("chunk", trial), server.port), _chunks(total, b" " * 2**20)
    )
    return Outcome(
        "chunked bodies of 70 MiB: to create (limit 64 MiB) and to a tell (limit: the study's bound)",
        f"create: {create_reply}; tell: {tell_reply}",
        f"refused after {create_sent / 2**20:.0f} MiB ({create_seconds:.2f} s) and {tell_sent / 2**20:.0f} MiB sent",
    )


def case_forged(server: Server) -> Outcome:
    with server.http as http:
        create(http, boa_spec("victim")).raise_for_status()
        trial = ask(http, "victim", "victim-worker")
        path = f"/v1/studies/victim/trials/{trial['id']}"
        forged = {"return": 1e12}
        no_secret = send(lambda: http.post(f"{path}/tell", json=forged))
        wrong = send(lambda: http.post(f"{path}/tell", json={**forged, "secret": "0" * 32}))
        fail = send(lambda: http.post(f"{path}/fail", json={"reason": "forged"}))
        beat = send(lambda: http.post(f"{path}/heartbeat", json={"secret": "guess"}))
        real = send(lambda: http.post(f"{path}/tell", json={"return": 1.0, "secret": trial.get("secret")}))
        best = http.get("/v1/studies/victim/best").json().get("return")
        state = http.get(path).json().get("state")
    return Outcome(
        "tell (return 1e12) without the secret and with a wrong one, fail and heartbeat without it, then the "
        "real worker's tell",
        f"no secret: {no_secret}; wrong secret: {wrong}; fail: {fail}; heartbeat: {beat}; real tell: {real}",
        f"trial {state}, best return {best}",
    )


def case_cross_site(server: Server) -> Outcome:
    with server.http as http:
        create(http, boa_spec("site")).raise_for_status()
        trial = ask(http, "site")
        before = http.get("/v1/studies/site").json()["n_trials"]
        origin = {"Origin": "http://evil.example"}
        path = f"/v1/studies/site/trials/{trial['id']}"
        replies = {
            "ask text/plain": send(
                lambda: http.post(
                    "/v1/studies/site/ask", content=b"", headers={**origin, "Content-Type": "text/plain"}
                )
            ),
            "ask form": send(
                lambda: http.post(
                    "/v1/studies/site/ask",
                    content=b"a=b",
                    headers={**origin, "Content-Type": "application/x-www-form-urlencoded"},
                )
            ),
            "ask no type": send(lambda: http.post("/v1/studies/site/ask", headers=origin)),
            "heartbeat text/plain": send(
                lambda: http.post(
                    f"{path}/heartbeat", content=b"", headers={**origin, "Content-Type": "text/plain"}
                )
            ),
            "fail text/plain": send(
                lambda: http.post(
                    f"{path}/fail", content=b"", headers={**origin, "Content-Type": "text/plain"}
                )
            ),
        }
        after = http.get("/v1/studies/site").json()["n_trials"]
        state = http.get(path).json().get("state")
    return Outcome(
        "bodiless POSTs with Origin: http://evil.example",
        "; ".join(f"{k}: {v}" for k, v in replies.items()),
        f"trials {before} before, {after} after; the running trial is {state}",
    )


def case_host(server: Server) -> Outcome:
    replies = []
    for host in ("evil.example", f"evil.example:{server.port}", "127.0.0.1.evil.example"):
        head = f"GET /v1/studies HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode()
        replies.append(f"Host {host}: {raw_http(server.port, head)[0]}")
    head = b"GET /v1/studies HTTP/1.1\r\nConnection: close\r\n\r\n"  # HTTP/1.1 requires a Host
    replies.append(f"no Host: {raw_http(server.port, head)[0]}")
    head = b"GET /healthz HTTP/1.1\r\nHost: evil.example\r\nConnection: close\r\n\r\n"
    health = raw_http(server.port, head)[0]
    return Outcome("GET /v1/studies with a foreign Host header", "; ".join(replies), f"/healthz: {health}")


def case_malformed(server: Server) -> Outcome:
    from mboa.client.wire import MAGIC

    nested = b"[" * 4000
    binary = MAGIC + struct.pack("<I", len(nested)) + nested
    with server.http as http:
        create(http, boa_spec("bad")).raise_for_status()
        trial = ask(http, "bad")
        path = tell_path("bad", trial)
        replies = {
            "not JSON": send(lambda: http.post("/v1/studies", content=b"{", headers=JSON)),
            "nested 100 000 deep": send(
                lambda: http.post("/v1/studies", content=b"[" * 100_000, headers=JSON)
            ),
            "invalid UTF-8": send(
                lambda: http.post("/v1/studies", content=b'{"name": "\xff\xfe"}', headers=JSON)
            ),
            "NaN return": send(
                lambda: http.post(
                    path,
                    content=b'{"return": NaN, "secret": %s}' % json.dumps(trial.get("secret")).encode(),
                    headers=JSON,
                )
            ),
            "tell nested 100 000 deep": send(lambda: http.post(path, content=b"[" * 100_000, headers=JSON)),
            "MBW1 header nested 4000 deep": send(lambda: http.post(path, content=binary, headers=BINARY)),
        }
        with zenoh_session(server.endpoint) as session:
            replies["Zenoh: MBW1 header nested 4000 deep"] = zenoh_query(
                session, f"mboa/studies/bad/trials/{trial['id']}/tell", binary, timeout=60
            )
            replies["Zenoh: create, not JSON"] = zenoh_query(
                session, "mboa/studies/bad2/create", b"{", timeout=60
            )
    return Outcome("malformed bodies", "; ".join(f"{k}: {v}" for k, v in replies.items()))


CASES: dict[str, tuple[str, Callable[[Server], Outcome]]] = {
    "json-60mb": ("a 60 MB JSON tell", case_json_60mb),
    "json-60mb-fits": ("a 60 MB JSON tell the study takes", case_json_60mb_fits),
    "json-60mb-x5": ("five 60 MB JSON tells at once", case_json_60mb_x5),
    "steps-1e6": ("a 10^6-step trajectory", case_steps_1e6),
    "boa-huge": ("a BOA study with huge trajectories", case_boa_huge),
    "huge-spec": ("rollouts 10 000, horizon 100 000", case_huge_spec),
    "slow-study": ("rollouts 400 slowing another study", case_slow_study),
    "chunked": ("chunked body over the limit", case_chunked),
    "forged": ("forged tell, fail, heartbeat", case_forged),
    "cross-site": ("bodiless cross-site POSTs", case_cross_site),
    "host": ("wrong Host", case_host),
    "malformed": ("malformed JSON and binary", case_malformed),
}


@dataclass
class Row:
    case: str
    outcome: Outcome
    seconds: float
    base_rss: int
    peak_rss: int
    peak_pss: int
    up: bool


def run_case(workdir: Path, key: str) -> Row:
    title, function = CASES[key]
    with fresh_server(workdir, key) as server:
        with sampling_rss(server):
            time.sleep(0.1)
            base = server.rss[0] if server.rss else 0
            started = time.perf_counter()
            try:
                outcome = function(server)
            except Exception as error:  # noqa: BLE001 - the case's own failure is its result
                outcome = Outcome(title, f"the case failed: {type(error).__name__}: {str(error)[:200]}")
            seconds = time.perf_counter() - started
        up = server.alive()
        if not up:
            outcome.note += f" server log: {server.log_path.read_text(errors='replace')[-300:]!r}"
    return Row(title, outcome, seconds, base, max(server.rss, default=0), max(server.pss, default=0), up)


def table(rows: list[Row]) -> str:
    lines = [
        "| case | request | reply (status code) | case time [s] | server RSS at start / peak [MB] | "
        "peak PSS with its parser processes [MB] | server up after | notes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        o = row.outcome
        lines.append(
            f"| {row.case} | {o.request} | {o.reply} | {row.seconds:.1f} | {mb(row.base_rss)} / "
            f"{mb(row.peak_rss)} | {mb(row.peak_pss)} | {'yes' if row.up else '**NO**'} | {o.note} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help=f"comma-separated cases of: {', '.join(CASES)}")
    parser.add_argument("--out", metavar="FILE", help="write the section to this Markdown file")
    args = parser.parse_args(argv)
    keys = args.only.split(",") if args.only else list(CASES)
    unknown = [k for k in keys if k not in CASES]
    if unknown:
        parser.error(f"unknown cases {unknown}; the cases are {', '.join(CASES)}")
    load_before = os.getloadavg()
    rows = []
    # A bar of cases on stderr, only on a terminal (disable=None); each case's line is printed above it.
    bar = tqdm(keys, desc="hostile input", unit="case", disable=None)
    with tempfile.TemporaryDirectory(prefix="mboa-hostile-") as tmp:
        for key in bar:
            bar.set_postfix_str(key)
            row = run_case(Path(tmp), key)
            peaks = f"peak {mb(row.peak_rss)} MB, PSS {mb(row.peak_pss)} MB"
            print_above(
                bar,
                f"{key}: {row.outcome.reply} ({row.seconds:.1f} s, {peaks}, up {row.up})",
                file=sys.stderr,
                flush=True,
            )
            rows.append(row)
    text = "\n".join(
        [
            "## Hostile input",
            "",
            f"Command: `{command_line(MODULE, argv)}`",
            "",
            "Each case on a freshly started server (HTTP and Zenoh on loopback, SQLite); its RSS, and the PSS "
            "of it with its child processes (JSON parsers and compute processes; PSS counts a page they share once), "
            "sampled every 10 ms "
            "while the case ran; afterwards, whether the process was alive and answered /healthz.",
            "",
            table(rows),
            "",
            machine_line(load_before, os.getloadavg()),
        ]
    )
    print(text)
    if args.out:
        write_section(args.out, "hostile", text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
