"""The Zenoh transport: queryables on the study key space and the workers' liveliness. Thin, like http.py:
parse, call studies, serialize.

Key space (``{name}`` a study name, ``{id}`` a trial id); replies are JSON unless said otherwise:

==========================================  ===================================  =============================
query key                                   payload                              reply
==========================================  ===================================  =============================
mboa/studies                                none                                 list of StudySummary
mboa/studies/{name}                         none                                 StudyView
mboa/studies/{name}/create                  StudySpec (its name is {name})       StudyView (new or same)
mboa/studies/{name}/delete                  none                                 {"deleted": name, "trials": n}
mboa/studies/{name}/ask                     AskRequest, or none                  Trial (running, its secret)
mboa/studies/{name}/add                     AddTrialRequest                      Trial (running, its secret)
mboa/studies/{name}/best                    none                                 Trial (404 while none)
mboa/studies/{name}/diagnostics             none                                 ModelDiagnostics
mboa/studies/{name}/trials[?state=S]        none                                 list of Trial
mboa/studies/{name}/trials/{id}             none                                 Trial
mboa/studies/{name}/trials/{id}/tell        binary tell (or TellRequest JSON)    Trial (complete)
mboa/studies/{name}/trials/{id}/heartbeat   HeartbeatRequest                     Trial
mboa/studies/{name}/trials/{id}/fail        FailRequest                          Trial (abandoned)
mboa/studies/{name}/trials/{id}/trajectory  none                                 binary trajectory
==========================================  ===================================  =============================

Every query's attachment is the caller's ``Bearer <token>`` (see Authentication below).

Liveliness tokens: ``mboa/workers/{study}/{worker_id}`` (a worker, declared by the Zenoh client for every
worker id it asks for) and ``mboa/servers/{zenoh id}`` (this server, declared once its queryable is up).

The JSON payloads are the pydantic models of ``mboa.client.schema``, as over HTTP; the binary tell and
trajectory form is in ``mboa.client.wire``. The reply to an ask or add (and to a repeated one with the same
``request_id``) carries the trial's ``secret``; a tell (JSON ``secret``, or the binary header's), a
heartbeat (``HeartbeatRequest``) and a fail (``FailRequest``) need it. An error is an error reply
(``query.reply_err``) with the HTTP body and status, ``{"detail": ..., "code": ..., "status": ...}``: 400
``bad_request`` for a payload that cannot be parsed (not JSON, a truncated binary tell) or a key with
wildcards, 401 ``unauthorized``, 403 ``forbidden`` (a role or study the token does not allow, a wrong trial
secret), 404 ``not_found``, 409 ``conflict`` or ``study_finished``, 413 ``too_large`` (over 64 MiB, or a
JSON tell over what the study's episodes can need), 422 ``invalid`` for a payload that does not validate or
does not fit the study (a binary tell of more steps than the study's episodes is refused from its header,
before its arrays are read), 429 ``too_many_requests`` with ``retry_after`` (seconds) when a study has as
many asks queued or trials running as it may, and 500 ``internal`` for a bug. A refused query changes nothing.

Authentication: a query's attachment is the UTF-8 ``Bearer <token>``, the HTTP ``Authorization`` value;
with tokens configured (``mboa serve --token-file``) every query needs one: 401 without it or with an
unknown token, before anything else is looked at. Then the token's role and studies must allow the
operation: ``read`` for the study list (which shows only the studies the token may read), a study, its
trials, best and trajectories; ``create`` for create; ``run`` for ask, add, tell, heartbeat and fail;
``admin`` for delete (``Studies.delete``: the study, its trials and trajectories; its asks waiting are
answered 404, and so is every later query of it).
Who may reach the key space at all is the Zenoh router's business (user/password, TLS and an
access-control list: ``deploy/zenoh/``).

Threads: the Zenoh callback only notes when the query arrived and hands it to this bridge's own thread
pool, which replies and then drops the query; every query gets a reply or an error reply. An ask or add
holds no thread while its trial is computed: its query is answered from the future that
``Studies.ask_future`` returns, when it is done, so reads, tells and heartbeats never wait for a pool
thread behind asks.

Liveliness: the server subscribes to ``mboa/workers/**`` with history, so tokens of workers that were
there before it started count too. When a worker's token goes (its session closed, its process killed,
its link silent for a lease), :meth:`Studies.fail_worker` fails its running trials at once, and their
thetas are the next asks'. An ask that completes after its worker's token went is failed the same way.
Trials of workers that vanished while the server was down are left to their lease.

Lease: a killed process closes its TCP connection, which the server sees within milliseconds. A silent
loss (a cable pulled, a frozen host) is only seen when the link's lease runs out; Zenoh's default is 10 s.
MBOA sets ``transport/link/tx/lease`` to 1000 ms with ``keep_alive`` 4, in the server's and in the
workers' configuration (each end announces its lease and the other end waits that long for it): a silent
worker is dropped after at most 1 s (0.87-0.97 s measured from a SIGSTOP to its trial failed), which keeps
the 2 s from losing a worker to re-asking its theta. The cost: an idle link carries a keep-alive each way
every 250 ms, 3 bytes of TCP payload each (measured with ``ss`` on an idle worker's socket: 40 data
segments and 120 bytes each way in 10 s). With TCP/IP headers (about 66 bytes a segment on Ethernet) and
the ACKs, that is some 0.35 KB/s per direction per idle worker, ten times Zenoh's default; a link busy with
queries needs none. A link that stalls for more than a second is declared dead: the worker's trials are
failed and re-asked (its late tell is still accepted) and its session reconnects.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_futures
from typing import Any

import zenoh
from pydantic import BaseModel, ValidationError

from mboa.client.schema import (
    AddTrialRequest,
    AskRequest,
    FailRequest,
    HeartbeatRequest,
    StudySpec,
    TellRequest,
    Trajectory,
)
from mboa.client.wire import (
    SERVERS,
    STUDIES,
    WORKERS,
    WireError,
    decode_tell,
    encode_error,
    encode_tell,
    header_steps,
    is_binary,
    is_study_name,
    parse_worker_token_key,
    read_header,
)
from mboa.client.zenoh_client import session_config
from mboa.service.auth import Authenticator, Principal, Unauthorized
from mboa.service.studies import (
    MAX_REQUEST_BYTES,
    Overloaded,
    Studies,
    StudyNotFound,
    TooLarge,
    TrialNotFound,
    request_error,
    trial_view,
)

log = logging.getLogger("mboa.zenoh")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
TRIAL_STATES = ("running", "complete", "failed", "abandoned")
# The action (mboa.service.auth) each operation needs; a key's last chunk names the operation.
STUDY_ACTIONS = {
    "create": "create",
    "delete": "admin",
    "ask": "run",
    "add": "run",
    "best": "read",
    "diagnostics": "read",
    "trials": "read",
}
TRIAL_ACTIONS = {None: "read", "trajectory": "read", "tell": "run", "heartbeat": "run", "fail": "run"}
_JSON = "application/json"


class QueryError(Exception):
    """A query refused before it reaches the studies: ``status`` and ``code`` as over HTTP."""

    def __init__(self, status: int, code: str, detail: Any):
        super().__init__(detail)
        self.status, self.code, self.detail = status, code, detail


# How long closing waits for the asks still being computed to be answered.
CLOSE_WAIT_SECONDS = 30.0


def server_config(
    listen: list[str],
    connect: list[str],
    scouting: bool = False,
    config_file: str | os.PathLike | None = None,
) -> zenoh.Config:
    """The server's Zenoh configuration: a router listening on ``listen`` and joining ``connect``, laid over
    ``config_file`` (its user and password for the router it joins, TLS certificates, an access-control
    list of its own when workers connect to it directly: ``deploy/zenoh/README.md``)."""
    return session_config(
        "router", listen=listen, connect=connect, scouting=scouting, config_file=config_file
    )


def _json(value: BaseModel | list[BaseModel]) -> tuple[bytes, str]:
    if isinstance(value, list):
        return json.dumps([v.model_dump(mode="json", by_alias=True) for v in value]).encode(), _JSON
    return value.model_dump_json(by_alias=True).encode(), _JSON


def _parse(model: type[BaseModel], payload: bytes, default: BaseModel | None = None) -> Any:
    if not payload and default is not None:
        return default
    return model.model_validate_json(payload)


def error_body(error: Exception) -> bytes:
    """The payload of the error reply for an exception: ``{detail, code, status}``, and ``retry_after`` (the
    seconds of HTTP's Retry-After) for a 429."""
    status, code, detail = error_reply(error)
    body: dict[str, Any] = {"detail": detail, "code": code, "status": status}
    if isinstance(error, Overloaded):
        body["retry_after"] = error.retry_after
    return json.dumps(body).encode()


def credentials(query: zenoh.Query) -> str | None:
    """The query's attachment as text (``Bearer <token>``), or None; one that is not UTF-8 is refused."""
    attachment = query.attachment
    if attachment is None:
        return None
    try:
        return attachment.to_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise Unauthorized("the query's attachment must be the UTF-8 text 'Bearer <token>'") from None


def error_reply(error: Exception) -> tuple[int, str, Any]:
    """(status, code, detail) of the error reply for an exception, the same as the HTTP transport's."""
    if isinstance(error, QueryError | WireError):
        return error.status, error.code, error.detail
    refused = request_error(error)
    if refused is not None:
        return refused
    if isinstance(error, ValidationError):
        errors = error.errors()
        if any(e.get("type") == "json_invalid" for e in errors):
            return 400, "bad_request", f"the payload is not JSON: {errors[0].get('msg', '')}"
        # Field, reason and type only: echoing the input back could be large, or not JSON at all (NaN).
        detail = [
            {"loc": ["body", *e.get("loc", ())], "msg": e.get("msg", ""), "type": e.get("type", "")}
            for e in errors
        ]
        return 422, "invalid", detail
    return 500, "internal", f"internal error ({type(error).__name__})"


class _Deferred:
    """A reply that is not ready yet: ``future`` (a ``Studies.ask_future``) resolves to a trial record, and
    ``finish(record)`` makes the reply's (payload, encoding) from it."""

    def __init__(self, future: Future, finish: Callable[[Any], tuple[bytes, str]]):
        self.future, self.finish = future, finish


class ZenohBridge:
    """The studies served over one Zenoh session (see the module docstring for the key space).

    Parameters
    ----------
    studies
        The server's studies, shared with the HTTP transport.
    session
        An open Zenoh session; :meth:`close` closes it.
    threads
        Size of the pool that answers queries.
    authenticator
        Checks every query's token (its attachment) and role; None or one without tokens: no authentication.
    """

    def __init__(
        self,
        studies: Studies,
        session: zenoh.Session,
        threads: int = 32,
        authenticator: Authenticator | None = None,
    ):
        self.studies, self.session = studies, session
        self.authenticator = authenticator or Authenticator.open()
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="mboa-zenoh")
        # Worker departures are handled one at a time, apart from queries, so none waits behind an ask.
        self._departures = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mboa-zenoh-liveliness")
        self._lock = threading.Lock()
        self._gone: dict[tuple[str, str], float] = {}  # (study, worker) -> when its token went
        self._asking: set[Future] = set()  # the futures of asks whose queries wait for them
        self._closed = False
        self._queryable = session.declare_queryable(f"{STUDIES}/**", self._on_query)
        self._workers = session.liveliness().declare_subscriber(
            f"{WORKERS}/**", self._on_worker_token, history=True
        )
        self._token = session.liveliness().declare_token(f"{SERVERS}/{session.zid()}")

    @classmethod
    def open(
        cls,
        studies: Studies,
        listen: list[str],
        connect: list[str] = (),
        scouting: bool = False,
        authenticator: Authenticator | None = None,
        config_file: str | os.PathLike | None = None,
    ) -> ZenohBridge:
        """Open the server's Zenoh session (raises ``zenoh.ZError`` when it cannot listen or connect, or
        ``config_file`` is not a Zenoh configuration)."""
        config = server_config(list(listen), list(connect), scouting, config_file)
        return cls(studies, zenoh.open(config), authenticator=authenticator)

    def close(self) -> None:
        """Stop answering: no new queries, the ones in progress answered (asks being computed waited for up
        to ``CLOSE_WAIT_SECONDS``), then the session closed."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._token.undeclare()
        self._queryable.undeclare()
        self._workers.undeclare()
        self._pool.shutdown(wait=True)
        with self._lock:
            asking = list(self._asking)
        wait_futures(asking, timeout=CLOSE_WAIT_SECONDS)
        self._departures.shutdown(wait=True)
        self.session.close()

    # -- queries -------------------------------------------------------------------------------------------
    def _on_query(self, query: zenoh.Query) -> None:
        arrived = self.studies.clock()  # before any queue or lock: a tell or heartbeat counts from here
        try:
            self._pool.submit(self._answer, query, arrived)
        except RuntimeError:  # the pool is shut down: the server is stopping
            self._send_error(query, 503, "unavailable", "the server is shutting down")
            query.drop()

    def _answer(self, query: zenoh.Query, arrived: float) -> None:
        try:
            result = self._dispatch(query, arrived)
        except Exception as error:
            self._refuse(query, error)
            query.drop()
            return
        if isinstance(result, _Deferred):
            self._answer_when_done(query, result)
            return
        self._reply(query, *result)
        query.drop()

    def _answer_when_done(self, query: zenoh.Query, deferred: _Deferred) -> None:
        """Answer ``query`` once its ask's future is done, from this pool (or, while closing, the thread
        that completed the future), holding no thread meanwhile."""
        with self._lock:
            self._asking.add(deferred.future)

        def finish() -> None:
            try:
                payload, encoding = deferred.finish(deferred.future.result())
            except Exception as error:
                self._refuse(query, error)
            else:
                self._reply(query, payload, encoding)
            finally:
                query.drop()
                with self._lock:
                    self._asking.discard(deferred.future)

        def done(_: Future) -> None:
            try:
                self._pool.submit(finish)
            except RuntimeError:  # shutting down: the pool takes no more work
                finish()

        deferred.future.add_done_callback(done)

    def _reply(self, query: zenoh.Query, payload: bytes, encoding: str) -> None:
        try:
            query.reply(query.key_expr, payload, encoding=encoding)
        except Exception as error:  # the querier is gone or timed out
            log.warning("could not reply to %s: %s", query.key_expr, error)

    def _refuse(self, query: zenoh.Query, error: Exception) -> None:
        status, _, _ = error_reply(error)
        if status == 500:
            log.error("query %s failed", query.key_expr, exc_info=error)
        try:
            query.reply_err(error_body(error), encoding=_JSON)
        except Exception as failure:
            log.warning("could not send the error reply to %s: %s", query.key_expr, failure)

    @staticmethod
    def _send_error(query: zenoh.Query, status: int, code: str, detail: Any) -> None:
        try:
            query.reply_err(encode_error(status, code, detail), encoding=_JSON)
        except Exception as error:
            log.warning("could not send the error reply to %s: %s", query.key_expr, error)

    def _dispatch(self, query: zenoh.Query, arrived: float) -> tuple[bytes, str] | _Deferred:
        # Who asks comes first: without a valid token, nothing about the key space is told.
        principal = self.authenticator.authenticate(credentials(query))
        key = str(query.key_expr)
        parts = key.split("/")[2:]
        if any("*" in part or part.startswith("$") for part in parts):
            raise QueryError(400, "bad_request", f"{key}: a query's key must be concrete, without wildcards")
        payload = b"" if query.payload is None else query.payload.to_bytes()
        if len(payload) > MAX_REQUEST_BYTES:
            raise QueryError(413, "too_large", f"payload over {MAX_REQUEST_BYTES} bytes")
        if not parts:
            self.authenticator.authorize(principal, "read")
            return _json(self.studies.summaries(lambda name: principal.allows("read", name)))
        name, rest = parts[0], parts[1:]
        if not is_study_name(name):
            raise QueryError(422, "invalid", f"invalid study name {name!r}")
        if not rest:
            self.authenticator.authorize(principal, "read", name)
            return _json(self.studies.view(name))
        if len(rest) == 1:
            return self._study_operation(principal, name, rest[0], payload, query)
        if rest[0] != "trials" or len(rest) > 3:
            raise QueryError(404, "not_found", f"{key}: no such operation")
        if not rest[1].isdigit():
            raise QueryError(422, "invalid", f"trial id {rest[1]!r} is not a non-negative integer")
        operation = rest[2] if len(rest) == 3 else None
        return self._trial_operation(principal, name, int(rest[1]), operation, payload, arrived)

    def _study_operation(
        self, principal: Principal, name: str, operation: str, payload: bytes, query: zenoh.Query
    ) -> tuple[bytes, str] | _Deferred:
        studies, authorize = self.studies, self.authenticator.authorize
        action = STUDY_ACTIONS.get(operation)
        if action is None:
            raise QueryError(404, "not_found", f"study operation {operation!r} does not exist")
        authorize(principal, action, name)
        if operation == "create":
            spec = _parse(StudySpec, payload)
            if spec.name != name:
                raise QueryError(422, "invalid", f"the spec's name {spec.name!r} is not the key's {name!r}")
            studies.create(spec)
            return _json(studies.view(name))
        if operation == "delete":
            return json.dumps({"deleted": name, "trials": studies.delete(name)}).encode(), _JSON
        if operation == "ask":
            request = _parse(AskRequest, payload, AskRequest())
            future = studies.ask_future(name, request.worker_id, request.lease_seconds, request.request_id)
            return _Deferred(future, lambda trial: self._created(name, request.worker_id, trial))
        if operation == "add":
            request = _parse(AddTrialRequest, payload)
            trial = studies.add_trial(
                name, request.theta, request.worker_id, request.lease_seconds, request.request_id
            )
            return self._created(name, request.worker_id, trial)
        if operation == "diagnostics":
            return _json(studies.diagnostics(name))
        if operation == "best":
            trial = studies.best(name)
            if trial is None:
                raise TrialNotFound(f"study {name!r} has no complete trial yet")
            return _json(trial_view(trial))
        state = query.parameters.get("state")  # operation == "trials"
        if state is not None and state not in TRIAL_STATES:
            raise QueryError(422, "invalid", f"state must be one of {', '.join(TRIAL_STATES)}")
        return _json([trial_view(t) for t in studies.trials(name, state)])

    def _created(self, name: str, worker_id: str, trial: Any) -> tuple[bytes, str]:
        """The reply to the ask or add that created ``trial``: with its secret. Failed at once when its
        worker's token went while it was computed."""
        self._fail_if_gone(name, worker_id)
        return _json(trial_view(trial, reveal_secret=True))

    def _trial_operation(
        self,
        principal: Principal,
        name: str,
        trial_id: int,
        operation: str | None,
        payload: bytes,
        arrived: float,
    ) -> tuple[bytes, str]:
        studies = self.studies
        action = TRIAL_ACTIONS.get(operation)
        if action is None:
            raise QueryError(404, "not_found", f"trial operation {operation!r} does not exist")
        self.authenticator.authorize(principal, action, name)
        if operation is None:
            return _json(trial_view(studies.trial(name, trial_id)))
        if operation == "tell":
            request = self._tell_request(name, payload)
            trial, _ = studies.tell(
                name, trial_id, request.return_, request.trajectory, request.secret, arrived=arrived
            )
            return _json(trial_view(trial))
        if operation == "heartbeat":
            request = _parse(HeartbeatRequest, payload, HeartbeatRequest())
            return _json(trial_view(studies.heartbeat(name, trial_id, request.secret, arrived=arrived)))
        if operation == "fail":
            request = _parse(FailRequest, payload, FailRequest())
            return _json(trial_view(studies.fail(name, trial_id, request.secret, request.reason)))
        stored = studies.trajectory(name, trial_id)  # operation == "trajectory"
        if stored is None:
            raise TrialNotFound(f"trial {trial_id} of study {name!r} has no trajectory")
        trajectory = Trajectory.from_arrays(stored.states, stored.actions, stored.rewards, stored.terminated)
        return encode_tell(None, trajectory), "application/octet-stream"

    def _tell_request(self, name: str, payload: bytes) -> TellRequest:
        """A tell's payload decoded, after the checks that need no decoding, in the order HTTP makes them: its
        size against what the study's episodes can need (413), then a binary tell's step count (from its
        header) against the study's episodes (422)."""
        limit = self.studies.max_tell_bytes(name)
        if len(payload) > limit:
            kind = "binary" if is_binary(payload) else "JSON"
            raise TooLarge(f"a {kind} tell of {len(payload)} bytes; this study's tells need at most {limit}")
        if is_binary(payload):
            self.studies.check_tell_steps(name, header_steps(read_header(payload)))
            return decode_tell(payload)
        return _parse(TellRequest, payload)

    # -- liveliness ----------------------------------------------------------------------------------------
    def _on_worker_token(self, sample: zenoh.Sample) -> None:
        worker = parse_worker_token_key(str(sample.key_expr))
        if worker is None:
            return
        with self._lock:
            if sample.kind != zenoh.SampleKind.DELETE:
                self._gone.pop(worker, None)
                return
            now = time.monotonic()
            self._gone = {w: t for w, t in self._gone.items() if now - t < 600.0}
            self._gone[worker] = now
            if self._closed:
                return
        self._departures.submit(self._fail_worker, *worker)

    def _fail_if_gone(self, study: str, worker_id: str) -> None:
        """An ask or add that completed after its worker's token went: fail it like the others."""
        with self._lock:
            gone = (study, worker_id) in self._gone
        if gone:
            self._fail_worker(study, worker_id)

    def _fail_worker(self, study: str, worker_id: str) -> None:
        try:
            failed = self.studies.fail_worker(study, worker_id)
        except StudyNotFound:
            return
        except Exception:
            log.exception("failing the trials of worker %s of study %s", worker_id, study)
            return
        if failed:
            log.warning(
                "worker %s of study %s is gone: trial(s) %s failed, their thetas will be asked again",
                worker_id,
                study,
                ", ".join(str(t.id) for t in failed),
            )
