"""Tests for service/auth.py (token files, roles, the constant-time comparison) and the CLI around it:
``mboa token new`` and the checks ``mboa serve`` makes before it opens anything (docs/security.md)."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import socket
import stat
import subprocess
import sys

import httpx
import pytest

from mboa.cli import _endpoint_host, allowed_hosts
from mboa.service import auth
from mboa.service.auth import (
    ANONYMOUS_ADMIN,
    Authenticator,
    Forbidden,
    Principal,
    Unauthorized,
    new_token,
    token_digest,
)
from tests.conftest import ROOT, free_port, small_spec

ADMIN_TOKEN = new_token()
WORKER_TOKEN = new_token()
READER_TOKEN = "a-plain-reader-token-kept-in-the-file"


def write(path, document) -> str:
    path.write_text(document if isinstance(document, str) else json.dumps(document))
    return str(path)


def good_document() -> dict:
    return {
        "tokens": [
            {"name": "ops", "role": "admin", "sha256": token_digest(ADMIN_TOKEN)},
            # An upper-case digest is the same digest.
            {
                "name": "robots",
                "role": "worker",
                "sha256": token_digest(WORKER_TOKEN).upper(),
                "studies": ["arm-*", "pole"],
            },
            {"name": "dashboard", "role": "read", "token": READER_TOKEN, "studies": ["pole"]},
        ]
    }


@pytest.fixture
def authenticator(tmp_path) -> Authenticator:
    return Authenticator.from_file(write(tmp_path / "tokens.json", good_document()))


# -- the token file ------------------------------------------------------------------------------------------
def test_token_file_gives_each_token_its_principal(authenticator):
    assert authenticator.enabled
    assert authenticator.authenticate(f"Bearer {ADMIN_TOKEN}") == Principal("ops", "admin", ("*",))
    assert authenticator.authenticate(f"Bearer {WORKER_TOKEN}") == Principal(
        "robots", "worker", ("arm-*", "pole")
    )
    # A plain token in the file is hashed on load and works like a digest; the scheme is case-insensitive.
    assert authenticator.authenticate(f"bearer {READER_TOKEN}") == Principal("dashboard", "read", ("pole",))


def test_digests_are_sha256_of_the_token():
    token = new_token()
    assert len(token) >= 43 and token != new_token()
    assert token_digest(token) == hashlib.sha256(token.encode()).hexdigest()


def entry(**fields) -> dict:
    return {"name": "w", "role": "worker", "sha256": "ab" * 32, **fields}


BAD_FILES = [
    ({"tokens": []}, "no tokens"),
    ({"tokens": [entry(), entry(sha256="cd" * 32)]}, "'w' is given twice"),
    ({"tokens": [entry(), entry(name="v")]}, "have the same token"),
    ({"tokens": [entry(role="root")]}, "role 'root' is not one of read, worker, admin"),
    ({"tokens": [entry(sha256="ab" * 31 + "a")]}, "64 hexadecimal digits"),
    ({"tokens": [entry(sha256="zz" * 32)]}, "64 hexadecimal digits"),
    ({"tokens": [entry(sha256=None)]}, "64 hexadecimal digits"),
    ({"tokens": [{"name": "w", "role": "worker"}]}, "exactly one of 'sha256'"),
    ({"tokens": [entry(token="also-a-plain-token")]}, "exactly one of 'sha256'"),
    ({"tokens": [{"name": "w", "role": "read", "token": "has a space"}]}, "printable ASCII"),
    ({"tokens": [{"name": "w", "role": "read", "token": ""}]}, "non-empty string"),
    ({"tokens": [entry(studys=["a"])]}, "unknown key(s) 'studys'"),
    ({"tokens": [entry(role="admin", studies=["a"])]}, "an admin token covers every study"),
    ({"tokens": [entry(studies=[])]}, "non-empty list of study name patterns"),
    ({"tokens": [entry(studies="arm-*")]}, "non-empty list of study name patterns"),
    ({"tokens": [entry(name="")]}, "'name' must be"),
    ({"tokens": ["w"]}, "must be an object"),
    ({"tokens": {"w": {}}}, "'tokens' must be a list"),
    ([entry()], 'one key, "tokens"'),
    ({"tokens": [entry()], "extra": 1}, 'one key, "tokens"'),
    ("{not json", "not JSON"),
]


@pytest.mark.parametrize(("document", "message"), BAD_FILES)
def test_bad_token_file_is_one_line_naming_the_file(tmp_path, document, message):
    path = write(tmp_path / "tokens.json", document)
    with pytest.raises(ValueError) as raised:
        Authenticator.from_file(path)
    text = str(raised.value)
    assert message in text
    assert path in text and "\n" not in text
    assert "also-a-plain-token" not in text  # a token is never echoed


def test_missing_token_file(tmp_path):
    with pytest.raises(ValueError, match="cannot read the token file .*No such file"):
        Authenticator.from_file(tmp_path / "absent.json")


# -- authentication ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "credentials",
    [
        None,
        "",
        "Bearer",
        "Bearer   ",
        f"Basic {ADMIN_TOKEN}",
        ADMIN_TOKEN,
        "Bearer wrong",
        f"Bearer {ADMIN_TOKEN}x",
    ],
)
def test_missing_malformed_or_unknown_credentials_are_unauthorized(authenticator, credentials):
    with pytest.raises(Unauthorized) as raised:
        authenticator.authenticate(credentials)
    assert ADMIN_TOKEN not in str(raised.value)
    assert raised.value.status == 401 and raised.value.code == "unauthorized"


def test_without_tokens_everyone_is_admin():
    open_ = Authenticator.open()
    assert not open_.enabled
    for credentials in (None, "Bearer anything", "junk"):
        assert open_.check(credentials, "admin") is ANONYMOUS_ADMIN
        assert open_.check(credentials, "run", "any-study") is ANONYMOUS_ADMIN


def test_every_digest_is_compared_with_compare_digest(authenticator, monkeypatch):
    """The presented token's SHA-256 is compared with hmac.compare_digest against every stored digest,
    whether the first, the last or no entry matches: no early exit, and never the raw token."""
    calls: list[tuple[bytes, bytes]] = []
    real = hmac.compare_digest

    def counting(a, b):
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(auth.hmac, "compare_digest", counting)
    stored = {bytes.fromhex(token_digest(t)) for t in (ADMIN_TOKEN, WORKER_TOKEN, READER_TOKEN)}
    for token in (ADMIN_TOKEN, READER_TOKEN, "not-a-token"):
        calls.clear()
        try:
            authenticator.authenticate(f"Bearer {token}")
        except Unauthorized:
            assert token == "not-a-token"
        presented = hashlib.sha256(token.encode()).digest()
        assert len(calls) == 3
        assert {a for a, _ in calls} == stored
        assert all(b == presented for _, b in calls)


# -- authorization: roles x actions x studies ----------------------------------------------------------------
# What each role may do, written out here rather than taken from the module.
MAY = {
    "read": {"read"},
    "worker": {"read", "create", "run"},
    "admin": {"read", "create", "run", "admin"},
}


@pytest.mark.parametrize("role", ["read", "worker", "admin"])
@pytest.mark.parametrize("action", ["read", "create", "run", "admin"])
@pytest.mark.parametrize(
    ("study", "in_patterns"),
    [("arm-3", True), ("pole", True), ("arm", False), ("poles", False), ("ARM-3", False), (None, True)],
)
def test_roles_actions_and_study_patterns(role, action, study, in_patterns):
    principal = Principal("p", role, ("*",) if role == "admin" else ("arm-*", "pole"))
    expected = action in MAY[role] and (in_patterns or role == "admin")
    assert principal.allows(action, study) is expected
    authenticator = Authenticator.open()
    if expected:
        authenticator.authorize(principal, action, study)
    else:
        with pytest.raises(Forbidden) as raised:
            authenticator.authorize(principal, action, study)
        assert raised.value.status == 403 and raised.value.code == "forbidden"
        assert "'p'" in str(raised.value)


def test_a_principal_has_a_known_role_and_some_studies():
    with pytest.raises(ValueError, match="role 'root'"):
        Principal("p", "root")
    for studies in ((), "arm-*"):
        with pytest.raises(ValueError, match="non-empty tuple"):
            Principal("p", "worker", studies)


def test_check_authenticates_then_authorizes(authenticator):
    assert authenticator.check(f"Bearer {WORKER_TOKEN}", "run", "arm-1").name == "robots"
    with pytest.raises(Forbidden, match="'robots' may not run study 'cartpole'"):
        authenticator.check(f"Bearer {WORKER_TOKEN}", "run", "cartpole")
    with pytest.raises(Forbidden, match=r"'dashboard' \(role read\) may not create"):
        authenticator.check(f"Bearer {READER_TOKEN}", "create", "pole")
    with pytest.raises(Forbidden):
        authenticator.check(f"Bearer {WORKER_TOKEN}", "admin")
    with pytest.raises(Unauthorized):  # authentication first: an unknown token is 401, not 403
        authenticator.check("Bearer nope", "admin")
    with pytest.raises(ValueError, match="unknown action"):
        authenticator.check(f"Bearer {ADMIN_TOKEN}", "delete")


# -- mboa token new ------------------------------------------------------------------------------------------
def mboa(*args: str, env: dict | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    environment = {k: v for k, v in os.environ.items() if k not in ("MBOA_TOKEN_FILE", "MBOA_TOKEN")}
    return subprocess.run(
        [sys.executable, "-m", "mboa", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**environment, **(env or {})},
    )


def test_token_new_round_trips_through_a_token_file(tmp_path):
    made = mboa("token", "new", "--name", "lab", "--role", "worker", "--study", "arm-*", "--study", "pole")
    assert made.returncode == 0, made.stderr
    token, line = made.stdout.splitlines()
    entry = json.loads(line)
    assert entry == {
        "name": "lab",
        "role": "worker",
        "sha256": token_digest(token),
        "studies": ["arm-*", "pole"],
    }
    assert token not in line and token not in made.stderr  # the token is printed once, on its own line
    path = write(tmp_path / "tokens.json", {"tokens": [entry]})
    principal = Authenticator.from_file(path).check(f"Bearer {token}", "run", "arm-2")
    assert principal == Principal("lab", "worker", ("arm-*", "pole"))


def test_token_new_add_to_creates_a_private_file_and_appends(tmp_path):
    path = tmp_path / "tokens.json"
    first = mboa("token", "new", "--name", "ops", "--role", "admin", "--add-to", str(path))
    second = mboa("token", "new", "--name", "viewer", "--role", "read", "--add-to", str(path))
    assert first.returncode == 0 and second.returncode == 0, first.stderr + second.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    tokens = Authenticator.from_file(path)
    assert tokens.authenticate(f"Bearer {first.stdout.splitlines()[0]}").role == "admin"
    assert tokens.authenticate(f"Bearer {second.stdout.splitlines()[0]}").name == "viewer"
    for made in (first, second):
        assert made.stdout.splitlines()[0] not in path.read_text()  # digests only

    before = path.read_text()
    again = mboa("token", "new", "--name", "ops", "--role", "worker", "--add-to", str(path))
    assert again.returncode == 2 and again.stdout == ""  # no token handed out for an entry not added
    assert "'ops' is given twice" in again.stderr and len(again.stderr.splitlines()) == 1
    assert path.read_text() == before
    assert sorted(os.listdir(tmp_path)) == ["tokens.json"]  # no temporary file left behind


def test_token_new_refuses_study_patterns_for_admin():
    made = mboa("token", "new", "--name", "ops", "--role", "admin", "--study", "arm-*")
    assert made.returncode == 2 and made.stdout == ""
    assert "an admin token covers every study" in made.stderr


# -- mboa serve: refused before it opens the store or binds --------------------------------------------------
def refused_serve(tmp_path, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``mboa serve`` with ``args`` while this test holds its HTTP port: it must exit 2 with one line,
    without creating its SQLite file (so it returned before opening the store, let alone binding)."""
    db = tmp_path / "studies.db"
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        result = mboa(
            "serve", "--storage", f"sqlite:///{db}", *[a.replace("PORT", str(port)) for a in args], env=env
        )
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not db.exists()
    return result


