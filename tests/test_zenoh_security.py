"""Security over Zenoh: the secured router of deploy/zenoh/ (TLS, user/password, access control), opened from
Python on loopback with secrets that deploy/zenoh/make-secrets.sh makes for the test, and the server's token,
role and trial-secret checks on its queryables, through a real ``mboa serve``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from mboa.client import Client, ServiceError, ServiceUnavailableError, ZenohClient
from mboa.client.schema import Trial
from mboa.client.wire import encode_tell, study_key
from mboa.client.zenoh_client import session_config
from mboa.service.auth import new_token, token_entry
from tests.conftest import ROOT, episode, free_port, free_zenoh_endpoint, small_spec, trajectory_rows

DEPLOY = ROOT / "deploy" / "zenoh"
ROUTER_CONFIG = DEPLOY / "router.json5"
MAKE_SECRETS = DEPLOY / "make-secrets.sh"


# -- the secrets and the router ------------------------------------------------------------------------------
def make_secrets(directory: Path) -> Path:
    """deploy/zenoh/make-secrets.sh into ``directory``: a CA, the router's certificate for localhost and
    127.0.0.1, credentials.txt, server.json5 and worker.json5."""
    subprocess.run(
        ["sh", str(MAKE_SECRETS), str(directory), "localhost", "127.0.0.1"],
        check=True,
        capture_output=True,
        text=True,
    )
    return directory


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    return make_secrets(tmp_path_factory.mktemp("zenoh-secrets"))


def router_config(secrets: Path, endpoint: str) -> zenoh.Config:
    """deploy/zenoh/router.json5 as it is, but for the endpoint (a free loopback port) and the paths of the
    secrets (mounted at /etc/zenoh/mboa in a deployment)."""
    config = zenoh.Config.from_file(str(ROUTER_CONFIG))
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(secrets / "credentials.txt")))
    config.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(secrets / "router.pem")))
    config.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(secrets / "router-key.pem")))
    return config


@pytest.fixture
def router(secrets):
    """The secured router on a free loopback port; yields its ``tls/localhost:PORT`` endpoint."""
    port = free_port()
    session = zenoh.open(router_config(secrets, f"tls/127.0.0.1:{port}"))
    try:
        yield session, f"tls/localhost:{port}"
    finally:
        session.close()


def config_with(path: Path, tmp_path: Path, name: str, **changes) -> Path:
    """A copy of the Zenoh configuration ``path`` with ``changes`` (key path with "/" as "__" -> value)."""
    config = zenoh.Config.from_file(str(path))
    for key, value in changes.items():
        config.insert_json5(key.replace("__", "/"), json.dumps(value))
    copy = tmp_path / name
    copy.write_text(str(config))
    return copy


def zenoh_session(endpoint: str, config_file: Path) -> zenoh.Session:
    return zenoh.open(session_config("client", connect=[endpoint], config_file=config_file))


def eventually(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


# -- tokens and the real server ------------------------------------------------------------------------------
TOKENS = {name: new_token() for name in ("ops", "robots", "dashboard", "other-robots")}


def write_token_file(directory: Path) -> Path:
    entries = [
        token_entry("ops", "admin", TOKENS["ops"]),
        token_entry("robots", "worker", TOKENS["robots"], ["pole*"]),
        token_entry("dashboard", "read", TOKENS["dashboard"], ["pole*"]),
        token_entry("other-robots", "worker", TOKENS["other-robots"], ["pole*"]),
    ]
    path = directory / "tokens.json"
    path.write_text(json.dumps({"tokens": entries}))
    path.chmod(0o600)
    return path


@pytest.fixture(autouse=True)
def _no_token_in_the_environment(monkeypatch):
    monkeypatch.delenv("MBOA_TOKEN", raising=False)


@pytest.fixture
def secured_server(server_factory, tmp_path):
    """A server with tokens, listening for Zenoh on a free loopback port (no router)."""
    return server_factory(
        zenoh_endpoint=free_zenoh_endpoint(), extra_args=("--token-file", str(write_token_file(tmp_path)))
    )


def raw_query(
    session: zenoh.Session, key: str, payload: bytes | None = None, attachment=None
) -> dict | bytes:
    """One query: the reply's payload, or the error reply's body (a dict)."""
    replies = list(session.get(key, payload=payload, attachment=attachment, timeout=30))
    assert len(replies) == 1, f"{key}: {len(replies)} replies, not one"
    if replies[0].err is not None:
        return json.loads(replies[0].err.payload.to_bytes())
    return replies[0].ok.payload.to_bytes()


def bearer(name: str) -> str:
    return f"Bearer {TOKENS[name]}"


# -- the router's configuration ------------------------------------------------------------------------------
def test_the_router_configuration_is_tls_only_authenticated_and_denies_by_default(secrets):
    config = zenoh.Config.from_file(str(ROUTER_CONFIG))
    assert all(e.startswith("tls/") for e in json.loads(config.get_json("listen/endpoints")))
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file"))
    acl = json.loads(config.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in acl["rules"]}
    assert all(rule["permission"] == "allow" for rule in rules.values()), "deny by default, allow by rule"
    for rule in rules.values():
        assert all(k.startswith("mboa/") for k in rule["key_exprs"]), f"{rule['id']} reaches beyond mboa/**"
    used = {r for policy in acl["policies"] for r in policy["rules"]}
    assert used == set(rules), "every rule is used by a policy"
    users = {u for subject in acl["subjects"] for u in subject["usernames"]}
    assert users == {"mboa-server", "mboa-worker"}
    dictionary = (secrets / "credentials.txt").read_text().split()
    assert sorted(line.split(":", 1)[0] for line in dictionary) == ["mboa-server", "mboa-worker"]
    assert (secrets / "ca-key.pem").stat().st_mode & 0o077 == 0, "the CA's key is readable by others"
    for client in ("server.json5", "worker.json5"):
        loaded = zenoh.Config.from_file(str(secrets / client))
        assert json.loads(loaded.get_json("transport/link/tls/root_ca_certificate")) == str(
            secrets / "ca.pem"
        )


# -- user and password ---------------------------------------------------------------------------------------
def test_a_wrong_password_or_none_opens_no_session(router, secrets, tmp_path):
    _, endpoint = router
    worker = secrets / "worker.json5"
    with zenoh_session(endpoint, worker):
        pass  # the right password opens one
    wrong = config_with(worker, tmp_path, "wrong.json", transport__auth__usrpwd__password="not-the-password")
    unknown = config_with(worker, tmp_path, "unknown.json", transport__auth__usrpwd__user="mallory")
    anonymous = config_with(worker, tmp_path, "anonymous.json", transport__auth__usrpwd={})
    for config in (wrong, unknown, anonymous):
        with pytest.raises(zenoh.ZError):
            zenoh_session(endpoint, config).close()
        started = time.monotonic()
        with pytest.raises(ServiceUnavailableError) as refused:
            ZenohClient(endpoint, config_file=config, retry_seconds=1.0)
        assert time.monotonic() - started < 10
        assert "the Zenoh session was refused" in str(refused.value), str(refused.value)


def test_a_worker_runs_a_study_through_the_secured_router_against_a_real_server(
    router, secrets, server_factory, tmp_path
):
    """mboa serve joins the router with its own user (server.json5, --zenoh-connect, --zenoh-config) and
    tokens; a worker with the worker user and a worker token runs episodes through the router only."""
    _, endpoint = router
    tokens = write_token_file(tmp_path)
    server = server_factory(
        zenoh_endpoint=free_zenoh_endpoint(),  # conftest serves Zenoh on loopback too; nobody uses it here
        extra_args=("--token-file", str(tokens), "--zenoh-connect", endpoint)
        + ("--zenoh-config", str(secrets / "server.json5")),
    )
    spec = small_spec(max_trials=3)
    with ZenohClient(endpoint, token=TOKENS["robots"], config_file=secrets / "worker.json5") as client:
        study = client.create_study(spec)
        trial = study.ask(worker_id="rig-1")
        assert trial.secret, "the ask's reply carries the trial's secret"
        told = study.tell(trial, *episode(spec, trial.theta))
        assert told.state == "complete" and told.secret is None
    token_file = tmp_path / "robot.token"
    token_file.write_text(TOKENS["robots"] + "\n")
    worker = subprocess.run(
        [sys.executable, "-m", "mboa", "worker", "--task", "cartpole", "--study", "pole"]
        + ["--zenoh", endpoint, "--zenoh-config", str(secrets / "worker.json5")]
        + ["--token-file", str(token_file), "--worker-id", "rig-2", "--episodes", "2"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert worker.returncode == 0, worker.stderr
    with Client(server.url, token=TOKENS["ops"]) as http:
        trials = http.get_study("pole").trials()
    assert [(t.state, t.worker_id) for t in trials] == [
        ("complete", "rig-1"),
        ("complete", "rig-2"),
        ("complete", "rig-2"),
    ]
    assert trajectory_rows(server.db_path, "pole") == 3


def test_a_server_with_a_wrong_password_is_never_reached(router, secrets, server_factory, tmp_path):
    _, endpoint = router
    wrong = config_with(
        secrets / "server.json5", tmp_path, "server.json", transport__auth__usrpwd__password="wrong"
    )
    server_factory(
        zenoh_endpoint=free_zenoh_endpoint(),
        extra_args=("--token-file", str(write_token_file(tmp_path)), "--zenoh-connect", endpoint)
        + ("--zenoh-config", str(wrong)),
    )
    client = ZenohClient(endpoint, token=TOKENS["ops"], config_file=secrets / "worker.json5", retry_seconds=2)
    with client, pytest.raises(ServiceUnavailableError) as unreachable:
        client.studies()
    assert "no MBOA server is reachable" in str(unreachable.value)


def test_the_server_itself_can_be_the_secured_router(secrets, server_factory, tmp_path):
    """mboa serve listening on a tls/ endpoint with router.json5's authentication, certificate and access
    control as its --zenoh-config: workers connect to it directly."""
    port = free_port()
    config = tmp_path / "server-router.json"
    config.write_text(str(router_config(secrets, f"tls/127.0.0.1:{port}")))
    server = server_factory(
        zenoh_endpoint=f"tls/127.0.0.1:{port}",
        extra_args=("--token-file", str(write_token_file(tmp_path)), "--zenoh-config", str(config)),
    )
    endpoint = f"tls/localhost:{port}"
    spec = small_spec(max_trials=2)
    with ZenohClient(endpoint, token=TOKENS["robots"], config_file=secrets / "worker.json5") as client:
        study = client.create_study(spec)
        for k in range(2):
            trial = study.ask(worker_id="rig")
            assert study.tell(trial, *episode(spec, trial.theta, k)).state == "complete"
    wrong = config_with(
        secrets / "worker.json5", tmp_path, "wrong.json", transport__auth__usrpwd__password="x"
    )
    with pytest.raises(ServiceUnavailableError):
        ZenohClient(endpoint, token=TOKENS["robots"], config_file=wrong, retry_seconds=1.0)
    with Client(server.url, token=TOKENS["ops"]) as http:
        assert http.get_study("pole").summary().n_complete == 2


# -- the access-control list ---------------------------------------------------------------------------------
def test_the_access_control_list_confines_worker_users_to_their_part_of_mboa(router, secrets):
    """A worker user may query mboa/studies/** and hold tokens on mboa/workers/**; it may not put anything,
    query or declare tokens elsewhere, answer queries (impersonate the server) or declare a server token.
    The router's own session (not subject to the list) sees what gets through."""
    router_session, endpoint = router
    worker_config = secrets / "worker.json5"
    seen_puts, seen_queries, seen_tokens = [], [], []
    router_subscriber = router_session.declare_subscriber("**", lambda s: seen_puts.append(str(s.key_expr)))

    def answer_at_the_router(query: zenoh.Query) -> None:
        seen_queries.append(str(query.key_expr))
        query.reply(query.key_expr, b"router")
        query.drop()

    router_queryable = router_session.declare_queryable("other/**", answer_at_the_router)
    router_watch = router_session.liveliness().declare_subscriber(
        "**", lambda s: seen_tokens.append(str(s.key_expr)), history=True
    )

    server = zenoh_session(endpoint, secrets / "server.json5")
    server_queryable = server.declare_queryable(
        "mboa/studies/**", lambda q: (q.reply(q.key_expr, b"server"), q.drop())
    )
    server_token = server.liveliness().declare_token("mboa/servers/real")
    rogue = zenoh_session(endpoint, worker_config)
    rogue_queryable = rogue.declare_queryable(
        "mboa/studies/**", lambda q: (q.reply(q.key_expr, b"rogue"), q.drop())
    )
    rogue_tokens = [
        rogue.liveliness().declare_token(key)
        for key in ("mboa/workers/pole/rogue", "mboa/servers/rogue", "other/token")
    ]
    worker = zenoh_session(endpoint, worker_config)
    try:
        # What a worker needs gets through: the servers' tokens, its queries and their replies, its token.
        servers = []
        watch = worker.liveliness().declare_subscriber(
            "mboa/servers/*", lambda s: servers.append(str(s.key_expr)), history=True
        )
        assert eventually(lambda: "mboa/workers/pole/rogue" in seen_tokens)
        assert eventually(lambda: servers == ["mboa/servers/real"]), servers
        replies = [r.ok.payload.to_bytes() for r in worker.get("mboa/studies/pole", timeout=5) if r.ok]
        assert replies == [b"server"], "a worker user's queryable answered a query (impersonation)"
        # And nothing else does.
        assert list(worker.get("other/thing", timeout=2)) == [], "a query outside mboa/** was answered"
        for key in ("other/thing", "mboa/studies/pole/ask", "mboa/workers/pole/w1"):
            worker.put(key, b"x")
        worker.delete("other/thing")
        time.sleep(1.0)  # what the list let through has arrived long since (tokens, queries: milliseconds)
        assert seen_puts == [], f"a worker user's put got through: {seen_puts}"
        assert seen_queries == [], f"a worker user's query outside mboa/** got through: {seen_queries}"
        assert "mboa/servers/rogue" not in seen_tokens and "other/token" not in seen_tokens, seen_tokens
        assert servers == ["mboa/servers/real"], "a worker user declared a server token"
        watch.undeclare()
    finally:
        for token in rogue_tokens:
            token.undeclare()
        rogue_queryable.undeclare()
        server_token.undeclare()
        server_queryable.undeclare()
        router_queryable.undeclare()
        router_subscriber.undeclare()
        router_watch.undeclare()
        for session in (worker, rogue, server):
            session.close()


# -- TLS -----------------------------------------------------------------------------------------------------
def test_the_tls_endpoint_needs_the_routers_ca(router, secrets, tmp_path):
    _, endpoint = router
    worker = secrets / "worker.json5"
    with zenoh_session(endpoint, worker) as session:
        assert session.zid()
    with zenoh_session(endpoint.replace("localhost", "127.0.0.1"), worker):
        pass  # the certificate names 127.0.0.1 too
    other = make_secrets(tmp_path / "other")  # another CA, which did not sign the router's certificate
    untrusted = config_with(
        worker, tmp_path, "untrusted.json", transport__link__tls__root_ca_certificate=str(other / "ca.pem")
    )
    no_ca = config_with(worker, tmp_path, "no-ca.json", transport__link__tls={})
    for config in (untrusted, no_ca):
        with pytest.raises(zenoh.ZError):
            zenoh_session(endpoint, config).close()
    with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
        zenoh_session(endpoint.replace("tls/", "tcp/"), worker).close()


# -- tokens, roles and trial secrets on the server's queryables ----------------------------------------------
def test_queries_without_a_valid_token_are_refused_with_401(secured_server):
    endpoint = secured_server.zenoh_endpoint
    spec_payload = small_spec().model_dump_json().encode()
    with zenoh.open(session_config("client", connect=[endpoint])) as session:
        for attachment in (None, "Bearer wrong-token", "Basic b3BzOm9wcw==", "Bearer", b"\xff\xfe"):
            for key, payload in (
                ("mboa/studies", None),
                (study_key("pole", "create"), spec_payload),
                (study_key("pole", "ask"), None),
                (study_key("pole", "trials", 0, "tell"), encode_tell(1.0, None)),
                ("mboa/studies/*/ask", None),  # even a bad key: nothing is said without a token
            ):
                error = raw_query(session, key, payload, attachment)
                assert isinstance(error, dict), f"{key} with {attachment!r}: accepted"
                assert (error["status"], error["code"]) == (401, "unauthorized"), f"{key}: {error}"
        assert raw_query(session, "mboa/studies", attachment=bearer("ops")) == b"[]", (
            "a refused query changed"
        )
    with ZenohClient(endpoint) as anonymous, pytest.raises(ServiceError) as refused:
        anonymous.studies()
    assert refused.value.status == 401
    with ZenohClient(endpoint, token="nope") as wrong, pytest.raises(ServiceError) as refused:
        wrong.create_study(small_spec())
    assert refused.value.status == 401
    with Client(secured_server.url, token=TOKENS["ops"]) as http:
        assert http.studies() == []


