"""The dashboard (service/dashboard.py) in a real browser: Debian's Chromium, headless, driven by Playwright
(never Playwright's own browser download), against real ``mboa serve`` processes and a real ``mboa worker``.

The page exposes what it drew: ``<body data-state>`` (loading, live, token, error) and ``data-trials``, each
chart's ``data-points``, the trials table's ``data-rows`` and ``data-total``.
"""

from __future__ import annotations

import fnmatch
import json
import os
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import httpx
import numpy as np
import pytest
from playwright.sync_api import Page, sync_playwright

from mboa.client.schema import StudySpec
from mboa.service.dashboard import CONTENT_SECURITY_POLICY, MAX_ALSO_IDS, STATIC
from mboa.service.store import open_store
from mboa.service.store.base import StoredStudy, StoredTrajectory, StudyRecords, TrialRecord
from mboa.sims.cartpole import preset
from tests.conftest import ROOT, small_spec

CHROMIUM = os.environ.get("MBOA_TEST_CHROMIUM", "/usr/bin/chromium")
WAIT_MS = 20_000


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.fail(f"no Chromium at {CHROMIUM}: apt-get install chromium (.ci/run does)")
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=CHROMIUM, headless=True)
        yield launched
        launched.close()


@pytest.fixture
def page(browser):
    """A fresh tab (its own sessionStorage) that records console errors and uncaught exceptions."""
    context = browser.new_context(viewport={"width": 1280, "height": 1000})
    tab = context.new_page()
    tab.problems = []
    tab.on("pageerror", lambda error: tab.problems.append(f"uncaught: {error}"))
    tab.on(
        "console",
        lambda message: (
            message.type == "error"
            and "favicon" not in (message.location or {}).get("url", "")
            and "status of 401" not in message.text  # the fetch that shows the token form
            and tab.problems.append(message.text)
        ),
    )
    yield tab
    context.close()


def create(url: str, spec: StudySpec, token: str | None = None) -> None:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    reply = httpx.post(f"{url}/v1/studies", json=spec.model_dump(mode="json", by_alias=True), headers=headers)
    assert reply.status_code == 201, reply.text


def points(tab: Page, chart: str) -> int:
    return int(tab.get_attribute(f"#chart-{chart}", "data-points"))


def wait_for_points(tab: Page, chart: str, at_least: int, timeout: float = WAIT_MS) -> None:
    tab.wait_for_function(
        "([id, n]) => Number(document.getElementById(id).dataset.points) >= n",
        arg=[f"chart-{chart}", at_least],
        timeout=timeout,
    )


def drawn_pixels(tab: Page, chart: str) -> int:
    """How many pixels of the chart's canvas are not blank."""
    return tab.evaluate(
        """(id) => {
            const canvas = document.getElementById(id);
            const data = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
            let n = 0;
            for (let i = 3; i < data.length; i += 4) if (data[i] !== 0) n++;
            return n;
        }""",
        f"chart-{chart}",
    )