@pytest.mark.parametrize("address", ["0.0.0.0", "[::]", "192.0.2.7", "example.org"])
def test_serve_refuses_a_non_loopback_http_bind_without_tokens(tmp_path, address):
    result = refused_serve(tmp_path, "--http", f"{address}:PORT", "--no-zenoh")
    assert f"refusing to serve HTTP on {address} without authentication" in result.stderr
    assert "--token-file" in result.stderr and "--insecure-no-auth" in result.stderr


def test_serve_refuses_a_non_loopback_zenoh_listen_without_tokens(tmp_path):
    endpoint = f"tcp/0.0.0.0:{free_port()}"
    result = refused_serve(tmp_path, "--http", "127.0.0.1:PORT", "--zenoh-listen", endpoint)
    assert f"refusing to serve Zenoh on {endpoint} without authentication" in result.stderr


def test_serve_refuses_to_join_a_remote_zenoh_router_without_tokens(tmp_path):
    """A router elsewhere passes on the queries of whoever reaches it."""
    endpoint = "tcp/192.0.2.7:7447"
    result = refused_serve(tmp_path, "--http", "127.0.0.1:PORT", "--zenoh-connect", endpoint)
    assert f"refusing to serve Zenoh via {endpoint} without authentication" in result.stderr


@pytest.mark.parametrize("via", ["option", "environment"])
def test_serve_refuses_a_bad_token_file(tmp_path, via):
    path = write(tmp_path / "tokens.json", {"tokens": [entry(role="root")]})
    options = ["--token-file", path] if via == "option" else []
    env = {"MBOA_TOKEN_FILE": path} if via == "environment" else None
    result = refused_serve(tmp_path, "--http", "0.0.0.0:PORT", "--no-zenoh", *options, env=env)
    assert result.stderr.startswith(f"mboa serve: token file {path!r}: token 1 ('w'): role 'root'")


