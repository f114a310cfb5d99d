"""The client over HTTP: ``Client(url).create_study(spec)`` and the transport it uses.

``Client`` is a :class:`~mboa.client.study.ServiceClient` on an :class:`HTTPTransport`; the ``Study`` it
returns is the transport-agnostic one. A refused connection is retried (the request was never sent) until
``retry_seconds`` have passed, saying that it waits; a connection lost mid-request is retried only for
requests that are safe to repeat. When it gives up, the error is a :class:`ServiceUnavailableError` that
is also an ``httpx.TransportError``.
"""

from __future__ import annotations

from typing import Any

import httpx
from pydantic import BaseModel

from mboa.client.study import (
    NOT_IDEMPOTENT,
    Operation,
    Retrying,
    ServiceClient,
    ServiceError,
    ServiceTimeoutError,
    ServiceUnavailableError,
    Study,
    StudyFinishedError,
    raise_for_error,
    token_from_environment,
)
from mboa.client.wire import decode_trajectory, encode_tell

BINARY = "application/octet-stream"

__all__ = [
    "Client",
    "HTTPTransport",
    "ServiceError",
    "ServiceTimeoutError",
    "ServiceUnavailableError",
    "Study",
    "StudyFinishedError",
]

# operation -> (method, path under the base URL)
ROUTES: dict[str, tuple[str, str]] = {
    "list": ("GET", "/v1/studies"),
    "create": ("POST", "/v1/studies"),
    "delete": ("DELETE", "/v1/studies/{name}"),
    "get": ("GET", "/v1/studies/{name}"),
    "ask": ("POST", "/v1/studies/{name}/ask"),
    "add": ("POST", "/v1/studies/{name}/trials"),
    "best": ("GET", "/v1/studies/{name}/best"),
    "diagnostics": ("GET", "/v1/studies/{name}/diagnostics"),
    "trials": ("GET", "/v1/studies/{name}/trials"),
    "trial": ("GET", "/v1/studies/{name}/trials/{trial_id}"),
    "tell": ("POST", "/v1/studies/{name}/trials/{trial_id}/tell"),
    "heartbeat": ("POST", "/v1/studies/{name}/trials/{trial_id}/heartbeat"),
    "fail": ("POST", "/v1/studies/{name}/trials/{trial_id}/fail"),
    "trajectory": ("GET", "/v1/studies/{name}/trials/{trial_id}/trajectory"),
}


class HTTPUnavailableError(ServiceUnavailableError, httpx.TransportError):
    """No reply over HTTP (also an ``httpx.TransportError``, as the HTTP client raised before)."""


class HTTPTimeoutError(ServiceTimeoutError, httpx.TransportError):
    """No reply over HTTP within the timeout."""


