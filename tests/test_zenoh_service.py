"""The service over Zenoh: a real ``mboa serve`` listening on a free loopback port, real Zenoh sessions."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh

from mboa.client import Client, ServiceError, StudyFinishedError, ZenohClient
from mboa.client.schema import TellRequest
from mboa.client.wire import encode_tell, study_key
from mboa.client.zenoh_client import session_config
from tests.conftest import episode, small_spec, trajectory_rows


def query(session: zenoh.Session, key: str, payload: bytes | None = None) -> tuple[bytes | None, dict | None]:
    """One raw query: (reply payload, None) or (None, error body)."""
    replies = list(session.get(key, payload=payload, timeout=30))
    assert len(replies) == 1, f"{key}: {len(replies)} replies, not one"
    reply = replies[0]
    if reply.err is not None:
        return None, json.loads(reply.err.payload.to_bytes())
    return reply.ok.payload.to_bytes(), None


def test_a_whole_study_over_zenoh_is_the_same_study_over_http(zenoh_server):
    spec = small_spec(max_trials=6)
    with ZenohClient(zenoh_server.zenoh_endpoint) as client:
        study = client.create_study(spec)
        assert client.create_study(spec).spec == spec, "the same spec again should load the study"
        with pytest.raises(ServiceError) as error:
            client.create_study(small_spec(seed=5))
        assert error.value.status == 409 and error.value.code == "conflict"
        assert study.best() is None
        returns = []
        for k in range(3):
            trial = study.ask(worker_id="w1")
            assert trial.state == "running" and len(trial.theta) == 4 and trial.worker_id == "w1"
            assert study.heartbeat(trial).lease_deadline >= trial.lease_deadline
            ret, trajectory = episode(spec, trial.theta, k)
            told = study.tell(trial, ret, trajectory)
            assert told.state == "complete" and told.return_ == pytest.approx(ret)
            assert study.tell(trial, ret, trajectory) == told, "a retried tell should answer as the first"
            assert study.trajectory(trial) == trajectory, "the stored trajectory differs from the told one"
            returns.append(ret)
        assert study.best().return_ == pytest.approx(max(returns))
        given_up = study.ask(worker_id="w2")
        assert study.fail(given_up, reason="robot fell over").state == "abandoned"
        again = study.ask(worker_id="w2")
        assert again.theta == given_up.theta and again.requeued_from == given_up.id
        added = study.add_trial([0.1, -0.2, 0.3, 0.4], worker_id="w3")
        assert added.source == "user" and added.theta == [0.1, -0.2, 0.3, 0.4]
        study.ask()  # 3 complete and 2 running: the sixth trial of max_trials=6
        with pytest.raises(StudyFinishedError) as finished:
            study.ask()
        assert finished.value.status == 409
        summary = study.summary()
        assert summary.n_complete == 3 and summary.best_return == pytest.approx(max(returns))
        over_zenoh = study.trials()
        assert [t.state for t in study.trials(state="abandoned")] == ["abandoned"]
        assert [s.name for s in client.studies()] == ["pole"]
        with Client(zenoh_server.url) as http:
            assert http.get_study("pole").trials() == over_zenoh, "HTTP and Zenoh should serve one store"
    # Closing the client took its workers' liveliness tokens away: their running trials are failed.
    with Client(zenoh_server.url) as http:
        deadline = time.monotonic() + 5
        while http.get_study("pole").trials(state="running") and time.monotonic() < deadline:
            time.sleep(0.05)
        failed = http.get_study("pole").trials(state="failed")
    assert sorted(t.worker_id for t in failed) == ["anonymous", "w2", "w3"]
    assert trajectory_rows(zenoh_server.db_path, "pole") == 3, "a retold trial stored a second trajectory"


def test_refused_queries_get_the_http_error_reply_and_change_nothing(zenoh_server):
    spec = small_spec()
    # The worker stays connected throughout: its liveliness token keeps its trial running.
    client = ZenohClient(zenoh_server.zenoh_endpoint)
    study = client.create_study(spec)
    trial = study.ask(worker_id="w1")
    ret, trajectory = episode(spec, trial.theta)
    tell_key = study_key("pole", "trials", trial.id, "tell")
    good = encode_tell(ret, trajectory, trial.secret)
    states = np.asarray(trajectory.states)
    narrow = trajectory.model_copy(update={"states": states[:, :3].tolist()})
    nan_states = states.copy()
    nan_states[5, 1] = np.nan
    nan_binary = good.replace(states.astype("<f8").tobytes(), nan_states.astype("<f8").tobytes())
    assert nan_binary != good
    json_tell = TellRequest(return_=ret, trajectory=trajectory, secret=trial.secret).model_dump_json(
        by_alias=True
    )
    cases = [
        ("an unknown study", study_key("nope"), None, 404, "not_found"),
        ("an ask on an unknown study", study_key("nope", "ask"), None, 404, "not_found"),
        ("a tell of an unknown trial", study_key("pole", "trials", 7, "tell"), good, 404, "not_found"),
        ("no such operation", study_key("pole", "jump"), None, 404, "not_found"),
        ("malformed JSON ask", study_key("pole", "ask"), b'{"worker_id": ', 400, "bad_request"),
        ("malformed JSON spec", study_key("other", "create"), b"{name: 1", 400, "bad_request"),
        ("an invalid worker id", study_key("pole", "ask"), b'{"worker_id": "a/b"}', 422, "invalid"),
        (
            "a spec under another name",
            study_key("other", "create"),
            spec.model_dump_json().encode(),
            422,
            "invalid",
        ),
        ("a truncated binary tell", tell_key, good[:-100], 400, "bad_request"),
        (
            "states that do not fit the study",
            tell_key,
            encode_tell(ret, narrow, trial.secret),
            422,
            "invalid",
        ),
        ("a NaN in the binary states", tell_key, nan_binary, 422, "invalid"),
        (
            "a NaN return in a JSON tell",
            tell_key,
            json_tell.replace(str(ret), "NaN", 1).encode(),
            422,
            "invalid",
        ),
        ("a wildcard key", "mboa/studies/*/ask", None, 400, "bad_request"),
        ("a trial id that is not one", study_key("pole", "trials", "x"), None, 422, "invalid"),
        (
            "a heartbeat of an unknown trial",
            study_key("pole", "trials", 99, "heartbeat"),
            None,
            404,
            "not_found",
        ),
    ]
    with zenoh.open(session_config("client", connect=[zenoh_server.zenoh_endpoint])) as session:
        for reason, key, payload, status, code in cases:
            reply, error = query(session, key, payload)
            assert reply is None, f"{reason}: accepted"
            assert (error["status"], error["code"]) == (status, code), f"{reason}: {error}"
            assert error["detail"], f"{reason}: no detail"
    with client:
        assert [(t.id, t.state) for t in study.trials()] == [(trial.id, "running")], (
            "a refused query changed trials"
        )
        assert [s.name for s in client.studies()] == ["pole"], "a refused create made a study"
        assert trajectory_rows(zenoh_server.db_path, "pole") == 0, "a refused tell stored a trajectory"
        assert study.tell(trial, ret, trajectory).state == "complete", "the good tell after the bad ones"
    assert trajectory_rows(zenoh_server.db_path, "pole") == 1


def test_eight_concurrent_asks_over_zenoh_get_eight_different_thetas(zenoh_server):
    spec = small_spec()
    with ZenohClient(zenoh_server.zenoh_endpoint) as client:
        study = client.create_study(spec)
        for k in range(2):
            trial = study.ask()
            study.tell(trial, *episode(spec, trial.theta, k))
        asked: list = []
        failures: list = []

        def ask(worker: int) -> None:
            try:
                asked.append(study.ask(worker_id=f"w{worker}"))
            except Exception as error:  # reported below, with the thetas that were asked
                failures.append(error)

        threads = [threading.Thread(target=ask, args=(w,)) for w in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not failures, failures
        thetas = np.array([t.theta for t in asked])
        assert len({t.id for t in asked}) == 8 and len(thetas) == 8
        distances = np.abs(thetas[:, None] - thetas[None]).max(axis=2) + np.eye(8)
        assert distances.min() > 1e-6, f"two concurrent asks got the same theta:\n{thetas}"
        assert sorted(t.worker_id for t in study.trials(state="running")) == [f"w{w}" for w in range(8)]


def test_an_idempotent_query_whose_reply_is_lost_is_sent_again_and_an_ask_is_not():
    """A server (a real Zenoh router with a queryable and a server token) that keeps the first query it
    gets unanswered: a read is sent again after ``attempt_seconds`` and answered; an ask raises a timeout
    that says its request may have arrived, and is not sent twice."""
    from mboa.client import ServiceTimeoutError
    from mboa.client.wire import SERVERS, STUDIES
    from tests.conftest import free_zenoh_endpoint

    endpoint = free_zenoh_endpoint()
    router = zenoh.open(session_config("router", listen=[endpoint]))
    received, withheld = [], []

    def answer(q: zenoh.Query) -> None:
        received.append(str(q.key_expr))
        if len(received) == 1 or str(q.key_expr).endswith("/ask"):
            withheld.append(q)  # never answered while referenced: its reply is lost
            return
        q.reply(q.key_expr, b"[]")
        q.drop()

    queryable = router.declare_queryable(f"{STUDIES}/**", answer)
    token = router.liveliness().declare_token(f"{SERVERS}/stand-in")
    try:
        with ZenohClient(endpoint, timeout=1.0, attempt_seconds=0.5, retry_seconds=10) as client:
            started = time.monotonic()
            assert client.studies() == []
            assert received == [STUDIES, STUDIES], "the read should be sent again once"
            assert time.monotonic() - started >= 0.5
            with pytest.raises(ServiceTimeoutError) as timeout:
                client.transport.request("ask", "pole", body=None)
            assert timeout.value.may_have_arrived
            assert received.count(f"{STUDIES}/pole/ask") == 1, "an ask is never sent twice"
    finally:
        for q in withheld:
            q.drop()
        token.undeclare()
        queryable.undeclare()
        router.close()