def test_serve_refuses_a_missing_token_file(tmp_path):
    result = refused_serve(
        tmp_path, "--http", "127.0.0.1:PORT", "--no-zenoh", "--token-file", str(tmp_path / "no")
    )
    assert "cannot read the token file" in result.stderr


# -- the Host header values and endpoints mboa serve derives ------------------------------------------------
def test_allowed_hosts_of_a_loopback_bind():
    assert allowed_hosts("127.0.0.1", 8080, []) == ["127.0.0.1:8080", "localhost:8080", "[::1]:8080"]
    assert allowed_hosts("::1", 81, []) == ["[::1]:81", "localhost:81", "127.0.0.1:81"]
    assert allowed_hosts("localhost", 80, []) == ["localhost", "127.0.0.1", "[::1]"]


def test_allowed_hosts_of_other_binds_and_extra_names():
    assert allowed_hosts("192.0.2.7", 8080, ["Server", "proxy.example:443", "[2001:db8::1]"]) == [
        "192.0.2.7:8080",
        "server",
        "server:8080",
        "proxy.example:443",
        "[2001:db8::1]",
        "[2001:db8::1]:8080",
    ]
    assert "*" in allowed_hosts("127.0.0.1", 8080, ["*"])  # the HTTP Host check then accepts any
    wildcard = allowed_hosts("0.0.0.0", 8080, [])
    assert "0.0.0.0:8080" not in wildcard
    assert {"localhost:8080", "127.0.0.1:8080", f"{socket.gethostname().lower()}:8080"} <= set(wildcard)