class HTTPTransport:
    """Operations as HTTP requests on ``url`` (routes under ``/v1``, JSON bodies).

    Parameters
    ----------
    url
        The server's base URL, e.g. ``http://127.0.0.1:8080``.
    timeout
        Seconds to wait for a reply (an MBOA ask can take about a second, longer with many asks queued).
    retries
        At most this many retries of one request (None: as many as fit in ``retry_seconds``).
    retry_seconds
        How long one request keeps waiting for a server that cannot be reached.
    token
        The bearer token of a server with tokens configured (default: ``MBOA_TOKEN``, if set).
    """

    def __init__(
        self,
        url: str,
        timeout: float = 120.0,
        retries: int | None = None,
        retry_seconds: float = 120.0,
        token: str | None = None,
    ):
        self.endpoint = url.rstrip("/")
        self.timeout, self.retries, self.retry_seconds = timeout, retries, retry_seconds
        token = token_from_environment(token)
        headers = {} if token is None else {"Authorization": f"Bearer {token}"}
        self._http = httpx.Client(base_url=self.endpoint, timeout=timeout, headers=headers)

    def close(self) -> None:
        self._http.close()

    def request(
        self,
        operation: Operation,
        name: str | None = None,
        trial_id: int | None = None,
        body: BaseModel | None = None,
        *,
        state: str | None = None,
    ) -> Any:
        method, template = ROUTES[operation]
        path = template.format(name=name, trial_id=trial_id)
        params = {"state": state} if state else None
        idempotent = operation not in NOT_IDEMPOTENT
        if operation == "tell" and body.trajectory is not None:
            # A trajectory travels in the binary form (mboa.client.wire): 8 bytes a value, read without parsing.
            binary = encode_tell(body.return_, body.trajectory, body.secret)
            return self.send(method, path, content=binary, idempotent=idempotent)
        if operation == "trajectory":  # read in the binary form too, and decoded to the same Trajectory
            return self.send(method, path, accept_binary=True)
        json = None if body is None else body.model_dump(mode="json", by_alias=True)
        return self.send(method, path, json=json, params=params, idempotent=idempotent)

    def send(
        self,
        method: str,
        path: str,
        *,
        json: Any = None,
        params: dict | None = None,
        idempotent: bool = True,
        content: bytes | None = None,
        accept_binary: bool = False,
    ) -> Any:
        """One HTTP request with the retry rules of the module docstring; the decoded JSON reply. ``content``
        is a binary body (``application/octet-stream``) instead of ``json``; with ``accept_binary`` a binary
        reply (a trajectory) is decoded to its :class:`Trajectory`."""
        retrying = Retrying(self.endpoint, self.retry_seconds, self.retries)
        headers = {} if content is None else {"Content-Type": BINARY}
        if accept_binary:
            headers["Accept"] = f"{BINARY}, application/json;q=0.5"
        while True:
            try:
                response = self._http.request(
                    method, path, json=json, params=params, content=content, headers=headers
                )
                break
            except httpx.TimeoutException as error:
                if isinstance(error, httpx.ConnectTimeout | httpx.PoolTimeout):
                    self._wait(retrying, error, may_have_arrived=False)
                    continue
                raise HTTPTimeoutError(
                    self.endpoint, f"no reply to {method} {path} within {self.timeout} s", True
                ) from error
            except httpx.ConnectError as error:
                self._wait(retrying, error, may_have_arrived=False)
            except (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError) as error:
                if not idempotent:
                    raise HTTPUnavailableError(
                        self.endpoint, f"connection lost during {method} {path}: {error}", True
                    ) from error
                self._wait(retrying, error, may_have_arrived=True)
        retrying.succeeded()
        if response.status_code >= 400:
            try:
                reply = response.json()
                detail, code = reply.get("detail"), reply.get("code")
            except (ValueError, AttributeError):
                detail, code = response.text, None
            raise_for_error(response.status_code, code, detail)
        if accept_binary and response.headers.get("content-type", "").startswith(BINARY):
            return decode_trajectory(response.content)
        return response.json()

    def _wait(self, retrying: Retrying, error: Exception, may_have_arrived: bool) -> None:
        try:
            retrying.wait(f"{type(error).__name__}: {error}", may_have_arrived)
        except ServiceUnavailableError as gave_up:
            raise HTTPUnavailableError(gave_up.endpoint, gave_up.reason, may_have_arrived) from error


class Client(ServiceClient):
    """A connection to an MBOA server over HTTP.

    Parameters
    ----------
    url
        The server's base URL, e.g. ``http://127.0.0.1:8080``.
    timeout, retries, retry_seconds, token
        As for :class:`HTTPTransport`.
    """

    def __init__(
        self,
        url: str,
        timeout: float = 120.0,
        retries: int | None = None,
        retry_seconds: float = 120.0,
        token: str | None = None,
    ):
        super().__init__(
            HTTPTransport(url, timeout=timeout, retries=retries, retry_seconds=retry_seconds, token=token)
        )
        self.url = self.transport.endpoint

    def __enter__(self) -> Client:
        return self

    def health(self) -> dict:
        """The server's ``/healthz``, asked once (no waiting: it is how one checks whether it is up)."""
        response = self.transport._http.get("/healthz")
        response.raise_for_status()
        return response.json()

    def request(self, method: str, path: str, *, json: Any = None, idempotent: bool = True) -> Any:
        """A raw request on the server's HTTP API, with the same error and retry rules."""
        return self.transport.send(method, path, json=json, idempotent=idempotent)
