"""HTTP as a hostile client sees it: a real ``mboa serve`` process (with a token file where the test needs
one) on a loopback port and a real SQLite file. Forged tells, cross-site bodiless POSTs, wrong Host headers,
missing and wrong tokens and roles are each refused and change nothing; /docs loads nothing from elsewhere."""

from __future__ import annotations

import json
import re
import secrets
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urljoin, urlsplit

import httpx
import numpy as np
import pytest

from mboa.client.wire import encode_tell
from tests.conftest import (
    episode,
    small_spec,
    trajectory_rows,
)

JSON = {"content-type": "application/json"}


@dataclass
class Tokens:
    path: Path
    admin: str
    worker: str  # a worker of the studies named pole*
    reader: str


@pytest.fixture
def tokens(tmp_path) -> Tokens:
    """A token file with an admin, a worker limited to the studies pole*, and a reader."""
    made = Tokens(tmp_path / "tokens.json", *(secrets.token_urlsafe(32) for _ in range(3)))
    made.path.write_text(
        json.dumps(
            {
                "tokens": [
                    {"name": "ops", "role": "admin", "token": made.admin},
                    {"name": "robots", "role": "worker", "token": made.worker, "studies": ["pole*"]},
                    {"name": "dashboard", "role": "read", "token": made.reader},
                ]
            }
        )
    )
    made.path.chmod(0o600)
    return made


def bearer(token: str) -> dict[str, str]:
    return {"authorization": f"Bearer {token}"}


def create(url: str, spec, headers: dict | None = None) -> httpx.Response:
    return httpx.post(f"{url}/v1/studies", json=spec.model_dump(mode="json"), headers=headers)


def ask(url: str, study: str, headers: dict | None = None, **body) -> dict:
    reply = httpx.post(f"{url}/v1/studies/{study}/ask", json=body, headers=headers, timeout=60)
    assert reply.status_code == 200, reply.text
    return reply.json()


def trials(url: str, study: str, headers: dict | None = None) -> list[dict]:
    reply = httpx.get(f"{url}/v1/studies/{study}/trials", headers=headers)
    assert reply.status_code == 200, reply.text
    return reply.json()


def tell_body(ret: float, trajectory, secret: str | None) -> dict:
    return {"return": ret, "trajectory": trajectory.model_dump(mode="json"), "secret": secret}


# -- trial secrets ----------------------------------------------------------------------------------------
def test_a_forged_tell_heartbeat_or_fail_is_403_and_the_real_workers_tell_is_then_accepted(server):
    """Without a token file too: only the reply to the ask holds the trial's secret, and a tell, heartbeat or
    fail without it (JSON or binary) is refused and changes nothing."""
    spec = small_spec()
    assert create(server.url, spec).status_code == 201
    trial = ask(server.url, "pole", worker_id="honest")
    assert isinstance(trial["secret"], str) and len(trial["secret"]) >= 32
    listed = trials(server.url, "pole")
    assert [t["secret"] for t in listed] == [None], "a read reply must never hold a trial's secret"
    assert httpx.get(f"{server.url}/v1/studies/pole/trials/{trial['id']}").json()["secret"] is None
    ret, trajectory = episode(spec, trial["theta"])
    base = f"{server.url}/v1/studies/pole/trials/{trial['id']}"
    forged = [
        ("tell", tell_body(1e12, trajectory, None)),
        ("tell", tell_body(1e12, trajectory, "not-the-secret")),
        ("tell", tell_body(1e12, trajectory, trial["secret"][:-1] + "x")),
        ("heartbeat", {}),
        ("heartbeat", {"secret": "not-the-secret"}),
        ("fail", {"reason": "sabotage"}),
        ("fail", {"reason": "sabotage", "secret": "not-the-secret"}),
    ]
    for operation, body in forged:
        reply = httpx.post(f"{base}/{operation}", json=body)
        assert reply.status_code == 403, f"forged {operation} {body.get('secret')!r}: {reply.status_code}"
        assert reply.json()["code"] == "forbidden"
        assert trial["secret"] not in reply.text
    binary = encode_tell(1e12, trajectory, "not-the-secret")
    reply = httpx.post(f"{base}/tell", content=binary, headers={"content-type": "application/octet-stream"})
    assert reply.status_code == 403 and reply.json()["code"] == "forbidden", reply.text
    (after,) = trials(server.url, "pole")
    assert after["state"] == "running" and after["return"] is None
    assert after["lease_deadline"] == listed[0]["lease_deadline"], "a forged heartbeat moved the lease"
    assert httpx.get(f"{server.url}/v1/studies/pole/best").status_code == 404, "the forged return is best"
    assert trajectory_rows(server.db_path, "pole") == 0
    reply = httpx.post(f"{base}/tell", json=tell_body(ret, trajectory, trial["secret"]))
    assert reply.status_code == 200, reply.text
    assert reply.json()["state"] == "complete" and reply.json()["return"] == pytest.approx(ret)
    assert reply.json()["secret"] is None, "a tell's reply must not repeat the secret"
    best = httpx.get(f"{server.url}/v1/studies/pole/best").json()
    assert best["id"] == trial["id"] and best["return"] == pytest.approx(ret)


