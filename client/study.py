"""The client's transport-agnostic half: ``ServiceClient`` and ``Study`` over a :class:`Transport`; errors.

Modelled on Optuna's study object: ``trial = study.ask()``, run it, ``study.tell(trial, ret, trajectory)``.
The transports (``mboa.client.http`` and ``mboa.client.zenoh_client``) turn an operation such as ``"tell"``
into a request and its reply back into JSON-like values; everything else is here, once. ``connect(address)``
picks the transport from the address.

Both transports behave alike on failure: an error reply raises :class:`ServiceError` (or
:class:`StudyFinishedError`) with the HTTP status; a server that cannot be reached is waited for, with a log
line saying so, for up to ``retry_seconds``; every request but a study's deletion is safe to repeat (a tell
is idempotent per trial, and every ask and add carries a request id, so a repeated one returns the same
trial) and is retried when a connection is lost; a reply that takes longer than ``timeout`` raises
:class:`ServiceTimeoutError`, which names the endpoint.

Trials have secrets: the reply to the ask that created a trial carries ``Trial.secret``, and its tell,
heartbeat and fail need it; pass the ``Trial`` itself (or the id and ``secret=``).
"""

from __future__ import annotations

import logging
import os
import re
import time
import uuid
from collections.abc import Callable
from typing import Any, Literal, NoReturn, Protocol

from pydantic import BaseModel

from mboa.client.schema import (
    AddTrialRequest,
    AskRequest,
    FailRequest,
    HeartbeatRequest,
    ModelDiagnostics,
    StudySpec,
    StudySummary,
    StudyView,
    TellRequest,
    Trajectory,
    Trial,
)

log = logging.getLogger("mboa.client")

Operation = Literal[
    "list",
    "create",
    "delete",
    "get",
    "ask",
    "add",
    "best",
    "diagnostics",
    "trials",
    "trial",
    "tell",
    "heartbeat",
    "fail",
    "trajectory",
]
# Operations that may not be repeated blindly: a delete sent again after its reply was lost would find no
# study and say 404, so a lost connection raises ServiceUnavailableError (may_have_arrived) instead. An ask
# or add carries a request id (a repeated one returns the same trial) and everything else is idempotent.
NOT_IDEMPOTENT: frozenset[str] = frozenset({"delete"})


def token_from_environment(token: str | None) -> str | None:
    """The bearer token to send: ``token``, or else the ``MBOA_TOKEN`` environment variable, or None."""
    return token if token is not None else (os.environ.get("MBOA_TOKEN") or None)


def address_from_environment(address: str | None) -> str | None:
    """The server to connect to: ``address``, or else the ``MBOA_URL`` environment variable (an http:// URL
    or a Zenoh endpoint, as :func:`connect` takes), or None."""
    return address if address is not None else (os.environ.get("MBOA_URL", "").strip() or None)


def new_request_id() -> str:
    """A random request id for one ask (a uuid4 in hex)."""
    return uuid.uuid4().hex


class ServiceError(Exception):
    """The service answered with an error; ``status`` is the HTTP status, ``detail`` its explanation."""

    def __init__(self, status: int, detail: Any, code: str | None = None):
        super().__init__(f"HTTP {status}: {detail}")
        self.status, self.detail, self.code = status, detail, code


class StudyFinishedError(ServiceError):
    """The study has reached its max_trials: there is nothing more to ask."""


class ServiceUnavailableError(ConnectionError):
    """No reply from the server at ``endpoint``: it could not be reached, or the connection was lost.

    ``may_have_arrived`` is true when the request may have reached the server (a lost connection, a timeout)
    and false when it certainly did not (nothing could connect).
    """

    def __init__(self, endpoint: str, message: str, may_have_arrived: bool):
        super().__init__(f"{endpoint}: {message}")
        self.endpoint, self.reason, self.may_have_arrived = endpoint, message, may_have_arrived


class ServiceTimeoutError(ServiceUnavailableError, TimeoutError):
    """The server at ``endpoint`` did not reply within the client's timeout."""


def raise_for_error(status: int, code: str | None, detail: Any) -> NoReturn:
    """Raise the exception for an error reply, the same for every transport."""
    if code == "study_finished":
        raise StudyFinishedError(status, detail, code)
    raise ServiceError(status, detail, code)


