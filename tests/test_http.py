"""The service over HTTP: a real ``mboa serve`` process on a loopback port, on a real SQLite file."""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest

from mboa.client.http import Client, ServiceError, StudyFinishedError
from mboa.sims.cartpole import preset
from tests.conftest import altered, episode, small_spec, trajectory_rows


def test_a_whole_study_goes_create_ask_tell_best(server):
    spec = small_spec()
    with Client(server.url) as client:
        study = client.create_study(spec)
        reply = httpx.post(f"{server.url}/v1/studies", json=spec.model_dump(mode="json"))
        assert reply.status_code == 200, "creating the same spec again should return the existing study"
        other = small_spec(seed=5).model_dump(mode="json")
        assert httpx.post(f"{server.url}/v1/studies", json=other).status_code == 409
        assert [s.name for s in client.studies()] == ["pole"]
        returns = []
        for k in range(3):
            trial = study.ask(worker_id="w1")
            assert trial.state == "running" and len(trial.theta) == 4 and trial.worker_id == "w1"
            ret, trajectory = episode(spec, trial.theta, k)
            told = study.tell(trial, ret, trajectory)
            assert told.state == "complete" and told.return_ == pytest.approx(ret)
            assert told.length == len(trajectory.rewards)
            returns.append(ret)
        best = study.best()
        assert best is not None and best.return_ == pytest.approx(max(returns))
        assert [t.state for t in study.trials()] == ["complete"] * 3
        assert study.trials(state="running") == []
        stored = study.trajectory(best.id)
        assert len(stored.rewards) == best.length
        summary = study.summary()
        assert summary.n_complete == 3 and summary.best_return == pytest.approx(max(returns))
        assert httpx.get(f"{server.url}/healthz").json()["status"] == "ok"


def test_a_retold_trial_with_the_same_content_is_accepted_and_stored_once(server):
    spec = small_spec()
    with Client(server.url) as client:
        study = client.create_study(spec)
        trial = study.ask()
        ret, trajectory = episode(spec, trial.theta)
        first = study.tell(trial, ret, trajectory)
        second = study.tell(trial, ret, trajectory)
        assert first == second, "a retried tell should answer exactly as the first"
        assert len(study.trials()) == 1
    assert trajectory_rows(server.db_path, "pole") == 1, "the retried tell stored a second trajectory"


def test_a_different_retell_of_a_completed_trial_is_409_and_changes_nothing(server):
    spec = small_spec()
    with Client(server.url) as client:
        study = client.create_study(spec)
        trial = study.ask()
        ret, trajectory = episode(spec, trial.theta)
        study.tell(trial, ret, trajectory)
        with pytest.raises(ServiceError) as error:
            study.tell(trial, *altered(ret, trajectory))
        assert error.value.status == 409
        assert study.trials()[0].return_ == pytest.approx(ret)
    assert trajectory_rows(server.db_path, "pole") == 1


def test_unknown_study_and_trial_are_404(server):
    with Client(server.url) as client:
        client.create_study(small_spec())
    for method, path in [
        ("GET", "/v1/studies/nope"),
        ("POST", "/v1/studies/nope/ask"),
        ("GET", "/v1/studies/nope/trials"),
        ("POST", "/v1/studies/pole/trials/7/heartbeat"),
        ("GET", "/v1/studies/pole/trials/7"),
        ("GET", "/v1/studies/pole/best"),
    ]:
        reply = httpx.request(method, f"{server.url}{path}", json={} if method == "POST" else None)
        assert reply.status_code == 404, f"{method} {path} gave {reply.status_code}, not 404"
        assert reply.json()["code"] == "not_found"
    reply = httpx.post(f"{server.url}/v1/studies/nope/trials/0/tell", json={"return": 1.0})
    assert reply.status_code == 404