def test_the_study_page_gains_points_while_a_worker_runs(server, page):
    spec = small_spec("live-pole").model_copy(
        update={"description": '<img src=x onerror="document.body.dataset.pwned=1"><b>cart</b> & pole'}
    )
    create(server.url, spec)
    episodes = 24
    worker = subprocess.Popen(
        [sys.executable, "-m", "mboa", "worker", "--task", "cartpole", "--study", "live-pole", "--http"]
        + [server.url, "--episodes", str(episodes), "--worker-id", "dash-worker.1", "--quiet", "--seed", "3"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        reply = page.goto(f"{server.url}/dashboard/live-pole")
        assert reply.headers["content-security-policy"] == CONTENT_SECURITY_POLICY
        wait_for_points(page, "return", 1)
        first = points(page, "return")
        assert first < episodes, "the worker finished before the page loaded: nothing left to see grow"
        wait_for_points(page, "return", first + 1)  # the curve grows while the worker runs
        assert worker.wait(timeout=60) == 0, worker.stderr.read()
    finally:
        if worker.poll() is None:
            worker.kill()
            worker.wait()
    wait_for_points(page, "return", episodes)
    page.wait_for_function(
        "(n) => document.getElementById('trials').dataset.rows === String(n)", arg=episodes, timeout=WAIT_MS
    )
    assert points(page, "return") == episodes
    assert page.get_attribute("body", "data-state") == "live"
    # MBOA: every acquisition has a beta and an m(theta); the initial design's trial has neither.
    assert points(page, "beta") >= episodes - 2
    assert points(page, "predicted") >= episodes - 2
    assert points(page, "ask") == episodes
    assert page.is_visible("#figure-predicted")
    for chart in ("return", "beta", "ask", "predicted"):
        assert drawn_pixels(page, chart) > 500, chart
    rows = page.locator("#trials tbody tr")
    assert rows.count() == episodes
    assert rows.first.locator("td").first.text_content() == str(episodes - 1)  # newest first
    assert rows.first.locator("td").nth(1).text_content() == "complete"
    assert rows.first.locator("td").nth(6).text_content() == "dash-worker.1"
    trials = httpx.get(f"{server.url}/v1/studies/live-pole/trials").json()
    shown_return = rows.last.locator("td").nth(2).text_content()
    assert float(shown_return) == pytest.approx(trials[0]["return"], rel=1e-5)
    # The description (user input) is shown as text: its markup is neither parsed nor run.
    assert spec.description in page.text_content("#summary")
    assert page.locator("#summary *").count() == 0
    assert page.get_attribute("body", "data-pwned") is None
    assert page.problems == []

    # The index: / redirects to it, it lists the study with a link to its page, and links to /docs.
    page.goto(server.url)
    assert page.url == f"{server.url}/dashboard"
    page.wait_for_selector("body[data-state=live]")
    link = page.locator("#studies a", has_text="live-pole")
    assert link.get_attribute("href") == "dashboard/live-pole"
    cells = page.locator("#studies tbody tr").first.locator("td")
    assert cells.nth(3).text_content() == str(episodes)
    assert page.locator("a[href=docs]").count() == 1
    link.click()
    page.wait_for_url(f"{server.url}/dashboard/live-pole")
    wait_for_points(page, "return", episodes)
    assert page.problems == []


def write_token_file(path: Path, **tokens: tuple[str, list[str] | None]) -> Path:
    entries = []
    for name, (role, token, studies) in tokens.items():
        entries.append(
            {"name": name, "role": role, "token": token, **({"studies": studies} if studies else {})}
        )
    path.write_text(json.dumps({"tokens": entries}))
    path.chmod(0o600)
    return path


def test_with_a_token_file_the_page_asks_for_a_token_and_then_works(serve, page, tmp_path):
    admin, reader, other = "admin-token-0123456789", "reader-token-0123456789", "other-token-0123456789"
    tokens = write_token_file(
        tmp_path / "tokens.json",
        ops=("admin", admin, None),
        dash=("read", reader, ["locked-*"]),
        elsewhere=("read", other, ["other-*"]),
    )
    server = serve("--token-file", str(tokens))
    create(server.url, preset(name="locked-boa", algorithm="boa"), token=admin)
    told = []
    for k in range(3):  # BOA: a tell is a return alone
        headers = {"Authorization": f"Bearer {admin}"}
        trial = httpx.post(
            f"{server.url}/v1/studies/locked-boa/trials", json={"theta": [0.1 * k] * 4}, headers=headers
        ).json()
        reply = httpx.post(
            f"{server.url}/v1/studies/locked-boa/trials/{trial['id']}/tell",
            json={"return": 10.0 + k, "secret": trial["secret"]},
            headers=headers,
        )
        assert reply.status_code == 200, reply.text
        told.append(trial["id"])
    # The pages and their files need no token; the data does, and is authorized like the other reads.
    for path in ("/dashboard", "/dashboard/locked-boa", "/dashboard/assets/dashboard.js"):
        assert httpx.get(f"{server.url}{path}").status_code == 200, path
    columns = f"{server.url}/v1/studies/locked-boa/columns"
    assert httpx.get(columns).status_code == 401
    assert httpx.get(columns, headers={"Authorization": f"Bearer {other}"}).status_code == 403
    assert httpx.get(columns, headers={"Authorization": f"Bearer {reader}"}).json()["id"] == told

    # A study name cannot hold markup: refused where a study is created and in the page's URL, with a JSON
    # error that does not echo it.
    bad = "<img src=x onerror=alert(1)>"
    reply = httpx.post(
        f"{server.url}/v1/studies",
        json={**json.loads(small_spec("x").model_dump_json()), "name": bad},
        headers={"Authorization": f"Bearer {admin}"},
    )
    assert reply.status_code == 422
    reply = httpx.get(f"{server.url}/dashboard/%3Cimg%20src%3Dx%20onerror%3Dalert(1)%3E")
    assert reply.status_code == 422 and reply.headers["content-type"] == "application/json"
    assert "<img" not in reply.text

    page.goto(f"{server.url}/dashboard/locked-boa")
    page.wait_for_selector("#token-form:not([hidden])")
    assert page.get_attribute("body", "data-state") == "token"
    assert points(page, "return") == 0
    page.fill("#token-input", "not-a-token-of-this-server")
    page.click("#token-form button")
    # A function, not an expression: Playwright polls an expression with eval, which the page's CSP refuses.
    page.wait_for_function("() => document.getElementById('token-message').textContent.includes('refused')")
    assert page.is_visible("#token-form")
    page.fill("#token-input", reader)
    page.click("#token-form button")
    wait_for_points(page, "return", 3)
    assert page.is_hidden("#token-form")
    assert page.get_attribute("body", "data-state") == "live"
    assert page.get_attribute("#trials", "data-rows") == "3"
    assert page.is_hidden("#figure-predicted")  # BOA: no model, no m(theta)
    assert points(page, "beta") == 0
    assert page.evaluate("sessionStorage.getItem('mboa-token')") == reader

    # The index in the same tab uses the kept token, and lists only what the token may read.
    create(server.url, preset(name="other-study", algorithm="boa"), token=admin)
    page.goto(f"{server.url}/dashboard")
    page.wait_for_selector("body[data-state=live]")
    assert page.is_hidden("#token-form")
    assert page.locator("#studies a").all_text_contents() == ["locked-boa"]
    assert page.problems == []


def test_the_script_writes_no_server_value_as_html_and_the_pages_have_no_inline_code():
    script = (STATIC / "dashboard.js").read_text()
    for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "Function("):
        assert sink not in script, sink
    for name in ("index.html", "study.html"):  # no inline script or style for the CSP to refuse
        html = (STATIC / name).read_text()
        assert (
            re.findall(r"<script(?![^>]*\bsrc=)", html) == []
            and "style=" not in html
            and "<style" not in html
        )


def test_the_dashboard_files_are_package_data():
    """Every file the pages need is matched by the package data of pyproject.toml (what an install holds)."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    patterns = config["tool"]["setuptools"]["package-data"]["mboa.service"]
    files = sorted(p.name for p in STATIC.iterdir())
    assert files == ["dashboard.css", "dashboard.js", "index.html", "study.html"]
    for name in files:
        assert any(fnmatch.fnmatch(f"dashboard/{name}", pattern) for pattern in patterns), name


def big_study(db_path: Path, name: str, n: int) -> list[TrialRecord]:
    """A stored MBOA study of ``n`` complete trials, written straight into the store (as a copy would be)."""
    spec = small_spec(name)
    rng = np.random.default_rng(0)
    now = time.time()
    trials = [
        TrialRecord(
            study=name,
            id=i,
            theta=rng.uniform(-1, 1, spec.n_params),
            state="complete",
            created_at=now - n + i,
            worker_id=f"w-{i % 7}",
            completed_at=now - n + i + 0.5,
            value=float(1000 * np.tanh(i / 500) + rng.normal(0, 50)),
            length=1,
            terminated=True,
            info_json=json.dumps(
                {"beta": float(rng.uniform()), "model_mean": float(1000 * np.tanh(i / 500)), "seconds": 0.05}
            ),
        )
        for i in range(n)
    ]
    # MBOA rebuilds its model from every episode: each has one step whose reward is the trial's return.
    episodes = {
        t.id: StoredTrajectory(rng.normal(0, 0.05, (2, 4)), np.ones((1, 1)), np.array([t.value]), True)
        for t in trials
    }
    store = open_store(f"sqlite:///{db_path}")
    try:
        stored = StoredStudy(name, spec.model_dump_json(by_alias=True), now - n)
        store.import_study(StudyRecords(stored, trials, episodes))
    finally:
        store.close()
    return trials


def test_a_study_of_3000_trials_loads_and_draws_every_point(server_factory, page, tmp_path):
    n = 3000
    trials = big_study(tmp_path / "big.db", "big", n)
    server = server_factory(db_name="big.db")
    columns = f"{server.url}/v1/studies/big/columns"
    # The route pages: at most `limit` after `after`, and the listed ones again.
    part = httpx.get(columns, params={"after": 99, "limit": 1000, "also": "3,5,99,100,99999"}).json()
    assert part["id"] == [3, 5, 99] + list(range(100, 1100))
    assert part["last_id"] == 1099 and part["more"] is True and part["n_trials"] == n
    assert part["return"][0] == trials[3].value and part["worker_id"][1] == "w-5"
    assert part["model_mean"][3] == json.loads(trials[100].info_json)["model_mean"]
    rest = httpx.get(columns, params={"after": part["last_id"]}).json()
    assert rest["id"] == list(range(1100, n)) and rest["more"] is False
    nothing = httpx.get(columns, params={"after": n - 1}).json()
    assert nothing["id"] == [] and nothing["last_id"] == n - 1
    too_many = ",".join(str(i) for i in range(MAX_ALSO_IDS + 1))
    for params in ({"after": -2}, {"also": "1,,2"}, {"also": too_many}, {"limit": 0}):
        reply = httpx.get(columns, params=params)
        assert reply.status_code == 422 and reply.json()["code"] == "invalid", params

    started = time.monotonic()
    page.goto(f"{server.url}/dashboard/big")
    wait_for_points(page, "return", n, timeout=15_000)
    wait_for_points(page, "predicted", n, timeout=5_000)
    loaded = time.monotonic() - started
    assert loaded < 8, f"{n} trials took {loaded:.1f} s to load and draw"
    assert points(page, "beta") == n and points(page, "ask") == n
    assert page.get_attribute("body", "data-trials") == str(n)
    table = page.locator("#trials")
    assert table.get_attribute("data-rows") == "50" and table.get_attribute("data-total") == str(n)
    assert "50 of 3000" in page.text_content("#table-range")
    first_ids = lambda: page.locator("#trials tbody tr td:first-child").all_text_contents()  # noqa: E731
    assert first_ids()[0] == str(n - 1)
    page.click("#older")
    assert first_ids() == [str(i) for i in range(n - 51, n - 101, -1)]
    page.click("#newer")
    assert first_ids()[0] == str(n - 1)
    # The page goes on polling (its status line is updated) and still shows every trial.
    state = page.evaluate("document.getElementById('status').textContent")
    page.wait_for_function("(s) => document.getElementById('status').textContent !== s", arg=state)
    assert points(page, "return") == n
    assert page.problems == []