class Retrying:
    """Backoff between the attempts of one request at a server that cannot be reached, saying it waits.

    Parameters
    ----------
    endpoint
        Where the server is (for the log lines and the error).
    retry_seconds
        How long to keep trying before giving up.
    retries
        At most this many retries (None: as many as fit in ``retry_seconds``).
    """

    def __init__(self, endpoint: str, retry_seconds: float, retries: int | None = None):
        self.endpoint, self.retry_seconds, self.retries = endpoint, retry_seconds, retries
        self.attempt = 0
        self._first_failure: float | None = None
        self._last_report = 0.0

    def wait(self, reason: str, may_have_arrived: bool, sleep: Callable[[float], Any] = time.sleep) -> None:
        """Sleep before the next attempt, or raise :class:`ServiceUnavailableError` when out of patience.

        ``sleep(seconds)`` may return early, when what was waited for has happened.
        """
        now = time.monotonic()
        if self._first_failure is None:
            self._first_failure = now
        waited = now - self._first_failure
        out_of_retries = self.retries is not None and self.attempt >= self.retries
        if out_of_retries or waited >= self.retry_seconds:
            raise ServiceUnavailableError(
                self.endpoint, f"{reason} (gave up after {waited:.1f} s)", may_have_arrived
            )
        if now - self._last_report >= 10.0:
            log.warning("waiting for the MBOA server at %s: %s", self.endpoint, reason)
            self._last_report = now
        self.attempt += 1
        sleep(min(0.1 * 2 ** min(self.attempt, 10), 1.0, max(self.retry_seconds - waited, 0.0)))

    def succeeded(self) -> None:
        """Say so when the server answers after this request had to wait for it."""
        if self._first_failure is not None:
            log.warning(
                "the MBOA server at %s answers again after %.1f s",
                self.endpoint,
                time.monotonic() - self._first_failure,
            )


class Transport(Protocol):
    """How requests reach a server: one ``request`` per operation of the service."""

    endpoint: str

    def request(
        self,
        operation: Operation,
        name: str | None = None,
        trial_id: int | None = None,
        body: BaseModel | None = None,
        *,
        state: str | None = None,
    ) -> Any:
        """Send one operation and return its reply (JSON-like values, or a Trajectory for ``trajectory``).

        Raises :class:`ServiceError` for an error reply and :class:`ServiceUnavailableError` when there
        is no reply.
        """
        ...

    def close(self) -> None: ...


class ServiceClient:
    """A connection to an MBOA server over some transport: create or load studies.

    Parameters
    ----------
    transport
        The HTTP or Zenoh transport (see :func:`connect`).
    """

    def __init__(self, transport: Transport):
        self.transport = transport

    @property
    def endpoint(self) -> str:
        return self.transport.endpoint

    def close(self) -> None:
        self.transport.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def create_study(self, spec: StudySpec | dict) -> Study:
        """Create a study, or load it if one with the same spec exists (a different spec is an error)."""
        spec = spec if isinstance(spec, StudySpec) else StudySpec.model_validate(spec)
        view = StudyView.model_validate(self.transport.request("create", spec.name, body=spec))
        return Study(self, view.spec)

    def get_study(self, name: str) -> Study:
        view = StudyView.model_validate(self.transport.request("get", name))
        return Study(self, view.spec)

    def studies(self) -> list[StudySummary]:
        return [StudySummary.model_validate(s) for s in self.transport.request("list")]

    def delete_study(self, name: str) -> int:
        """Delete a study with all its trials and trajectories (an admin token's action); the name can then
        be created again, with any spec. Returns how many trials it had.

        Raises :class:`ServiceError`: status 404 when there is no such study, 403 for a token that is not an
        admin's. Not retried once it may have arrived (a retry would find nothing): a lost reply raises
        :class:`ServiceUnavailableError` with ``may_have_arrived``."""
        return int(self.transport.request("delete", name)["trials"])


def _trial_id(trial: Trial | int) -> int:
    return trial if isinstance(trial, int) else trial.id


def _secret(trial: Trial | int, secret: str | None) -> str | None:
    return secret if secret is not None or isinstance(trial, int) else trial.secret