def test_roles_and_study_patterns_limit_what_a_token_may_do_over_zenoh(secured_server, monkeypatch):
    endpoint = secured_server.zenoh_endpoint
    spec = small_spec()
    with ZenohClient(endpoint, token=TOKENS["ops"]) as admin:
        admin.create_study(small_spec(name="secret-lab"))
    monkeypatch.setenv("MBOA_TOKEN", TOKENS["robots"])  # the token from the environment
    robots = ZenohClient(endpoint)  # open throughout: its worker's liveliness token keeps the trial running
    study = robots.create_study(spec)
    assert [s.name for s in robots.studies()] == ["pole"], "the list shows only the token's studies"
    for forbidden in (
        lambda: robots.get_study("secret-lab"),
        lambda: robots.create_study(small_spec(name="secret-lab")),
        lambda: robots.create_study(small_spec(name="mine")),
    ):
        with pytest.raises(ServiceError) as refused:
            forbidden()
        assert (refused.value.status, refused.value.code) == (403, "forbidden")
    trial = study.ask(worker_id="w1")
    with ZenohClient(endpoint, token=TOKENS["dashboard"]) as dashboard:
        assert [s.name for s in dashboard.studies()] == ["pole"]
        readable = dashboard.get_study("pole")
        assert [t.id for t in readable.trials()] == [trial.id] and readable.trial(trial.id).secret is None
        for forbidden in (
            lambda: readable.ask(worker_id="w2"),
            lambda: readable.add_trial([0.0] * spec.n_params),
            lambda: readable.tell(trial, *episode(spec, trial.theta)),
            lambda: readable.heartbeat(trial),
            lambda: readable.fail(trial),
            lambda: dashboard.create_study(small_spec(name="pole-2")),
        ):
            with pytest.raises(ServiceError) as refused:
                forbidden()
            assert (refused.value.status, refused.value.code) == (403, "forbidden")
    with robots, ZenohClient(endpoint, token=TOKENS["ops"]) as admin:
        assert sorted(s.name for s in admin.studies()) == ["pole", "secret-lab"]
        [running] = admin.get_study("pole").trials()
        assert running.state == "running" and running.id == trial.id, "a refused request changed the study"


