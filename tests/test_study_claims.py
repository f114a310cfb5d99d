"""Two servers on one store never serve the same study at once (Store.claim_study), on SQLite and PostgreSQL:
the claim between stores, its release on close and on a killed holder, and two real ``mboa serve`` processes
on one store, where the second answers 409 naming the first."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import httpx
import pytest

from mboa.client.http import Client
from mboa.service.store import StudyHeld, open_store
from tests.conftest import ROOT, episode, small_spec
from tests.stores import KINDS, query, store_url


@pytest.fixture(params=KINDS)
def url(request, tmp_path):
    with store_url(request.param, tmp_path) as url:
        yield url


@pytest.fixture(params=["server_factory", "postgres_server_factory"])
def servers(request):
    """start() -> a running ``mboa serve``; every server of one test is on one store."""
    return request.getfixturevalue(request.param)


def claim_fails(store, name: str) -> StudyHeld:
    with pytest.raises(StudyHeld) as info:
        store.claim_study(name)
    return info.value


def test_a_claimed_study_is_held_against_another_store_until_released(url):
    first, second = open_store(url), open_store(url)
    try:
        first.claim_study("pole")
        first.claim_study("pole")  # again: nothing changes
        second.claim_study("cart")  # another study is free
        held = claim_fails(second, "pole")
        assert held.study == "pole" and held.holder == first.holder
        message = str(held)
        assert f"host {socket.gethostname()}, pid {os.getpid()}, started " in message
        assert "'pole' is served by another server" in message
        assert claim_fails(first, "cart").holder == second.holder
        if url.startswith("postgresql"):
            rows = query(url, "SELECT study, host, pid FROM study_holders ORDER BY study")
            assert rows == [
                ("cart", socket.gethostname(), os.getpid()),
                ("pole", socket.gethostname(), os.getpid()),
            ]
        first.release_study("pole")
        first.release_study("pole")  # releasing what is not held does nothing
        second.claim_study("pole")
        assert claim_fails(first, "pole").holder == second.holder
        # A name claimed before its study is stored (as create does) is held all the same.
        first.claim_study("not-stored-yet")
        assert claim_fails(second, "not-stored-yet").holder == first.holder
    finally:
        first.close()
    try:
        second.claim_study("not-stored-yet")  # closing released every claim of the first
        if url.startswith("postgresql"):
            assert query(url, "SELECT study FROM study_holders ORDER BY study") == [
                ("cart",),
                ("not-stored-yet",),
                ("pole",),
            ]
    finally:
        second.close()
    if url.startswith("postgresql"):
        assert query(url, "SELECT COUNT(*) FROM study_holders") == [(0,)]


HOLDER = textwrap.dedent(
    """
    import os, signal, sys
    from mboa.service.store import open_store

    store = open_store(sys.argv[1])
    store.claim_study("pole")
    print(os.getpid(), flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_the_claim_of_a_killed_holder_is_released_by_its_death(url):
    holder = subprocess.run(
        [sys.executable, "-c", HOLDER, url], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert holder.returncode == -signal.SIGKILL, holder.stderr
    store = open_store(url)
    try:
        deadline = time.monotonic() + 10  # PostgreSQL ends the killed session as soon as it sees the EOF
        while True:
            try:
                store.claim_study("pole")
                break
            except StudyHeld as held:
                assert held.holder is None or held.holder.pid == int(holder.stdout)
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
    finally:
        store.close()


def test_a_second_server_does_not_serve_a_study_the_first_serves_and_says_which_server_does(servers):
    first = servers()
    spec = small_spec()
    with Client(first.url) as client:
        study = client.create_study(spec)
        trial = study.ask(worker_id="w")
        study.tell(trial, *episode(spec, trial.theta))
    second = servers()

    reply = httpx.get(f"{second.url}/v1/studies/pole")
    assert reply.status_code == 409, reply.text
    body = reply.json()
    assert body["code"] == "conflict"
    assert f"host {socket.gethostname()}, pid {first.process.pid}" in body["detail"]
    assert "another server" in body["detail"]
    assert httpx.post(f"{second.url}/v1/studies/pole/ask", json={}).status_code == 409
    assert httpx.get(f"{second.url}/v1/studies/pole/trials").status_code == 409
    created = httpx.post(f"{second.url}/v1/studies", json=spec.model_dump(mode="json"))
    assert created.status_code == 409 and f"pid {first.process.pid}" in created.json()["detail"]
    assert [s["name"] for s in httpx.get(f"{second.url}/v1/studies").json()] == []
    assert "not serving study 'pole'" in second.log_path.read_text()

    # A study created on the second is the second's: the first refuses to create it, naming the second.
    cart = small_spec(name="cart")
    assert httpx.post(f"{second.url}/v1/studies", json=cart.model_dump(mode="json")).status_code == 201
    refused = httpx.post(f"{first.url}/v1/studies", json=cart.model_dump(mode="json"))
    assert refused.status_code == 409 and f"pid {second.process.pid}" in refused.json()["detail"]

    # The first goes on serving its study.
    with Client(first.url) as client:
        assert client.get_study("pole").summary().n_complete == 1


@pytest.mark.parametrize("how", ["stop", "kill"])
def test_a_study_passes_to_a_new_server_once_its_server_is_stopped_or_killed(servers, how):
    first = servers()
    spec = small_spec()
    with Client(first.url) as client:
        study = client.create_study(spec)
        trial = study.ask(worker_id="w")
        study.tell(trial, *episode(spec, trial.theta))
        before = study.trials()
    getattr(first, how)()
    second = servers()
    with Client(second.url) as client:
        study = client.get_study("pole")
        assert study.trials() == before
        trial = study.ask(worker_id="w")
        assert study.tell(trial, *episode(spec, trial.theta, 1)).state == "complete"