def test_zenoh_endpoint_hosts():
    assert _endpoint_host("tcp/127.0.0.1:7447") == "127.0.0.1"
    assert _endpoint_host("tls/[::1]:7447#iface=lo") == "[::1]"
    assert _endpoint_host("quic/router.example:7447?x=1") == "router.example"


def test_a_readable_file_of_plain_tokens_is_warned_about(tmp_path, caplog):
    plain = tmp_path / "plain.json"
    write(plain, {"tokens": [{"name": "r", "role": "read", "token": READER_TOKEN}]})
    digests = tmp_path / "digests.json"
    write(digests, {"tokens": [entry()]})
    for path in (plain, digests):
        path.chmod(0o644)
    with caplog.at_level("WARNING", logger="mboa.service.auth"):
        Authenticator.from_file(digests)
        assert caplog.records == []
        Authenticator.from_file(plain)
    assert len(caplog.records) == 1 and "chmod 600" in caplog.records[0].getMessage()
    assert READER_TOKEN not in caplog.text
    plain.chmod(0o600)
    caplog.clear()
    Authenticator.from_file(plain)
    assert caplog.records == []


# -- mboa serve: what it starts with -----------------------------------------------------------------------
def test_insecure_no_auth_gets_past_the_refusal(tmp_path):
    """192.0.2.7 (TEST-NET-1) is on no interface here: the server opens its store, then cannot bind."""
    db = tmp_path / "studies.db"
    port = str(free_port())
    result = mboa(
        "serve",
        "--storage",
        f"sqlite:///{db}",
        "--http",
        f"192.0.2.7:{port}",
        "--no-zenoh",
        "--insecure-no-auth",
    )
    assert "WARNING: serving HTTP on 192.0.2.7 without authentication" in result.stderr
    assert "refusing" not in result.stderr
    # uvicorn's bind error (exit 3, a startup failure), after the store was opened.
    assert result.returncode == 3 and "cannot assign requested address" in result.stderr.lower()
    assert db.exists()