def test_a_forged_tell_heartbeat_or_fail_is_refused_with_403_and_changes_nothing(secured_server):
    endpoint = secured_server.zenoh_endpoint
    spec = small_spec()
    with ZenohClient(endpoint, token=TOKENS["robots"]) as owner:
        study = owner.create_study(spec)
        trial = study.ask(worker_id="honest")
        ret, trajectory = episode(spec, trial.theta)
        with ZenohClient(endpoint, token=TOKENS["other-robots"]) as forger:
            theirs = forger.get_study("pole")
            for forged in (
                lambda secret: theirs.tell(trial.id, 1e12, trajectory, secret=secret),
                lambda secret: theirs.heartbeat(trial.id, secret=secret),
                lambda secret: theirs.fail(trial.id, "stolen", secret=secret),
            ):
                for secret in (None, "forged", trial.secret[:-1]):
                    with pytest.raises(ServiceError) as refused:
                        forged(secret)
                    assert (refused.value.status, refused.value.code) == (403, "forbidden"), secret
        with zenoh.open(session_config("client", connect=[endpoint])) as session:
            key = study_key("pole", "trials", trial.id, "tell")
            binary = encode_tell(1e12, trajectory, "forged")
            error = raw_query(session, key, binary, bearer("other-robots"))
            assert (error["status"], error["code"]) == (403, "forbidden"), error
        [still] = study.trials()
        assert still.state == "running" and still.return_ is None, "a forged request changed the trial"
        assert trajectory_rows(secured_server.db_path, "pole") == 0
        told = study.tell(trial, ret, trajectory)
        assert told.state == "complete" and told.return_ == pytest.approx(ret)
        assert study.best().return_ == pytest.approx(ret), "the forged 1e12 must not be the best"