def test_the_binary_tell_with_the_secret_is_accepted(server):
    spec = small_spec()
    create(server.url, spec)
    trial = ask(server.url, "pole")
    ret, trajectory = episode(spec, trial["theta"])
    reply = httpx.post(
        f"{server.url}/v1/studies/pole/trials/{trial['id']}/tell",
        content=encode_tell(ret, trajectory, trial["secret"]),
        headers={"content-type": "application/octet-stream"},
    )
    assert reply.status_code == 200, reply.text
    assert reply.json()["length"] == len(trajectory.rewards) and reply.json()["return"] == pytest.approx(ret)
    stored = httpx.get(f"{server.url}/v1/studies/pole/trials/{trial['id']}/trajectory").json()
    assert np.array_equal(np.asarray(stored["states"]), trajectory.arrays()[0])


# -- cross-site requests ------------------------------------------------------------------------------------
CROSS_SITE = {
    "no content type, no body": ({}, b""),
    "text/plain": ({"content-type": "text/plain"}, None),
    "a form": ({"content-type": "application/x-www-form-urlencoded"}, b"reason=x"),
    "multipart": ({"content-type": "multipart/form-data; boundary=b"}, b"--b--\r\n"),
}


def test_cross_site_posts_without_a_json_content_type_are_415_and_change_nothing(server):
    """The POSTs a web page of another site can send without a CORS preflight (no body, text/plain, a form)
    are refused, even when they carry a valid JSON body with the trial's secret."""
    spec = small_spec(max_trials=5)
    create(server.url, spec)
    trial = ask(server.url, "pole", worker_id="honest")
    before = trials(server.url, "pole")
    ret, trajectory = episode(spec, trial["theta"])
    targets = {
        "ask": ("/v1/studies/pole/ask", {}),
        "heartbeat": (f"/v1/studies/pole/trials/{trial['id']}/heartbeat", {"secret": trial["secret"]}),
        "fail": (f"/v1/studies/pole/trials/{trial['id']}/fail", {"secret": trial["secret"]}),
        "tell": (f"/v1/studies/pole/trials/{trial['id']}/tell", tell_body(ret, trajectory, trial["secret"])),
        "add": ("/v1/studies/pole/trials", {"theta": [0.1, 0.2, 0.3, 0.4]}),
        "create": ("/v1/studies", small_spec("other").model_dump(mode="json")),
    }
    for operation, (path, valid_body) in targets.items():
        for kind, (headers, body) in CROSS_SITE.items():
            content = json.dumps(valid_body).encode() if body is None else body
            reply = httpx.post(f"{server.url}{path}", content=content, headers=headers)
            assert reply.status_code == 415, f"{operation} as {kind}: {reply.status_code} {reply.text[:200]}"
            assert reply.json()["code"] == "unsupported_media_type"
    preflight = httpx.options(
        f"{server.url}/v1/studies/pole/ask",
        headers={
            "origin": "http://evil.example",
            "access-control-request-method": "POST",
            "access-control-request-headers": "content-type",
        },
    )
    assert preflight.status_code >= 400 and "access-control-allow-origin" not in preflight.headers, (
        "a CORS preflight must not be granted: it would let a page of another site send JSON"
    )
    assert trials(server.url, "pole") == before, "a refused POST changed the trials"
    assert [s["name"] for s in httpx.get(f"{server.url}/v1/studies").json()] == ["pole"]
    assert trajectory_rows(server.db_path, "pole") == 0
    heartbeat = f"{server.url}{targets['heartbeat'][0]}"
    assert httpx.post(heartbeat, json={"secret": trial["secret"]}).status_code == 200, "the JSON heartbeat"