def test_bad_input_is_422_and_changes_nothing(server):
    spec = small_spec()
    with Client(server.url) as client:
        study = client.create_study(spec)
        trial = study.ask()
        ret, trajectory = episode(spec, trial.theta)
    good = {"return": ret, "trajectory": trajectory.model_dump(mode="json"), "secret": trial.secret}
    tell = f"{server.url}/v1/studies/pole/trials/{trial.id}/tell"

    def with_trajectory(**changes):
        return {"return": ret, "trajectory": {**good["trajectory"], **changes}, "secret": trial.secret}

    states = good["trajectory"]["states"]
    bad_bodies = {
        "NaN return": '{"return": NaN, "trajectory": ' + json.dumps(good["trajectory"]) + "}",
        "infinite return": '{"return": Infinity, "trajectory": ' + json.dumps(good["trajectory"]) + "}",
        "states of the wrong width": json.dumps(with_trajectory(states=[row[:3] for row in states])),
        "one state too few": json.dumps(with_trajectory(states=states[:-1])),
        "actions of the wrong width": json.dumps(
            with_trajectory(actions=[row + [0.0] for row in good["trajectory"]["actions"]])
        ),
        "a NaN in the states": json.dumps(with_trajectory(states=[[float("nan")] * 4] + states[1:])),
        "no trajectory for an mboa study": json.dumps({"return": ret, "secret": trial.secret}),
        "an unknown field": json.dumps({**good, "extra": 1}),
    }
    for reason, body in bad_bodies.items():
        reply = httpx.post(tell, content=body, headers={"content-type": "application/json"})
        assert reply.status_code == 422, f"{reason}: got {reply.status_code} {reply.text[:200]}"
    reply = httpx.post(tell, content="{return: 1", headers={"content-type": "application/json"})
    assert (reply.status_code, reply.json()["code"]) == (400, "bad_request"), "not JSON"
    add = f"{server.url}/v1/studies/pole/trials"
    assert httpx.post(add, json={"theta": [0.1, 0.2, 0.3]}).status_code == 422, "a theta of the wrong length"
    assert httpx.post(add, json={"theta": [0.1, 0.2, 0.3, 2.0]}).status_code == 422, "a theta outside the box"
    reply = httpx.post(
        add, content='{"theta": [0.1, NaN, 0.3, 0.2]}', headers={"content-type": "application/json"}
    )
    assert reply.status_code == 422, "a NaN theta"
    bad_spec = small_spec().model_dump(mode="json")
    bad_spec["name"] = "other"
    bad_spec["model"]["transition_features"] = ["s[9]"]
    reply = httpx.post(f"{server.url}/v1/studies", json=bad_spec)
    assert reply.status_code == 422 and "transition_features" in reply.text, reply.text
    with Client(server.url) as client:
        study = client.get_study("pole")
        assert [t.state for t in study.trials()] == ["running"], "a refused request changed the trials"
        assert [s.name for s in client.studies()] == ["pole"]
    assert trajectory_rows(server.db_path, "pole") == 0
    assert httpx.post(tell, json=good).status_code == 200, "the good tell after the bad ones should succeed"


def test_a_trajectory_longer_than_the_horizon_is_422(server):
    spec = small_spec(model={**preset().model.model_dump(), "horizon": 5})
    with Client(server.url) as client:
        study = client.create_study(spec)
        trial = study.ask()
        _, trajectory = episode(spec, [0.05, 0.12, 0.29, 0.34])
        with pytest.raises(ServiceError) as error:
            study.tell(trial, 1.0, trajectory)
        assert error.value.status == 422 and "horizon" in str(error.value.detail)


def test_a_body_over_the_size_limit_is_413(server):
    with Client(server.url) as client:
        client.create_study(small_spec())
    body = b'{"return": 1.0, "pad": "' + b"x" * (65 * 1024 * 1024) + b'"}'
    reply = httpx.post(
        f"{server.url}/v1/studies/pole/trials/0/tell",
        content=body,
        headers={"content-type": "application/json"},
    )
    assert reply.status_code == 413


def test_a_restarted_server_keeps_every_study_and_trial_and_goes_on(server_factory):
    first = server_factory()
    spec = small_spec()
    with Client(first.url) as client:
        study = client.create_study(spec)
        for k in range(3):
            trial = study.ask()
            study.tell(trial, *episode(spec, trial.theta, k))
        running = study.ask(worker_id="survivor", lease_seconds=600)
        before = study.trials()
    first.kill()
    second = server_factory()
    assert second.db_path == first.db_path
    with Client(second.url) as client:
        study = client.get_study("pole")
        assert study.spec == spec
        after = study.trials()
        assert after == before, "the restarted server does not report the same trials"
        ret, trajectory = episode(spec, running.theta, 9)
        assert study.tell(running, ret, trajectory).state == "complete", "a trial running across the restart"
        new = study.ask()
        assert new.id == 4 and new.source == "acquisition"
        assert all(np.abs(np.subtract(new.theta, t.theta)).max() > 1e-9 for t in after)
        study.tell(new, *episode(spec, new.theta, 10))
        assert study.summary().n_complete == 5


def test_an_expired_lease_fails_the_trial_and_its_theta_is_asked_again(server):
    spec = small_spec()
    with Client(server.url) as client:
        study = client.create_study(spec)
        lost = study.ask(worker_id="lost", lease_seconds=2.0)
        kept = study.ask(worker_id="alive", lease_seconds=2.0)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and study.trials(state="failed") == []:
            study.heartbeat(kept)
            time.sleep(0.1)
        assert [t.id for t in study.trials(state="failed")] == [lost.id]
        assert study.trials(state="running")[0].id == kept.id, "the heartbeat should keep the lease alive"
        again = study.ask(worker_id="new")
        assert again.theta == lost.theta and again.requeued_from == lost.id and again.source == "requeued"
        # The lost worker finishes after all: its result is kept.
        ret, trajectory = episode(spec, lost.theta)
        assert study.tell(lost, ret, trajectory).state == "complete"


