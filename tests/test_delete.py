"""Deleting a study (``DELETE /v1/studies/{name}``, the Zenoh key ``mboa/studies/{name}/delete``,
``ServiceClient.delete_study``) against real servers: the study, its trials and trajectories leave the store
and the server, the name can be created again with another spec, a restart does not bring it back, its
asks waiting are answered 404 at once and what they computed is never written, and only an admin token may
delete. On SQLite and on PostgreSQL (where the study's claim is released for another server to take)."""

from __future__ import annotations

import json
import sqlite3
import threading
import time

import httpx
import pytest

from mboa.client import Client, ServiceError, ZenohClient
from mboa.client.schema import InitialDesign
from mboa.service.auth import new_token, token_entry
from mboa.service.store import SQLiteStore
from mboa.service.studies import Limits, Studies, StudyNotFound
from mboa.sims.cartpole import preset
from tests.conftest import episode, free_zenoh_endpoint, secret_of, small_spec


def quick_spec(name: str = "pole", **changes):
    """A cart-pole study whose every ask is a random theta of its initial design: nothing to compute."""
    return small_spec(name, initial_design=InitialDesign(n_random=1000), **changes)


def rows(db_path, table: str, study: str) -> int:
    column = "name" if table == "studies" else "study"
    with sqlite3.connect(db_path) as db:
        return db.execute(f"SELECT COUNT(*) FROM {table} WHERE {column}=?", (study,)).fetchone()[0]


def refused(call, *args) -> ServiceError:
    """The ServiceError ``call(*args)`` raises."""
    with pytest.raises(ServiceError) as error:
        call(*args)
    return error.value


@pytest.fixture(autouse=True)
def _no_token_in_the_environment(monkeypatch):
    monkeypatch.delenv("MBOA_TOKEN", raising=False)


def test_a_deleted_study_is_gone_its_name_free_and_a_restart_does_not_bring_it_back(server_factory):
    server = server_factory()
    spec = quick_spec()
    with Client(server.url) as client:
        study = client.create_study(spec)
        told = study.ask(worker_id="w1")
        study.tell(told, *episode(spec, told.theta))
        running = study.ask(worker_id="w2")
        other = client.create_study(quick_spec("other", algorithm="boa", model=None))
        kept = other.ask()
        other.tell(kept, *episode(spec, kept.theta))

        assert rows(server.db_path, "trajectories", "pole") == 1
        reply = httpx.delete(f"{server.url}/v1/studies/pole")
        assert (reply.status_code, reply.json()) == (200, {"deleted": "pole", "trials": 2})
        assert refused(client.get_study, "pole").status == 404
        assert [s.name for s in client.studies()] == ["other"]
        # The worker that held a trial finds neither it nor the study: 404, not a write into nothing.
        for call, args in (
            (study.tell, (running, *episode(spec, running.theta))),
            (study.heartbeat, (running,)),
            (study.fail, (running,)),
            (study.trial, (running,)),
            (study.trajectory, (told,)),
            (study.ask, ()),
        ):
            error = refused(call, *args)
            assert (error.status, error.code) == (404, "not_found"), (call.__name__, error)
        error = refused(client.delete_study, "pole")
        assert (error.status, error.code) == (404, "not_found"), "deleting it again"
        assert rows(server.db_path, "trials", "pole") == rows(server.db_path, "trajectories", "pole") == 0

        # The same name with another spec: a new study, trial ids from 0.
        recreated = client.create_study(quick_spec(algorithm="boa", model=None, max_trials=3))
        assert recreated.spec.algorithm == "boa"
        first = recreated.ask()
        assert first.id == 0 and first.secret != running.secret
    server.stop()

    again = server_factory()  # the same store
    with Client(again.url) as client:
        assert sorted(s.name for s in client.studies()) == ["other", "pole"]
        view = client.get_study("pole").summary()
        assert (view.spec.algorithm, view.spec.max_trials, view.n_trials, view.n_running) == ("boa", 3, 1, 1)
        kept_view = client.get_study("other").summary()
        assert (kept_view.n_trials, kept_view.n_complete) == (1, 1), "the other study was touched"
        assert client.delete_study("pole") == 1
        assert [s.name for s in client.studies()] == ["other"]
    schema = httpx.get(f"{again.url}/openapi.json").json()
    documented = schema["paths"]["/v1/studies/{name}"]["delete"]["responses"]
    assert {"200", "401", "403", "404"} <= set(documented), sorted(documented)


