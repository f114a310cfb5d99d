"""The client over Zenoh: ``ZenohClient("tcp/127.0.0.1:7447")``, the same ``Study`` API as over HTTP.

A :class:`ZenohTransport` opens a Zenoh session in client mode connected to the endpoint (multicast
scouting off) and sends every operation as a query on the key space of :mod:`mboa.client.wire`; tells go in
the binary trajectory form, everything else as the JSON of the HTTP API. It declares a liveliness token
``mboa/workers/{study}/{worker_id}`` for every worker id it asks for, so that the server fails that
worker's running trials as soon as the session is gone (process killed, network lost for a lease).

It also watches the servers' tokens ``mboa/servers/*``: with no server present, a request waits for one
(saying so) instead of being sent, so that an ask is only ever sent to a server that is there.

Security: every query carries the attachment ``Bearer <token>`` (the token given, or ``MBOA_TOKEN``), which
the server checks as the HTTP ``Authorization`` header; ``config_file`` is a Zenoh JSON5 configuration
(the user and password of the router, its CA certificate for a ``tls/`` endpoint: see
``deploy/zenoh/README.md``) that MBOA's own settings (mode, endpoints, lease) are laid over.

Retries: every request is safe to send again (a tell is idempotent per trial, and an ask or add carries a
request id: a repeated one returns the same trial), and is sent again after a lost reply. A read, tell,
heartbeat or fail never waits behind a computation, so one without a reply for ``attempt_seconds`` is taken
as lost; an ask or add (which may wait behind others' asks) waits ``timeout``. An ask without a request id
(sent by hand, not through :class:`Study`) is never sent twice, nor is a delete (sent again, it would find no
study): a lost reply raises :class:`ServiceUnavailableError` with ``may_have_arrived=True``.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
from typing import Any

import zenoh
from pydantic import BaseModel

from mboa.client.schema import AddTrialRequest, AskRequest, TellRequest
from mboa.client.study import (
    NOT_IDEMPOTENT,
    Operation,
    Retrying,
    ServiceClient,
    ServiceError,
    ServiceTimeoutError,
    ServiceUnavailableError,
    raise_for_error,
    token_from_environment,
)
from mboa.client.wire import (
    SERVERS,
    STUDIES,
    decode_error,
    decode_trajectory,
    encode_tell,
    is_study_name,
    study_key,
    worker_token_key,
)

log = logging.getLogger("mboa.client.zenoh")

# A link is declared dead after LEASE_MS without a message from its other end; every node sends a
# keep-alive each LEASE_MS / KEEP_ALIVE when it has nothing else to send (see mboa.service.zenoh_bridge).
LEASE_MS = 1000
KEEP_ALIVE = 4


def session_config(
    mode: str,
    listen: list[str] | tuple[str, ...] = (),
    connect: list[str] | tuple[str, ...] = (),
    scouting: bool = False,
    config_file: str | os.PathLike | None = None,
) -> zenoh.Config:
    """A Zenoh configuration for MBOA: the given mode and endpoints, the 1 s lease, no multicast scouting
    unless asked for, and reconnection attempts every 0.25-1 s.

    ``config_file`` (a Zenoh JSON5, JSON or YAML configuration) is read first and these settings are laid
    over it: it is where user/password authentication (``transport/auth/usrpwd``), TLS certificates
    (``transport/link/tls``) and anything else of Zenoh's go. Raises ``zenoh.ZError`` naming the file when
    it cannot be read or is not a valid Zenoh configuration.
    """
    if config_file is None:
        config = zenoh.Config()
    else:
        try:
            config = zenoh.Config.from_file(os.fspath(config_file))
        except zenoh.ZError as error:
            raise zenoh.ZError(f"Zenoh configuration file {os.fspath(config_file)!r}: {error}") from None
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(scouting))
    config.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    config.insert_json5("transport/link/tx/keep_alive", str(KEEP_ALIVE))
    config.insert_json5(
        "connect/retry",
        json.dumps({"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}),
    )
    return config


def _refusal_hint(endpoint: str) -> str:
    """Why a session may not open although something listens there: Zenoh says only "Unable to connect"
    both when nothing listens and when the router refuses the session (a wrong user or password, a TLS
    certificate this client does not trust), so a TCP connection to the endpoint tells the two apart."""
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    protocol, _, address = locator.partition("/")
    host, _, port = address.rpartition(":")
    if protocol not in ("tcp", "tls") or not port.isdigit():
        return ""
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
            pass
    except OSError:
        return ""
    return (
        f" (something accepts connections at {address}, but the Zenoh session was refused: check the "
        "user and password, and for tls/ the CA certificate, of the Zenoh configuration file)"
    )


# Operations that may wait behind other clients' computations on the server: an attempt waits ``timeout``.
_SLOW = frozenset({"ask", "add"})


class ZenohTransport:
    """Operations as Zenoh queries to the server(s) reachable through ``endpoint``.

    Parameters
    ----------
    endpoint
        A Zenoh endpoint of the server (or of a router it is connected to), e.g. ``tcp/127.0.0.1:7447``
        or ``tls/mboa.example.org:7447``.
    timeout
        Seconds to wait for a reply.
    retries
        At most this many retries of one request (None: as many as fit in ``retry_seconds``).
    retry_seconds
        How long one request (and opening the session) keeps waiting for a server that cannot be reached.
    attempt_seconds
        How long one attempt of a read, tell, heartbeat or fail waits for its reply before it is sent
        again: such requests never wait behind a computation on the server, so a longer silence means the
        query or its reply was lost (seen once when a query was sent just as a restarted server came
        back). An ask or add, which can wait behind others, waits ``timeout``.
    token
        The bearer token sent with every query (default: the ``MBOA_TOKEN`` environment variable, if set).
    config_file
        A Zenoh configuration file (user/password, TLS) under MBOA's own settings (:func:`session_config`).
    """

    def __init__(
        self,
        endpoint: str,
        timeout: float = 120.0,
        retries: int | None = None,
        retry_seconds: float = 120.0,
        attempt_seconds: float = 15.0,
        token: str | None = None,
        config_file: str | os.PathLike | None = None,
    ):
        self.endpoint = endpoint
        self.timeout, self.retries, self.retry_seconds = timeout, retries, retry_seconds
        self.attempt_seconds = attempt_seconds
        token = token_from_environment(token)
        self._attachment = None if token is None else f"Bearer {token}"
        self._config_file = config_file
        self._lock = threading.Lock()
        self._servers: set[str] = set()
        self._server_present = threading.Event()
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._session = self._open()
        self._server_watch = self._session.liveliness().declare_subscriber(
            f"{SERVERS}/*", self._on_server_token, history=True
        )
        # The tokens already there arrive within milliseconds; the first request need not wait for them.
        self._server_present.wait(1.0)

    def _open(self) -> zenoh.Session:
        # A configuration file that cannot be read is no outage to wait for: its ZError is raised at once.
        config = session_config("client", connect=[self.endpoint], config_file=self._config_file)
        retrying = Retrying(self.endpoint, self.retry_seconds, self.retries)
        while True:
            try:
                session = zenoh.open(config)
                retrying.succeeded()
                return session
            except zenoh.ZError as error:
                retrying.wait(
                    f"cannot open a Zenoh session: {error}{_refusal_hint(self.endpoint)}",
                    may_have_arrived=False,
                )
                config = session_config("client", connect=[self.endpoint], config_file=self._config_file)

    def _on_server_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._servers.add(key)
            else:
                self._servers.discard(key)
            if self._servers:
                self._server_present.set()
            else:
                self._server_present.clear()

    def declare_worker(self, study: str, worker_id: str) -> None:
        """Hold the liveliness token of ``worker_id`` on ``study`` until this transport is closed, or the study
        answers an ask of it with ``study_finished``."""
        key = worker_token_key(study, worker_id)
        with self._lock:
            if key not in self._tokens:
                self._tokens[key] = self._session.liveliness().declare_token(key)

    def release_worker(self, study: str, worker_id: str) -> None:
        """Undeclare the liveliness token of ``worker_id`` on ``study`` (its study is finished)."""
        with self._lock:
            token = self._tokens.pop(worker_token_key(study, worker_id), None)
        if token is not None:
            token.undeclare()

    def close(self) -> None:
        with self._lock:
            tokens, self._tokens = list(self._tokens.values()), {}
        for token in tokens:
            token.undeclare()
        self._server_watch.undeclare()
        self._session.close()

    # -- requests ------------------------------------------------------------------------------------------
    @staticmethod
    def _key(operation: Operation, name: str | None, trial_id: int | None) -> str:
        if operation == "list":
            return STUDIES
        if name is None or not is_study_name(name):
            # The same reply as the HTTP route's path validation, without sending a key that is not one.
            raise_for_error(422, "invalid", f"invalid study name {name!r}")
        if operation == "get":
            return study_key(name)
        if operation in ("create", "delete", "ask", "add", "best", "diagnostics", "trials"):
            return study_key(name, operation)
        return study_key(name, "trials", int(trial_id), *(() if operation == "trial" else (operation,)))

    @staticmethod
    def _payload(operation: Operation, body: BaseModel | None) -> tuple[bytes | None, str | None]:
        if body is None:
            return None, None
        if isinstance(body, TellRequest):
            return encode_tell(body.return_, body.trajectory, body.secret), "application/octet-stream"
        return body.model_dump_json(by_alias=True).encode(), "application/json"

    def request(
        self,
        operation: Operation,
        name: str | None = None,
        trial_id: int | None = None,
        body: BaseModel | None = None,
        *,
        state: str | None = None,
    ) -> Any:
        key = self._key(operation, name, trial_id)
        selector = f"{key}?state={state}" if state else key
        payload, encoding = self._payload(operation, body)
        if isinstance(body, AskRequest | AddTrialRequest) and name is not None:
            self.declare_worker(name, body.worker_id)
        slow = operation in _SLOW
        # An ask or add with a request id gets the same trial when sent again; one without is sent once.
        retryable = operation not in NOT_IDEMPOTENT and not (
            slow and getattr(body, "request_id", None) is None
        )
        timeout = self.timeout if slow else min(self.timeout, self.attempt_seconds)
        retrying = Retrying(self.endpoint, self.retry_seconds, self.retries)
        while True:
            if not self._server_present.is_set():
                retrying.wait(
                    "no MBOA server is reachable over Zenoh", may_have_arrived=False, sleep=self._await_server
                )
                continue
            started = time.monotonic()
            replies = list(
                self._session.get(
                    selector, payload=payload, encoding=encoding, attachment=self._attachment, timeout=timeout
                )
            )
            timed_out = time.monotonic() - started >= 0.95 * timeout
            if replies and not (retryable and timed_out and _is_timeout(replies[0])):
                break
            if timed_out and not retryable:
                raise ServiceTimeoutError(
                    self.endpoint, f"no reply to {selector} within {timeout} s", may_have_arrived=True
                )
            if timed_out:  # sent again (the same request), until retry_seconds
                try:
                    retrying.wait(f"no reply to {selector} within {timeout} s", may_have_arrived=True)
                except ServiceUnavailableError as gave_up:
                    raise ServiceTimeoutError(self.endpoint, gave_up.reason, may_have_arrived=True) from None
                continue
            if not retryable:
                raise ServiceUnavailableError(
                    self.endpoint, f"no reply to {selector}: the server went away", may_have_arrived=True
                )
            retrying.wait(f"no reply to {selector}", may_have_arrived=True)
        retrying.succeeded()
        reply = replies[0]
        if reply.err is not None:
            error = reply.err.payload.to_bytes()
            decoded = decode_error(error)
            if decoded is not None:
                if decoded[1] == "study_finished" and isinstance(body, AskRequest | AddTrialRequest):
                    # Nothing of this worker can run in the study again: its token would only be kept alive
                    # by this client and by every router, for as long as the client lives.
                    self.release_worker(name, body.worker_id)
                _raise_error_reply(error, decoded)
            text = error.decode(errors="replace")
            if text == "Timeout" or timed_out:
                raise ServiceTimeoutError(
                    self.endpoint, f"no reply to {selector} within {timeout} s", may_have_arrived=True
                )
            raise_for_error(502, "zenoh", f"Zenoh error reply to {selector}: {text}")
        data = reply.ok.payload.to_bytes()
        if operation == "trajectory":
            return decode_trajectory(data)
        return json.loads(data)

    def _await_server(self, seconds: float) -> None:
        self._server_present.wait(seconds)


def _raise_error_reply(payload: bytes, decoded: tuple[int, str | None, Any]) -> None:
    """Raise the ServiceError of an MBOA error reply; a 429's carries ``retry_after`` (seconds), as its
    HTTP reply's Retry-After header says."""
    try:
        raise_for_error(*decoded)
    except ServiceError as error:
        retry_after = json.loads(payload).get("retry_after")
        error.retry_after = retry_after if isinstance(retry_after, int | float) else None
        raise