def test_an_ask_is_retried_with_its_request_id_and_the_running_trial_limit_is_429(server_factory, tmp_path):
    server = server_factory(
        zenoh_endpoint=free_zenoh_endpoint(),
        extra_args=("--token-file", str(write_token_file(tmp_path)), "--max-running-trials", "1"),
    )
    with ZenohClient(server.zenoh_endpoint, token=TOKENS["robots"]) as client:
        study = client.create_study(small_spec())
        first = study.ask(worker_id="w1", request_id="a" * 32)
        again = study.ask(worker_id="w1", request_id="a" * 32)
        assert (again.id, again.secret) == (first.id, first.secret), "the same request id is the same trial"
        with pytest.raises(ServiceError) as busy:
            study.ask(worker_id="w2")
        assert (busy.value.status, busy.value.code) == (429, "too_many_requests")
        assert isinstance(busy.value.retry_after, int) and busy.value.retry_after >= 1
        assert [t.id for t in study.trials()] == [first.id]
        study.tell(first, *episode(study.spec, first.theta))
        assert study.ask(worker_id="w2").id == first.id + 1


def test_an_ask_holds_no_thread_of_the_bridge_while_it_waits_and_closing_answers_it(tmp_path):
    """A bridge with one thread (a real Studies on a real SQLite file, in this process): an ask that waits
    for its study (its lock held here) leaves the thread free, so a read of another study is answered at
    once; closing the bridge waits for the ask, which is then answered."""
    from mboa.service.store import open_store
    from mboa.service.studies import Studies
    from mboa.service.zenoh_bridge import ZenohBridge, server_config

    endpoint = free_zenoh_endpoint()
    studies = Studies(open_store(f"sqlite:///{tmp_path / 'mboa.db'}"), prefetch=False)
    studies.create(small_spec(name="busy"))
    studies.create(small_spec(name="idle"))
    bridge = ZenohBridge(studies, zenoh.open(server_config([endpoint], [])), threads=1)
    closing = None
    try:
        with zenoh.open(session_config("client", connect=[endpoint])) as session:
            lock = studies.get("busy").lock
            lock.acquire()
            try:
                ask = session.get(study_key("busy", "ask"), payload=b'{"worker_id": "w1"}', timeout=30)
                time.sleep(0.3)  # the ask has arrived and waits for the lock
                started = time.monotonic()
                summary = json.loads(raw_query(session, study_key("idle")))
                waited = time.monotonic() - started
                assert summary["name"] == "idle" and waited < 2.0, f"the read waited {waited:.2f} s"
                closing = threading.Thread(target=bridge.close)
                closing.start()
                time.sleep(0.3)
                assert closing.is_alive(), "closing should wait for the ask being computed"
            finally:
                lock.release()
            closing.join(timeout=30)
            [reply] = list(ask)
            assert reply.ok is not None, reply.err.payload.to_bytes()
            trial = Trial.model_validate_json(reply.ok.payload.to_bytes())
            assert trial.state == "running" and trial.worker_id == "w1" and trial.secret
    finally:
        if closing is None:
            bridge.close()
        studies.close()