def test_ask_heartbeat_and_fail_take_a_json_body_and_refuse_none(server):
    create(server.url, small_spec())
    reply = httpx.post(f"{server.url}/v1/studies/pole/ask", headers=JSON)
    assert reply.status_code == 400 and reply.json()["code"] == "bad_request", "an ask needs a body ({})"
    trial = ask(server.url, "pole")
    for operation in ("heartbeat", "fail"):
        reply = httpx.post(f"{server.url}/v1/studies/pole/trials/{trial['id']}/{operation}", headers=JSON)
        assert (reply.status_code, reply.json()["code"]) == (400, "bad_request"), (
            f"{operation} without a body"
        )
    reply = httpx.post(
        f"{server.url}/v1/studies/pole/trials/{trial['id']}/fail", json={"secret": trial["secret"]}
    )
    assert reply.status_code == 200 and reply.json()["state"] == "abandoned"


# -- the Host header ------------------------------------------------------------------------------------------
def test_a_request_with_a_host_header_the_server_does_not_answer_to_is_400(server):
    """DNS rebinding: a name of another site made to resolve to 127.0.0.1 reaches the server with that name
    in its Host header, and is refused (/healthz excepted: probes address servers by IP)."""
    create(server.url, small_spec())
    port = urlsplit(server.url).port
    for host in ("evil.example", f"evil.example:{port}", "127.0.0.1.evil.example", f"127.0.0.2:{port}"):
        for method, path in [
            ("GET", "/v1/studies"),
            ("GET", "/v1/studies/pole/trials"),
            ("POST", "/v1/studies/pole/ask"),
            ("GET", "/docs"),
            ("GET", "/openapi.json"),
        ]:
            reply = httpx.request(
                method, f"{server.url}{path}", headers={"host": host, **JSON}, content=b"{}"
            )
            assert reply.status_code == 400, f"{method} {path} with Host {host}: {reply.status_code}"
            assert reply.json()["code"] == "bad_host" and host not in reply.text
    assert trials(server.url, "pole") == [], "a refused ask made a trial"
    assert httpx.get(f"{server.url}/healthz", headers={"host": "evil.example"}).status_code == 200
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"LOCALHOST:{port}"):
        assert httpx.get(f"{server.url}/v1/studies", headers={"host": host}).status_code == 200, host


def test_allow_host_adds_a_name(serve):
    server = serve("--allow-host", "mboa.lab.example")
    port = urlsplit(server.url).port
    for host in ("mboa.lab.example", f"mboa.lab.example:{port}"):
        assert httpx.get(f"{server.url}/v1/studies", headers={"host": host}).status_code == 200, host
    assert httpx.get(f"{server.url}/v1/studies", headers={"host": "other.example"}).status_code == 400