def test_a_failed_trial_is_abandoned_and_its_theta_asked_again(server):
    with Client(server.url) as client:
        study = client.create_study(small_spec())
        trial = study.ask()
        assert study.fail(trial, reason="robot fell over").state == "abandoned"
        assert study.ask().theta == trial.theta
        with pytest.raises(ServiceError) as error:
            study.tell(trial, 1.0, episode(study.spec, trial.theta)[1])
        assert error.value.status == 409


def test_workers_asking_at_the_same_time_get_different_thetas(server):
    spec = small_spec()
    with Client(server.url) as client:
        study = client.create_study(spec)
        for k in range(2):
            trial = study.ask()
            study.tell(trial, *episode(spec, trial.theta, k))
    asked: list = []

    def ask(worker: int) -> None:
        with Client(server.url) as own:
            asked.append(own.get_study("pole").ask(worker_id=f"w{worker}"))

    threads = [threading.Thread(target=ask, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    thetas = np.array([t.theta for t in asked])
    distances = np.abs(thetas[:, None] - thetas[None]).max(axis=2) + np.eye(4)
    assert distances.min() > 1e-6, f"two concurrent asks got the same theta:\n{thetas}"


def test_a_study_stops_at_max_trials(server):
    spec = small_spec(max_trials=2)
    with Client(server.url) as client:
        study = client.create_study(spec)
        first, second = study.ask(), study.ask()
        with pytest.raises(StudyFinishedError):
            study.ask()
        study.tell(first, *episode(spec, first.theta))
        study.tell(second, *episode(spec, second.theta))
        assert study.summary().finished


def test_openapi_and_docs_are_served(server):
    schema = httpx.get(f"{server.url}/openapi.json").json()
    for path in [
        "/v1/studies",
        "/v1/studies/{name}/ask",
        "/v1/studies/{name}/trials/{trial_id}/tell",
        "/healthz",
    ]:
        assert path in schema["paths"], f"{path} missing from the OpenAPI document"
    assert httpx.get(f"{server.url}/docs").status_code == 200


def test_openapi_documents_every_error_reply_with_its_body(server):
    schema = httpx.get(f"{server.url}/openapi.json").json()
    tell = schema["paths"]["/v1/studies/{name}/trials/{trial_id}/tell"]["post"]["responses"]
    for status in ("400", "404", "409", "413", "422"):
        assert status in tell, f"the tell route does not document {status}"
        assert tell[status]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorBody")
    reply = httpx.get(f"{server.url}/no/such/route")
    assert reply.status_code == 404 and reply.json()["code"] == "not_found"


@pytest.mark.parametrize("factory", ["server_factory", "postgres_server_factory"])
def test_every_acknowledged_tell_survives_a_kill_of_the_server(factory, request):
    """Four workers tell concurrently and the server is SIGKILLed while they do: every tell that was
    answered is in the restarted server with its return, and nothing that was not sent is. On SQLite and on
    PostgreSQL."""
    server_factory = request.getfixturevalue(factory)
    first = server_factory()
    spec = small_spec(algorithm="boa")
    with Client(first.url) as client:
        study = client.create_study(spec)
        trials = [study.ask(worker_id=f"w{k % 4}") for k in range(80)]
    acknowledged: dict[int, float] = {}
    lock = threading.Lock()
    half_done = threading.Event()

    def tell(part: list) -> None:
        with Client(first.url, retries=0) as own:
            mine = own.get_study("pole")
            for trial in part:
                ret = float(np.sum(trial.theta))
                try:
                    mine.tell(trial, ret)
                except httpx.HTTPError:
                    return  # the server is gone
                with lock:
                    acknowledged[trial.id] = ret
                    if len(acknowledged) >= 20:
                        half_done.set()

    threads = [threading.Thread(target=tell, args=(trials[k::4],)) for k in range(4)]
    for t in threads:
        t.start()
    assert half_done.wait(60), "the tells did not get going"
    first.kill()
    for t in threads:
        t.join()
    assert len(acknowledged) >= 20
    second = server_factory()
    with Client(second.url) as client:
        stored = {t.id: t.return_ for t in client.get_study("pole").trials(state="complete")}
    assert {k: stored.get(k) for k in acknowledged} == acknowledged, "an acknowledged tell was lost"
    assert len(stored) - len(acknowledged) <= 4, "more tells stored than were in flight"