class Study:
    """One study on the server: ``ask`` a trial, ``tell`` its result; the same over HTTP and Zenoh."""

    def __init__(self, client: ServiceClient, spec: StudySpec):
        self.client, self.spec, self.name = client, spec, spec.name

    def _request(self, operation: Operation, trial_id: int | None = None, body=None, **options) -> Any:
        return self.client.transport.request(operation, self.name, trial_id, body, **options)

    def ask(
        self, worker_id: str = "anonymous", lease_seconds: float = 60.0, request_id: str | None = None
    ) -> Trial:
        """A new running trial with the next theta (its ``secret`` is what tell, heartbeat and fail need);
        raises StudyFinishedError when the budget is spent. The ask carries ``request_id`` (a new random one
        when None), so a retry after a lost reply gets the same trial."""
        body = AskRequest(
            worker_id=worker_id, lease_seconds=lease_seconds, request_id=request_id or new_request_id()
        )
        return Trial.model_validate(self._request("ask", body=body))

    def add_trial(
        self, theta, worker_id: str = "anonymous", lease_seconds: float = 60.0, request_id: str | None = None
    ) -> Trial:
        """A running trial with a theta of your choosing, to be told like any other."""
        body = AddTrialRequest(
            theta=[float(v) for v in theta],
            worker_id=worker_id,
            lease_seconds=lease_seconds,
            request_id=request_id or new_request_id(),
        )
        return Trial.model_validate(self._request("add", body=body))

    def tell(
        self,
        trial: Trial | int,
        ret: float,
        trajectory: Trajectory | dict | None = None,
        *,
        secret: str | None = None,
    ) -> Trial:
        """Complete a trial with its return and trajectory (safe to retry)."""
        if isinstance(trajectory, dict):
            trajectory = Trajectory.model_validate(trajectory)
        body = TellRequest(return_=ret, trajectory=trajectory, secret=_secret(trial, secret))
        return Trial.model_validate(self._request("tell", _trial_id(trial), body))

    def heartbeat(self, trial: Trial | int, *, secret: str | None = None) -> Trial:
        """Extend a running trial's lease by its lease length."""
        body = HeartbeatRequest(secret=_secret(trial, secret))
        return Trial.model_validate(self._request("heartbeat", _trial_id(trial), body))

    def fail(self, trial: Trial | int, reason: str = "", *, secret: str | None = None) -> Trial:
        """Give a running trial up; its theta will be asked again."""
        body = FailRequest(reason=reason[:4096], secret=_secret(trial, secret))
        return Trial.model_validate(self._request("fail", _trial_id(trial), body))

    def trials(self, state: str | None = None) -> list[Trial]:
        return [Trial.model_validate(t) for t in self._request("trials", state=state)]

    def trial(self, trial: Trial | int) -> Trial:
        return Trial.model_validate(self._request("trial", _trial_id(trial)))

    def trajectory(self, trial: Trial | int) -> Trajectory:
        return Trajectory.model_validate(self._request("trajectory", _trial_id(trial)))

    def best(self) -> Trial | None:
        """The complete trial with the highest return, or None while none is complete."""
        try:
            return Trial.model_validate(self._request("best"))
        except ServiceError as error:
            if error.status == 404:
                return None
            raise

    def summary(self) -> StudyView:
        """Counts, the best return so far and the spec."""
        return StudyView.model_validate(self._request("get"))

    def diagnostics(self) -> ModelDiagnostics:
        """How well the study's learned model fits its episodes, and whether the GP uses it (beta)."""
        return ModelDiagnostics.model_validate(self._request("diagnostics"))


_ZENOH_ENDPOINT = re.compile(r"^[a-z][a-z0-9+-]*/\S+$")


def connect(address: str, **options: Any) -> ServiceClient:
    """A client for the server at ``address``: HTTP for ``http://`` or ``https://`` URLs, Zenoh for an
    endpoint such as ``tcp/127.0.0.1:7447``. ``options`` go to the client (``token``, ``timeout``,
    ``retry_seconds``); without ``token`` the ``MBOA_TOKEN`` environment variable is used, if set.
    """
    if address.startswith(("http://", "https://")):
        from mboa.client.http import Client

        return Client(address, **options)
    if _ZENOH_ENDPOINT.match(address):
        from mboa.client.zenoh_client import ZenohClient

        return ZenohClient(address, **options)
    raise ValueError(
        f"cannot tell the transport of {address!r}: give an http:// or https:// URL, "
        "or a Zenoh endpoint such as tcp/127.0.0.1:7447"
    )