# -- tokens and roles -----------------------------------------------------------------------------------------
def test_without_a_token_or_with_a_wrong_one_every_route_but_healthz_is_401(serve, tokens):
    server = serve("--token-file", str(tokens.path))
    assert create(server.url, small_spec(), bearer(tokens.admin)).status_code == 201
    trial = ask(server.url, "pole", bearer(tokens.admin))
    routes = [
        ("GET", "/v1/studies", None),
        ("POST", "/v1/studies", small_spec("pole-b").model_dump(mode="json")),
        ("GET", "/v1/studies/pole", None),
        ("POST", "/v1/studies/pole/ask", {}),
        ("POST", "/v1/studies/pole/trials", {"theta": [0.1, 0.2, 0.3, 0.4]}),
        ("GET", "/v1/studies/pole/trials", None),
        ("GET", f"/v1/studies/pole/trials/{trial['id']}", None),
        ("POST", f"/v1/studies/pole/trials/{trial['id']}/tell", {"return": 1.0, "secret": trial["secret"]}),
        ("POST", f"/v1/studies/pole/trials/{trial['id']}/heartbeat", {"secret": trial["secret"]}),
        ("POST", f"/v1/studies/pole/trials/{trial['id']}/fail", {"secret": trial["secret"]}),
        ("GET", f"/v1/studies/pole/trials/{trial['id']}/trajectory", None),
        ("GET", "/v1/studies/pole/best", None),
        ("GET", "/v1/studies/nope", None),  # 401 before 404: no token learns which studies exist
    ]
    credentials = {
        "no header": {},
        "an unknown token": bearer(secrets.token_urlsafe(32)),
        "an admin token one character off": bearer(
            tokens.admin[:-1] + ("A" if tokens.admin[-1] != "A" else "B")
        ),
        "an empty bearer": {"authorization": "Bearer"},
        "basic credentials": {"authorization": "Basic b3BzOnNlY3JldA=="},
        "the token without the scheme": {"authorization": tokens.admin},
    }
    for method, path, body in routes:
        for what, headers in credentials.items():
            reply = httpx.request(method, f"{server.url}{path}", json=body, headers=headers)
            assert reply.status_code == 401, f"{method} {path} with {what}: {reply.status_code} {reply.text}"
            assert reply.json()["code"] == "unauthorized"
            assert reply.headers["www-authenticate"] == "Bearer"
            assert tokens.admin not in reply.text
    assert httpx.get(f"{server.url}/healthz").status_code == 200
    (after,) = trials(server.url, "pole", bearer(tokens.admin))
    assert after["state"] == "running" and after["lease_deadline"] == trial["lease_deadline"]
    names = [s["name"] for s in httpx.get(f"{server.url}/v1/studies", headers=bearer(tokens.admin)).json()]
    assert names == ["pole"]


def test_a_read_token_reads_but_cannot_create_ask_tell_heartbeat_or_fail(serve, tokens):
    server = serve("--token-file", str(tokens.path))
    spec = small_spec()
    create(server.url, spec, bearer(tokens.admin))
    trial = ask(server.url, "pole", bearer(tokens.admin))
    read = bearer(tokens.reader)
    assert [t["id"] for t in trials(server.url, "pole", read)] == [trial["id"]]
    assert httpx.get(f"{server.url}/v1/studies/pole", headers=read).status_code == 200
    assert [s["name"] for s in httpx.get(f"{server.url}/v1/studies", headers=read).json()] == ["pole"]
    ret, trajectory = episode(spec, trial["theta"])
    base = f"{server.url}/v1/studies/pole"
    for path, body in [
        ("/ask", {}),
        ("/trials", {"theta": [0.1, 0.2, 0.3, 0.4]}),
        (f"/trials/{trial['id']}/tell", tell_body(ret, trajectory, trial["secret"])),
        (f"/trials/{trial['id']}/heartbeat", {"secret": trial["secret"]}),
        (f"/trials/{trial['id']}/fail", {"secret": trial["secret"]}),
    ]:
        reply = httpx.post(f"{base}{path}", json=body, headers=read)
        assert reply.status_code == 403, f"a read token on {path}: {reply.status_code} {reply.text}"
        assert reply.json()["code"] == "forbidden"
    reply = create(server.url, small_spec("pole-b"), read)
    assert reply.status_code == 403 and reply.json()["code"] == "forbidden"
    (after,) = trials(server.url, "pole", read)
    assert after["state"] == "running" and after["lease_deadline"] == trial["lease_deadline"]
    assert [s["name"] for s in httpx.get(f"{server.url}/v1/studies", headers=read).json()] == ["pole"]