def _is_timeout(reply: zenoh.Reply) -> bool:
    """Whether a reply is Zenoh's own error reply for a query that timed out (not the server's)."""
    return reply.err is not None and decode_error(reply.err.payload.to_bytes()) is None


class ZenohClient(ServiceClient):
    """A connection to an MBOA server over Zenoh.

    Parameters
    ----------
    endpoint
        E.g. ``tcp/127.0.0.1:7447`` (``mboa serve`` listens there by default), or the ``tls/`` endpoint of
        a secured router (``deploy/zenoh/README.md``).
    token
        The server's bearer token (default: the ``MBOA_TOKEN`` environment variable, if set).
    config_file
        A Zenoh configuration file: the router's user and password, its CA certificate.
    timeout, retries, retry_seconds, attempt_seconds
        As for :class:`ZenohTransport`.
    """

    def __init__(
        self,
        endpoint: str,
        token: str | None = None,
        config_file: str | os.PathLike | None = None,
        timeout: float = 120.0,
        retries: int | None = None,
        retry_seconds: float = 120.0,
        attempt_seconds: float = 15.0,
    ):
        super().__init__(
            ZenohTransport(
                endpoint,
                timeout=timeout,
                retries=retries,
                retry_seconds=retry_seconds,
                attempt_seconds=attempt_seconds,
                token=token,
                config_file=config_file,
            )
        )

    def __enter__(self) -> ZenohClient:
        return self