def test_an_ask_whose_reply_is_lost_is_sent_again_with_its_request_id_and_the_token(tmp_path):
    """A stand-in server (a real Zenoh router with a queryable and a server token) that keeps the first ask
    unanswered: the client sends the same ask (the same request id) again, and every query carries the
    token; a configuration file that is not one is refused at once, naming it."""
    from mboa.client.schema import AskRequest
    from mboa.client.wire import SERVERS, STUDIES

    endpoint = free_zenoh_endpoint()
    router = zenoh.open(session_config("router", listen=[endpoint]))
    received, withheld = [], []

    def answer(q: zenoh.Query) -> None:
        received.append((q.payload.to_bytes() if q.payload else None, q.attachment.to_string()))
        if len(received) == 1:
            withheld.append(q)  # never answered while referenced: its reply is lost
            return
        q.reply(q.key_expr, b"{}")
        q.drop()

    queryable = router.declare_queryable(f"{STUDIES}/**", answer)
    token = router.liveliness().declare_token(f"{SERVERS}/stand-in")
    try:
        with ZenohClient(endpoint, token="tok", timeout=1.0, retry_seconds=10) as client:
            body = AskRequest(worker_id="w1", request_id="r" * 32)
            assert client.transport.request("ask", "pole", body=body) == {}
        assert len(received) == 2, "the ask should be sent again once"
        assert received[0] == received[1] == (body.model_dump_json(by_alias=True).encode(), "Bearer tok")
    finally:
        for q in withheld:
            q.drop()
        token.undeclare()
        queryable.undeclare()
        router.close()
    bad = tmp_path / "bad.json5"
    bad.write_text("{ transport: { auth: { usrpwd: { user: 1 } } }")
    started = time.monotonic()
    with pytest.raises(zenoh.ZError) as refused:
        ZenohClient(endpoint, config_file=bad, retry_seconds=30)
    assert str(bad) in str(refused.value) and time.monotonic() - started < 5


def test_an_oversized_binary_tell_is_413_and_a_too_long_small_one_422_as_over_http(zenoh_server):
    """A tell whose size is over what the study's episodes can need is refused by its size (413, as an HTTP
    body with that Content-Length is), one of more steps than the study's episodes by its header (422)."""
    from mboa.client.schema import Trajectory
    from mboa.sims.cartpole import preset

    spec = preset(name="short", algorithm="boa", model=None, max_episode_steps=10)
    with ZenohClient(zenoh_server.zenoh_endpoint) as client:
        study = client.create_study(spec)
        trial = study.ask(worker_id="w")
        for steps, status in [(100_000, 413), (11, 422)]:
            long = Trajectory.from_arrays(
                np.zeros((steps + 1, 4)), np.zeros((steps, 1)), np.zeros(steps), False
            )
            with pytest.raises(ServiceError) as refused:
                study.tell(trial, 0.0, long)
            assert refused.value.status == status, str(refused.value)
        assert study.trial(trial).state == "running"
        short = Trajectory.from_arrays(np.zeros((11, 4)), np.zeros((10, 1)), np.zeros(10), False)
        assert study.tell(trial, 0.0, short).state == "complete"
    assert trajectory_rows(zenoh_server.db_path, "short") == 1