def test_only_an_admin_token_may_delete_and_zenoh_deletes_as_http_does(server_factory, tmp_path):
    tokens = {"ops": new_token(), "robots": new_token(), "dashboard": new_token()}
    path = tmp_path / "tokens.json"
    entries = [
        token_entry("ops", "admin", tokens["ops"]),
        token_entry("robots", "worker", tokens["robots"]),
        token_entry("dashboard", "read", tokens["dashboard"]),
    ]
    path.write_text(json.dumps({"tokens": entries}))
    path.chmod(0o600)
    server = server_factory(zenoh_endpoint=free_zenoh_endpoint(), extra_args=("--token-file", str(path)))
    spec = quick_spec()
    with (
        Client(server.url, token=tokens["robots"]) as worker,
        ZenohClient(server.zenoh_endpoint, token=tokens["robots"]) as zenoh_worker,
        Client(server.url, token=tokens["dashboard"]) as reader,
        ZenohClient(server.zenoh_endpoint, token=tokens["ops"]) as admin,
        Client(server.url, token=tokens["ops"]) as http_admin,
    ):
        study = zenoh_worker.create_study(spec)
        told = study.ask(worker_id="w1")
        study.tell(told, *episode(spec, told.theta))
        running = study.ask(worker_id="w1")
        worker.create_study(quick_spec("pole-2"))
        for client in (worker, zenoh_worker, reader):
            error = refused(client.delete_study, "pole")
            assert (error.status, error.code) == (403, "forbidden"), error
        assert httpx.delete(f"{server.url}/v1/studies/pole").status_code == 401, "no token"
        assert sorted(s.name for s in worker.studies()) == ["pole", "pole-2"], "a refused delete deleted"

        assert admin.delete_study("pole") == 2  # over Zenoh
        assert refused(admin.get_study, "pole").status == 404
        assert refused(admin.delete_study, "pole").status == 404, "deleting it again"
        assert refused(admin.delete_study, "never-was").status == 404
        error = refused(study.tell, running, *episode(spec, running.theta))
        assert (error.status, error.code) == (404, "not_found"), "a Zenoh tell of the deleted study's trial"
        assert refused(study.heartbeat, running).status == 404
        recreated = zenoh_worker.create_study(quick_spec(algorithm="boa", model=None))
        assert recreated.ask(worker_id="w1").id == 0
        assert worker.get_study("pole").spec.algorithm == "boa", "HTTP sees the study Zenoh created"
        assert http_admin.delete_study("pole-2") == 0
        assert [s.name for s in admin.studies()] == ["pole"]


def test_asks_waiting_when_their_study_is_deleted_are_answered_404_and_nothing_is_written(server_factory):
    """Three workers ask at once in a study whose asks take a second or two (past its initial design, at the
    server's limit of model steps per ask); the study is deleted while they wait: every ask is answered 404,
    none is left hanging, and the trial being computed never reaches the store, also once computed."""
    server = server_factory()
    spec = preset(name="slow", acquisition={"budget": 3000})
    outcomes: dict[int, object] = {}
    with Client(server.url) as client:
        study = client.create_study(spec)
        first = study.ask()
        study.tell(first, *episode(spec, first.theta))  # the initial design is one trial: now asks compute

        def ask(k: int) -> None:
            with Client(server.url) as own:
                try:
                    outcomes[k] = own.get_study("slow").ask(worker_id=f"w{k}")
                except ServiceError as error:
                    outcomes[k] = error

        workers = [threading.Thread(target=ask, args=(k,)) for k in range(3)]
        for worker in workers:
            worker.start()
        time.sleep(0.3)
        assert client.delete_study("slow") == 1
        for worker in workers:
            worker.join(timeout=10)
        assert len(outcomes) == 3, f"an ask was left hanging: {outcomes}"
        for k, outcome in sorted(outcomes.items()):
            assert isinstance(outcome, ServiceError) and outcome.status == 404, (k, outcome)
        time.sleep(2.0)  # what was being computed for it (a second or two) is done by now
        assert rows(server.db_path, "studies", "slow") == rows(server.db_path, "trials", "slow") == 0
        again = client.create_study(small_spec("slow"))
        assert again.ask().id == 0
        assert [t.id for t in again.trials()] == [0]
    log = server.log_path.read_text()
    assert "Traceback" not in log, log[-3000:]


def test_an_ask_being_computed_is_answered_as_soon_as_its_study_is_deleted(tmp_path):
    """In one server's Studies (asks computed in a process of their own), with asks of seconds: the
    deletion answers the ask being computed and those queued behind it at once, not when the computation
    ends, and what that computation yields is dropped."""
    path = str(tmp_path / "studies.db")
    studies = Studies(SQLiteStore(path), compute_processes=1, limits=Limits(max_rollout_steps=10**9))
    try:
        spec = preset(
            name="slow", acquisition={"budget": 3000}, model={**preset().model.model_dump(), "rollouts": 12}
        )
        studies.create(spec)
        first = studies.ask("slow")
        ret, trajectory = episode(spec, first.theta)
        studies.tell("slow", first.id, ret, trajectory, secret=secret_of(first))
        asks = [studies.ask_future("slow", f"w{k}") for k in range(3)]
        time.sleep(0.5)
        assert not any(ask.done() for ask in asks), "an ask of seconds was answered within 0.5 s"
        deleted = time.monotonic()
        assert studies.delete("slow") == 1
        for ask in asks:
            with pytest.raises(StudyNotFound, match="was deleted"):
                ask.result(timeout=1.0)
        assert time.monotonic() - deleted < 1.0
        with pytest.raises(StudyNotFound):
            studies.ask_future("slow")
    finally:
        studies.close()  # waits for the computation under way
    store = SQLiteStore(path)
    try:
        assert store.studies() == [] and store.trials("slow") == []
    finally:
        store.close()


def test_on_postgresql_a_delete_releases_the_claim_for_another_server(postgres_server_factory):
    """Two servers on one database: the second cannot create a study the first serves; once the first has
    deleted it, the second creates it (with another spec) and serves it."""
    first, second = postgres_server_factory(), postgres_server_factory()
    spec = quick_spec()
    with Client(first.url) as one, Client(second.url) as two:
        study = one.create_study(spec)
        trial = study.ask()
        study.tell(trial, *episode(spec, trial.theta))
        held = refused(two.create_study, quick_spec(algorithm="boa", model=None))
        assert held.status == 409 and "another server" in str(held.detail), held
        assert refused(two.delete_study, "pole").status == 404, "the second server does not serve it"
        assert one.delete_study("pole") == 1
        recreated = two.create_study(quick_spec(algorithm="boa", model=None))
        assert recreated.ask().id == 0
        error = refused(one.create_study, spec)
        assert error.status == 409 and "another server" in str(error.detail), "the second one holds it now"