def test_a_worker_token_is_limited_to_its_studies(serve, tokens):
    """The worker token may touch the studies named pole* only: it may not create, see, read or run another."""
    server = serve("--token-file", str(tokens.path))
    work, admin = bearer(tokens.worker), bearer(tokens.admin)
    spec = small_spec("pole-a")
    assert create(server.url, spec, work).status_code == 201
    reply = create(server.url, small_spec("other"), work)
    assert reply.status_code == 403 and reply.json()["code"] == "forbidden", reply.text
    assert create(server.url, small_spec("other"), admin).status_code == 201
    names = [s["name"] for s in httpx.get(f"{server.url}/v1/studies", headers=work).json()]
    assert names == ["pole-a"], "the list shows a study the token may not read"
    names = [s["name"] for s in httpx.get(f"{server.url}/v1/studies", headers=admin).json()]
    assert names == ["pole-a", "other"]
    theirs = ask(server.url, "other", admin)
    for method, path, body in [
        ("GET", "/v1/studies/other", None),
        ("GET", "/v1/studies/other/trials", None),
        ("GET", "/v1/studies/other/best", None),
        ("POST", "/v1/studies/other/ask", {}),
        ("POST", f"/v1/studies/other/trials/{theirs['id']}/heartbeat", {"secret": theirs["secret"]}),
        ("POST", f"/v1/studies/other/trials/{theirs['id']}/fail", {"secret": theirs["secret"]}),
    ]:
        reply = httpx.request(method, f"{server.url}{path}", json=body, headers=work)
        assert reply.status_code == 403, f"{method} {path}: {reply.status_code} {reply.text}"
    assert [t["state"] for t in trials(server.url, "other", admin)] == ["running"]
    mine = ask(server.url, "pole-a", work, worker_id="robot")
    ret, trajectory = episode(spec, mine["theta"])
    reply = httpx.post(
        f"{server.url}/v1/studies/pole-a/trials/{mine['id']}/tell",
        json=tell_body(ret, trajectory, mine["secret"]),
        headers=work,
    )
    assert reply.status_code == 200 and reply.json()["state"] == "complete", reply.text


def test_openapi_declares_the_bearer_scheme_on_every_route_but_healthz(server):
    schema = httpx.get(f"{server.url}/openapi.json").json()
    schemes = schema["components"]["securitySchemes"]
    assert [s["scheme"] for s in schemes.values() if s["type"] == "http"] == ["bearer"]
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            if path == "/healthz":
                assert not operation.get("security"), "/healthz needs no token"
            else:
                assert operation.get("security"), f"{method.upper()} {path} declares no bearer token"
    tell = schema["paths"]["/v1/studies/{name}/trials/{trial_id}/tell"]["post"]
    assert set(tell["requestBody"]["content"]) == {"application/json", "application/octet-stream"}
    assert "secret" in schema["components"]["schemas"]["TellRequest"]["properties"]
    for status in ("401", "403", "415"):
        assert status in tell["responses"], f"the tell does not document {status}"


# -- /docs ----------------------------------------------------------------------------------------------------
class _References(HTMLParser):
    """Every URL a page refers to: src and href attributes, and url: '...' in its scripts."""

    def __init__(self):
        super().__init__()
        self.urls: list[str] = []
        self.scripts: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.urls += [value for name, value in attrs if name in ("src", "href") and value]

    def handle_data(self, data):
        self.scripts.append(data)


def test_docs_load_every_asset_from_this_server_and_render_openapi_3_1(server):
    page = httpx.get(f"{server.url}/docs")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    parser = _References()
    parser.feed(page.text)
    scripts = "\n".join(parser.scripts)
    urls = parser.urls + re.findall(r"""url:\s*['"]([^'"]+)['"]""", scripts)
    assert len(urls) >= 4, f"expected the script, the stylesheet, the icon and the schema: {urls}"
    assert not re.search(r"(?i)\b(https?:)?//", page.text), "the page names another origin"
    origin = urlsplit(server.url)
    loaded = {}
    for url in urls:
        absolute = urlsplit(urljoin(f"{server.url}/docs", url))
        assert (absolute.scheme, absolute.netloc) == (origin.scheme, origin.netloc), f"{url} is elsewhere"
        reply = httpx.get(absolute.geturl())
        assert reply.status_code == 200 and reply.content, f"{url}: {reply.status_code}"
        loaded[absolute.path] = reply
    kinds = {path.rsplit(".", 1)[-1]: reply.headers["content-type"] for path, reply in loaded.items()}
    assert "javascript" in kinds["js"] and kinds["css"].startswith("text/css"), kinds
    schema = loaded["/openapi.json"].json()
    bundle = next(reply.text for path, reply in loaded.items() if path.endswith(".js"))
    version = re.search(r'PACKAGE_VERSION:"(\d+)\.(\d+)\.(\d+)"', bundle)
    assert version, "the Swagger UI bundle does not say its version"
    if schema["openapi"].startswith("3.1"):  # Swagger UI renders OpenAPI 3.1 from version 5 on
        assert int(version.group(1)) >= 5, f"Swagger UI {version.group(0)} cannot render OpenAPI 3.1"
    assert httpx.get(f"{server.url}/redoc").status_code == 404, "redoc would load its script from a CDN"