def test_a_wildcard_bind_with_tokens_and_limits(tmp_path, server_factory):
    """--http 0.0.0.0 with a token file: loopback Host values accepted, others not; the token required;
    --max-studies reaches the studies."""
    token = new_token()
    path = write(
        tmp_path / "tokens.json", {"tokens": [{"name": "w", "role": "worker", "sha256": token_digest(token)}]}
    )
    server = server_factory(
        db_name="studies.db", http_host="0.0.0.0", extra_args=("--token-file", path, "--max-studies", "1")
    )
    port = server.url.rsplit(":", 1)[1]
    try:
        auth_header = {"authorization": f"Bearer {token}"}
        assert httpx.get(f"{server.url}/v1/studies").status_code == 401
        for host in (f"127.0.0.1:{port}", f"localhost:{port}"):
            assert httpx.get(f"{server.url}/v1/studies", headers={**auth_header, "host": host}).json() == []
        refused = httpx.get(
            f"{server.url}/v1/studies", headers={**auth_header, "host": f"evil.example:{port}"}
        )
        assert refused.status_code == 400 and refused.json()["code"] == "bad_host"
        first = httpx.post(
            f"{server.url}/v1/studies", json=small_spec("a").model_dump(mode="json"), headers=auth_header
        )
        assert first.status_code in (200, 201), first.text
        second = httpx.post(
            f"{server.url}/v1/studies", json=small_spec("b").model_dump(mode="json"), headers=auth_header
        )
        assert second.status_code == 422 and "holds 1 studies" in second.json()["detail"], second.text
    finally:
        server.stop()
    assert "accepting the Host headers" in server.log_path.read_text()
