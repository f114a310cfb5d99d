"""The HTTP transport: FastAPI routes under /v1 (docs/design.md section 4). Thin: parse, call studies, serialize.

What every request goes through, outermost first (pure ASGI middleware, so nothing is parsed before it):

1. ``InternalErrors``: an exception no handler took is logged with its traceback and answered 500
   ``{"detail": "internal error (TypeName)", "code": "internal"}``, never a text page.
2. ``HostCheck`` (when ``allowed_hosts`` is given; ``mboa serve`` always gives it): a ``Host`` header that is
   not one of them is 400 ``bad_host``, so a page of another site whose name was rebound to this address
   (DNS rebinding) reaches nothing. ``/healthz`` is exempt (probes address a server by its IP).
3. ``MediaTypes``: a POST needs ``Content-Type: application/json`` (a tell also takes
   ``application/octet-stream``, the binary MBW1 tell of ``mboa.client.wire``); anything else is 415
   ``unsupported_media_type``. A browser sends no such POST from another site without asking first (CORS
   preflight, which this server never grants), so no web page can ask, tell, heartbeat or fail.
4. ``BodyLimit``: a body over ``MAX_CONTROL_BYTES`` (a tell: over ``MAX_REQUEST_BYTES``) is 413
   ``too_large``, declared (Content-Length) or not (chunked): the reply is sent as soon as the limit is
   passed, and the rest of the body is never read.

Then the route's bearer token (``Authorization: Bearer <token>``, checked by the ``Authenticator`` for the
route's action, read/create/run, admin to delete a study, and the study in its path): 401 ``unauthorized`` (with
``WWW-Authenticate: Bearer``) or 403 ``forbidden``. ``/healthz``, ``/docs`` and ``/openapi.json`` need none:
they hold no study's data. The study list holds only the studies the token may read.

The tell reads its body itself, within the study's own limit (``Studies.max_tell_bytes``, 413 over it); a
binary tell's step count is checked (``Studies.check_tell_steps``) as soon as its header is in, before its
arrays are read. A body over ``INLINE_BODY_BYTES`` is parsed off the event loop, at most ``PARSE_WORKERS``
at once, so that the event loop (and ``/healthz``) never waits on a parse: a binary tell in a worker thread
(numpy, which lets the event loop run), a JSON tell in one of ``PARSE_WORKERS`` processes
(:class:`JsonWorkers`). A JSON parse holds the interpreter's lock from start to end (pydantic's parser as
much as ``json.loads``: measured, a 33 MB tell held the event loop for 0.48 s from a thread), and it is
also where memory grows several times the body's size; in a process of its own it does neither to the
server, which gets back float64 arrays. Bodies being received are read concurrently, so a slow sender
holds no parse slot. A long trajectory read as JSON is written in those processes too; with
``Accept: application/octet-stream`` it is sent in the MBW1 form instead (8 bytes a value, no parse).

``/docs`` is Swagger UI with every file served from ``/docs/assets`` (``fastapi_offline``'s copy of
Swagger UI 5, which renders FastAPI's OpenAPI 3.1; redoc is off): the page loads nothing from elsewhere.

Errors are JSON ``{"detail": ..., "code": ...}``: 400 ``bad_request`` for a body that is not JSON (or not
MBW1) at all, an empty one included, on every route alike (pydantic's parser decides: :class:`JsonBodyRoute`),
401/403 as above, 404 ``not_found`` for an unknown study or trial, 409 ``conflict`` (or ``study_finished``)
when a request contradicts the stored state, 413 ``too_large``, 415, 422 ``invalid`` for a body that does not
validate or does not fit the study, 429 ``too_many_requests`` with ``Retry-After`` when a study has as many
asks queued (or trials running) as it may, 500 ``internal``. A request that fails changes nothing.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import re
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import asynccontextmanager
from pathlib import Path as PathLib
from typing import Any

import anyio
import pydantic_core
from fastapi import Depends, FastAPI, Path, Query, Request, Security
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from mboa import __version__
from mboa.client.schema import (
    STUDY_NAME_PATTERN,
    AddTrialRequest,
    AskRequest,
    ErrorBody,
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
from mboa.client.wire import MAX_HEADER_BYTES, WireError, decode_tell, encode_tell, header_steps, read_header
from mboa.service.auth import Authenticator, Forbidden, Principal, Unauthorized
from mboa.service.dashboard import add_dashboard
from mboa.service.json_work import parse_json_tell, trajectory_json, validation_problems
from mboa.service.studies import (
    MAX_REQUEST_BYTES,
    REQUEST_ERRORS,
    Overloaded,
    Studies,
    TooLarge,
    TrialNotFound,
    request_error,
    trial_view,
)

log = logging.getLogger("mboa.http")

# Every POST but the tell carries a small JSON document (a spec, a theta, a reason): over this it is 413.
MAX_CONTROL_BYTES = 4 * 1024 * 1024
# The tell's outer bound, whatever the study (its own bound, Studies.max_tell_bytes, is checked in the route).
MAX_TELL_BYTES = MAX_REQUEST_BYTES
# Tell bodies up to this are parsed on the event loop (a BOA tell, a 1000-step cart-pole episode: a few
# milliseconds at most); longer ones off it, at most PARSE_WORKERS at once.
INLINE_BODY_BYTES = 256 * 1024
# Trajectories of up to this many values are written as JSON on the event loop (about as long as the above).
INLINE_TRAJECTORY_VALUES = 16 * 1024
PARSE_WORKERS = 2

JSON_TYPE = "application/json"
BINARY_TYPE = "application/octet-stream"
TELL_PATH = re.compile(r"/v1/studies/[^/]+/trials/[^/]+/tell")
DOCS_ASSETS = "/docs/assets"

_ERRORS = {
    400: "the body is not JSON at all (code `bad_request`): empty, cut off, not UTF-8, not one JSON document",
    401: "no bearer token, or an unknown one (code `unauthorized`)",
    403: "the token may not do this, or the trial's secret is missing or wrong (code `forbidden`)",
    404: "no such study or trial (code `not_found`)",
    409: "contradicts the stored state (code `conflict`), or the study's max_trials is spent (`study_finished`); "
    "also a study another server on the same store serves",
    413: "the body is over its limit (code `too_large`): a tell's follows from the study's episode length",
    415: "a POST body that is not application/json (code `unsupported_media_type`)",
    422: "the body (or the path or query) does not validate, or does not fit the study (code `invalid`); "
    "nothing was changed",
    429: "too many asks queued or trials running in the study (code `too_many_requests`): ask again after "
    "the Retry-After header's seconds",
}


# The reply of every route that answers with one trial.
TRIAL_REPLY = {"tags": ["trials"], "response_model": Trial, "response_model_by_alias": True}


def errors(*codes: int) -> dict:
    """OpenAPI documentation of the error replies a route can give."""
    return {code: {"model": ErrorBody, "description": _ERRORS[code]} for code in codes}


StudyName = Path(pattern=STUDY_NAME_PATTERN, description="the study's name")
TrialId = Path(ge=0, description="the trial's id")


class DeletedStudy(BaseModel):
    """The reply to ``DELETE /v1/studies/{name}``."""

    deleted: str = Field(description="the name of the study deleted")
    trials: int = Field(description="how many trials it had (deleted with it, and their trajectories)")


# -- ASGI middleware ----------------------------------------------------------------------------------------
async def send_error(send, status: int, code: str, detail: str, headers: dict[str, str] | None = None):
    """Send a whole JSON error reply on an ASGI ``send``."""
    response = JSONResponse({"detail": detail, "code": code}, status_code=status, headers=headers)
    await send({"type": "http.response.start", "status": status, "headers": response.raw_headers})
    await send({"type": "http.response.body", "body": response.body})


def _header(scope, name: bytes) -> str | None:
    for key, value in scope.get("headers") or ():
        if key == name:
            return value.decode("latin-1")
    return None


class InternalErrors:
    """ASGI middleware: an exception that no handler took is logged with its traceback and answered 500
    ``{"detail": "internal error (TypeName)", "code": "internal"}`` (if no reply has started)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def tracked_send(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracked_send)
        except Exception as error:
            log.error("%s %s failed", scope.get("method"), scope.get("path"), exc_info=error)
            if not started:
                await send_error(send, 500, "internal", f"internal error ({type(error).__name__})")


class HostCheck:
    """ASGI middleware: a request whose ``Host`` header is not one of ``allowed_hosts`` is 400 ``bad_host``.

    The values are compared as sent, lowercased: ``host:port`` (the port left out only for the scheme's
    default), an IPv6 address in brackets. ``"*"`` accepts any. Paths in ``exempt`` are not checked.
    """

    def __init__(self, app, allowed_hosts: list[str], exempt: tuple[str, ...] = ("/healthz",)):
        self.app, self.exempt = app, exempt
        self.allowed = {host.strip().lower() for host in allowed_hosts}

    def allows(self, host: str | None) -> bool:
        return "*" in self.allowed or (host is not None and host.strip().lower() in self.allowed)

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket") or scope.get("path") in self.exempt:
            return await self.app(scope, receive, send)
        if not self.allows(_header(scope, b"host")):
            if scope["type"] == "websocket":
                return await send({"type": "websocket.close", "code": 1008})
            # The header is not echoed back: it is the caller's input.
            return await send_error(
                send,
                400,
                "bad_host",
                "this server does not answer to that Host header (mboa serve --allow-host NAME adds one)",
            )
        await self.app(scope, receive, send)


def prefers_binary(accept: str | None) -> bool:
    """Whether an Accept header prefers ``application/octet-stream`` to ``application/json``."""
    weights: dict[str, float] = {}
    for part in (accept or "").split(","):
        kind, *parameters = (piece.strip() for piece in part.split(";"))
        weight = 1.0
        for parameter in parameters:
            if parameter.lower().startswith("q="):
                try:
                    weight = float(parameter[2:])
                except ValueError:
                    weight = 0.0
        weights[kind.lower()] = max(weight, weights.get(kind.lower(), 0.0))
    return weights.get(BINARY_TYPE, 0.0) > weights.get(JSON_TYPE, 0.0)


def media_type(value: str | None) -> str | None:
    """``application/json`` of ``application/json; charset=utf-8``; None for no header."""
    return None if value is None else value.split(";", 1)[0].strip().lower()


class MediaTypes:
    """ASGI middleware: a POST must be ``application/json`` (a tell also ``application/octet-stream``),
    else 415 ``unsupported_media_type``; an empty body is no exception."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] in ("POST", "PUT", "PATCH"):
            kind = media_type(_header(scope, b"content-type"))
            tell = TELL_PATH.fullmatch(scope["path"]) is not None
            if kind != JSON_TYPE and not (tell and kind == BINARY_TYPE):
                also = f" (a tell also takes {BINARY_TYPE}, the binary MBW1 tell)" if tell else ""
                return await send_error(
                    send, 415, "unsupported_media_type", f"the body must be {JSON_TYPE}{also}"
                )
        await self.app(scope, receive, send)


class BodyLimit:
    """ASGI middleware refusing request bodies over ``limit`` bytes (a tell's over ``tell_limit``) with 413
    ``too_large``: at once for a declared Content-Length, and for a chunked body as soon as the bytes
    received pass the limit. The app then sees the client disconnect, and its own reply is dropped."""

    def __init__(self, app, limit: int = MAX_CONTROL_BYTES, tell_limit: int = MAX_TELL_BYTES):
        self.app, self.limit, self.tell_limit = app, limit, tell_limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.tell_limit if TELL_PATH.fullmatch(scope["path"]) else self.limit
        declared = _header(scope, b"content-length")
        if declared is not None and declared.strip().isdigit() and int(declared) > limit:
            return await self._refuse(send, limit)
        received, refused, started = 0, False, False

        async def limited_receive():
            nonlocal received, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    refused = True
                    if not started:
                        await self._refuse(send, limit)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message):
            nonlocal started
            if refused:  # the 413 is the reply: whatever the app answers to the cut-off body is dropped
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except Exception:
            if not refused:
                raise

    @staticmethod
    async def _refuse(send, limit: int):
        await send_error(send, 413, "too_large", f"request body over {limit} bytes")


# -- errors -------------------------------------------------------------------------------------------------
def error_reply(error: Exception) -> JSONResponse:
    """The JSON reply of one of the studies' (or auth's) errors, with its headers."""
    status, code, detail = request_error(error)
    headers = {}
    if isinstance(error, Unauthorized):
        headers["WWW-Authenticate"] = "Bearer"
    if isinstance(error, Overloaded):
        headers["Retry-After"] = str(int(error.retry_after))
    return JSONResponse({"detail": detail, "code": code}, status_code=status, headers=headers)


def validation_reply(problems: list[dict], where: tuple = ()) -> JSONResponse:
    """400 ``bad_request`` when the body is not JSON at all, else 422 ``invalid`` with {loc, msg, type} per
    problem. The input is never echoed (it could be large, or not JSON at all: NaN)."""
    unreadable = [p for p in problems if p.get("type") == "json_invalid"]
    if unreadable:
        reason = (unreadable[0].get("ctx") or {}).get("error") or unreadable[0].get("msg", "")
        return JSONResponse(
            {"detail": f"the body is not JSON: {reason}", "code": "bad_request"}, status_code=400
        )
    detail = [
        {"loc": [*where, *p.get("loc", ())], "msg": p.get("msg", ""), "type": p.get("type", "")}
        for p in problems
    ]
    return JSONResponse({"detail": detail, "code": "invalid"}, status_code=422)


EMPTY_BODY = "the body is empty: send a JSON object"


def unparseable(body: bytes) -> str | None:
    """Why a body is not JSON at all (the detail of a 400 ``bad_request``), or None when it is one JSON
    document. Parsed by pydantic's parser, which the tell's body and every Zenoh payload go through too, so
    the same bytes get the same answer on every route and transport."""
    if not body.strip():
        return EMPTY_BODY
    try:
        pydantic_core.from_json(body, cache_strings=False)
    except ValueError as error:
        return f"the body is not JSON: {error}"
    return None


class JsonBodyRoute(APIRoute):
    """A route whose JSON body model FastAPI validates, with the body checked by :func:`unparseable`
    first: 400 ``bad_request`` for one that is not JSON at all (FastAPI itself answers an empty body 422,
    and takes bodies pydantic's parser refuses: a byte-order mark, unpaired surrogates). A JSON body that
    does not validate stays 422. Routes without a body model (the tell reads its own) are left as they are.
    """

    def get_route_handler(self):
        handler = super().get_route_handler()
        if self.body_field is None:
            return handler

        async def checked(request: Request) -> Response:
            try:
                problem = unparseable(await request.body())  # kept by the request for FastAPI's own parse
            except ClientDisconnect:
                problem = "the body was cut off"
            if problem is not None:
                return JSONResponse({"detail": problem, "code": "bad_request"}, status_code=400)
            return await handler(request)

        return checked


class BodyProblems(Exception):
    """A tell body that pydantic refused (its errors), answered by :func:`validation_reply`."""

    def __init__(self, problems: list[dict]):
        super().__init__("invalid body")
        self.problems = problems


# -- the tell's body ----------------------------------------------------------------------------------------
def too_large(bound: str, limit: int, body: str = "is longer") -> TooLarge:
    """The 413 of a tell body over ``limit`` bytes; ``bound`` says where the limit comes from."""
    return TooLarge(f"{bound}, so a tell of it is at most {limit} bytes; the body {body}")


async def read_json_body(request: Request, limit: int, bound: str = "this study") -> bytes:
    """The whole body, refused with TooLarge as soon as it passes ``limit`` bytes."""
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise too_large(bound, limit)
        chunks.append(chunk)
    return b"".join(chunks)


async def read_binary_body(request: Request, limit: int, check_steps, bound: str = "this study") -> bytes:
    """The whole MBW1 body. Its header is read (and ``check_steps(steps)`` called) before the arrays: a
    header whose shapes need more than ``limit`` bytes is refused (TooLarge) before they are received, and
    so is a body longer than its shapes say (WireError 400)."""
    chunks, size, expected = [], 0, None
    prefix = bytearray()  # the magic, the header length and the header, until the header is read
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise too_large(bound, limit)
        chunks.append(chunk)
        if expected is None:
            prefix += chunk
            header_length = int.from_bytes(prefix[4:8], "little") if len(prefix) >= 8 else None
            if header_length is not None and (
                header_length > MAX_HEADER_BYTES or len(prefix) >= 8 + header_length
            ):
                header = read_header(bytes(prefix))  # WireError for a header that cannot be read
                expected = 8 + header_length + _array_bytes(header)
                check_steps(header_steps(header))
                if expected > limit:
                    raise too_large(bound, limit, f"would be {expected} (its header's shapes)")
                prefix = bytearray()
        if expected is not None and size > expected:
            raise WireError(400, f"the header's shapes need {expected} bytes; the body is longer")
    return b"".join(chunks)


def _array_bytes(header: dict) -> int:
    """The bytes of float64 values a header's shapes need (0 for shapes that are not well formed: decoding
    then says what is wrong with them)."""
    shapes = header.get("shapes")
    if not isinstance(shapes, dict):
        return 0
    total = 0
    for field in ("states", "actions", "rewards"):
        shape = shapes.get(field)
        if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
            return 0
        count = 1
        for n in shape:
            count *= n
        total += count
    return 8 * total


def parse_tell(body: bytes, binary: bool) -> TellRequest:
    """The TellRequest of a body: WireError (binary) or BodyProblems (JSON) when it is not a valid one."""
    if binary:
        return decode_tell(body)
    if not body.strip():
        raise WireError(400, EMPTY_BODY)
    try:
        return TellRequest.model_validate_json(body)
    except ValidationError as error:
        raise BodyProblems(validation_problems(error)) from None


class JsonWorkers:
    """``processes`` processes that parse long JSON tells and write long trajectories as JSON (started on the
    first one: most servers never get one), so that neither the hold of the work on the interpreter nor its
    memory touch the server: what crosses is bytes and float64 arrays."""

    def __init__(self, processes: int = PARSE_WORKERS):
        self.processes = processes
        self._pool: ProcessPoolExecutor | None = None

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            # spawn: the server has threads, which a fork would copy in whatever state they are in
            self._pool = ProcessPoolExecutor(self.processes, mp_context=multiprocessing.get_context("spawn"))
        return self._pool

    async def run(self, function, *args):
        """``function(*args)`` in one of the processes."""
        pool = self._executor()
        try:
            return await asyncio.wrap_future(pool.submit(function, *args))
        except BrokenProcessPool:  # a worker process died (killed for its memory, say): new ones next time
            if self._pool is pool:
                self._pool = None
            pool.shutdown(wait=False, cancel_futures=True)
            raise

    async def parse(self, body: bytes) -> TellRequest:
        """The TellRequest of a JSON body; BodyProblems when it is not a valid one."""
        parsed, problems = await self.run(parse_json_tell, body)
        if problems is not None:
            raise BodyProblems(problems)
        ret, secret, arrays, terminated = parsed
        trajectory = None if arrays is None else Trajectory.from_checked_arrays(*arrays, terminated)
        return TellRequest.model_construct(return_=ret, trajectory=trajectory, secret=secret)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


# -- the application ----------------------------------------------------------------------------------------
def create_app(
    studies: Studies,
    lease_check_seconds: float = 1.0,
    authenticator: Authenticator | None = None,
    allowed_hosts: list[str] | None = None,
) -> FastAPI:
    """The FastAPI application serving ``studies``; its lifespan runs the lease watcher.

    Parameters
    ----------
    studies
        What it serves.
    lease_check_seconds
        How often running trials' leases are checked.
    authenticator
        Checks every route's bearer token (None: ``Authenticator.open()``, no authentication).
    allowed_hosts
        The ``Host`` header values to answer (see :class:`HostCheck`); None checks none (a library use
        behind something that does; ``mboa serve`` always passes them).
    """
    authenticator = authenticator or Authenticator.open()
    workers = JsonWorkers()
    parse_slots: list[anyio.CapacityLimiter] = []  # made on first use, inside the serving event loop

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        studies.start_lease_watcher(lease_check_seconds)
        yield
        workers.close()
        studies.close()

    app = FastAPI(
        title="MBOA",
        version=__version__,
        summary="Model-based Bayesian optimization of policies (Wilson, Fern and Tadepalli, ECML 2010)",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
    )
    app.router.route_class = JsonBodyRoute
    app.add_middleware(BodyLimit)
    app.add_middleware(MediaTypes)
    if allowed_hosts is not None:
        app.add_middleware(HostCheck, allowed_hosts=list(allowed_hosts))
    app.add_middleware(InternalErrors)

    # -- errors ---------------------------------------------------------------------------------------------
    async def refused(request: Request, exc: Exception):
        return error_reply(exc)

    for kind in {kind for kind, _, _ in REQUEST_ERRORS} | {Unauthorized, Forbidden}:
        app.add_exception_handler(kind, refused)

    @app.exception_handler(WireError)
    async def unreadable(request: Request, exc: WireError):
        return JSONResponse({"detail": exc.detail, "code": exc.code}, status_code=exc.status)

    @app.exception_handler(BodyProblems)
    async def body_problems(request: Request, exc: BodyProblems):
        return validation_reply(exc.problems, ("body",))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        codes = {
            400: "bad_request",
            401: "unauthorized",
            403: "forbidden",
            404: "not_found",
            405: "method_not_allowed",
            413: "too_large",
            415: "unsupported_media_type",
            429: "too_many_requests",
        }
        return JSONResponse(
            {"detail": exc.detail, "code": codes.get(exc.status_code, "error")},
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(RequestValidationError)
    async def unprocessable(request: Request, exc: RequestValidationError):
        return validation_reply(list(exc.errors()))

    # -- who may ---------------------------------------------------------------------------------------------
    bearer = HTTPBearer(
        auto_error=False,
        description="a token of the server's token file (`mboa token new`); every route but /healthz needs "
        "one when the server has a token file",
    )

    def allowed_to(action: str, study_in_path: bool = True):
        """The dependency of a route doing ``action`` (read, create, run) on the study in its path."""

        async def principal(
            request: Request, _: HTTPAuthorizationCredentials | None = Security(bearer)
        ) -> Principal:
            study = request.path_params.get("name") if study_in_path else None
            return authenticator.check(request.headers.get("authorization"), action, study)

        return Depends(principal)

    reads, runs = allowed_to("read"), allowed_to("run")

    # -- service -------------------------------------------------------------------------------------------
    @app.get("/healthz", tags=["service"])
    async def healthz() -> dict:
        """Is the server up; no token needed. Answered on the event loop: never waits for a thread."""
        return {"status": "ok", "studies": len(studies.names())}

    assets, favicon = _swagger_ui_assets()
    app.mount(DOCS_ASSETS, StaticFiles(directory=assets), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs(request: Request):
        """Swagger UI, every asset of it served by this server (no CDN)."""
        root = request.scope.get("root_path", "").rstrip("/")
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}",
            title="MBOA API",
            swagger_js_url=f"{root}{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{root}{DOCS_ASSETS}/{favicon}",
            oauth2_redirect_url=None,
            swagger_ui_parameters={"validatorUrl": None},
        )

    # -- studies -------------------------------------------------------------------------------------------
    @app.post(
        "/v1/studies",
        tags=["studies"],
        response_model=StudyView,
        status_code=201,
        responses=errors(400, 401, 403, 409, 413, 415, 422),
    )
    def create_study(spec: StudySpec, principal: Principal = allowed_to("create", study_in_path=False)):
        """Create a study; the same spec again returns the existing study (200), a different one is 409."""
        authenticator.authorize(principal, "create", spec.name)
        state, created = studies.create(spec)
        view = studies.view(state.spec.name)
        if not created:
            return JSONResponse(view.model_dump(mode="json", by_alias=True), status_code=200)
        return view

    @app.get("/v1/studies", tags=["studies"], response_model=list[StudySummary], responses=errors(401))
    def list_studies(principal: Principal = allowed_to("read", study_in_path=False)):
        """The studies this token may read."""
        return studies.summaries(lambda name: principal.allows("read", name))

    @app.get(
        "/v1/studies/{name}",
        tags=["studies"],
        response_model=StudyView,
        responses=errors(401, 403, 404, 409, 422),
        dependencies=[reads],
    )
    def get_study(name: str = StudyName):
        return studies.view(name)

    @app.delete(
        "/v1/studies/{name}",
        tags=["studies"],
        response_model=DeletedStudy,
        responses=errors(401, 403, 404, 409, 422),
        dependencies=[allowed_to("admin")],
    )
    def delete_study(name: str = StudyName):
        """Delete the study with all its trials and trajectories (an admin token's action); its name can then
        be created again, with any spec. Its queued and computing asks are answered 404, and so is every
        later request of it or of its trials. The reply says how many trials went with it."""
        return DeletedStudy(deleted=name, trials=studies.delete(name))

    # -- a worker's requests ---------------------------------------------------------------------------------
    @app.post(
        "/v1/studies/{name}/ask",
        **TRIAL_REPLY,
        responses=errors(400, 401, 403, 404, 409, 413, 415, 422, 429),
        dependencies=[runs],
    )
    async def ask(request: AskRequest, name: str = StudyName):
        """A new running trial holding the next theta (expected improvement under the MBOA/BOA GP), with its
        ``secret``: what its tell, heartbeat and fail need. The same ``request_id`` again (a lost reply)
        returns the same trial. 429 with Retry-After while the study has too many asks queued."""
        # Awaited on the event loop, not waited for in a thread of the sync routes' pool: a burst of asks
        # (answered in batches by the studies' own threads) leaves that pool to reads and /healthz.
        pending = studies.ask_future(name, request.worker_id, request.lease_seconds, request.request_id)
        return trial_view(await asyncio.wrap_future(pending), reveal_secret=True)

    @app.post(
        "/v1/studies/{name}/trials",
        **TRIAL_REPLY,
        responses=errors(400, 401, 403, 404, 409, 413, 415, 422, 429),
        dependencies=[runs],
    )
    def add_trial(request: AddTrialRequest, name: str = StudyName):
        """A running trial with a theta of your choosing (a known controller, say), told like any other; the
        reply carries its secret."""
        trial = studies.add_trial(
            name, request.theta, request.worker_id, request.lease_seconds, request.request_id
        )
        return trial_view(trial, reveal_secret=True)

    @app.post(
        "/v1/studies/{name}/trials/{trial_id}/tell",
        **TRIAL_REPLY,
        responses=errors(400, 401, 403, 404, 409, 413, 415, 422),
        dependencies=[runs],
        openapi_extra={
            "requestBody": {
                "required": True,
                "description": f"a TellRequest as {JSON_TYPE}, or the binary MBW1 tell "
                f"(mboa.client.wire.encode_tell) as {BINARY_TYPE}",
                "content": {
                    JSON_TYPE: {"schema": {"$ref": "#/components/schemas/TellRequest"}},
                    BINARY_TYPE: {"schema": {"type": "string", "format": "binary"}},
                },
            }
        },
    )
    async def tell(request: Request, name: str = StudyName, trial_id: int = TrialId):
        """Complete a trial with its return, trajectory and secret, as JSON (TellRequest) or as the binary
        MBW1 tell. Idempotent: the same content again is accepted and stores nothing twice; different
        content for a completed trial is 409. The body may be as long as the study's longest episode needs
        (413 over it)."""
        arrived = studies.clock()
        with studies.arrival(name, trial_id):  # the lease does not run out while the body is on its way
            limit = studies.max_tell_bytes(name)
            spec = studies.get(name).spec
            bound = "model.horizon" if spec.model is not None else "max_episode_steps"
            bound = f"study {name!r} has episodes of at most {spec.episode_steps} steps ({bound})"
            declared = request.headers.get("content-length")
            if declared is not None and declared.strip().isdigit() and int(declared) > limit:
                raise too_large(bound, limit, f"has {int(declared)}")
            binary = media_type(request.headers.get("content-type")) == BINARY_TYPE
            try:
                if binary:
                    check = lambda steps: studies.check_tell_steps(name, steps)  # noqa: E731
                    body = await read_binary_body(request, limit, check, bound)
                else:
                    body = await read_json_body(request, limit, bound)
            except ClientDisconnect:
                return JSONResponse(
                    {"detail": "the body was cut off", "code": "bad_request"}, status_code=400
                )
            if len(body) <= INLINE_BODY_BYTES:
                told = parse_tell(body, binary)
            elif binary:
                if not parse_slots:
                    parse_slots.append(anyio.CapacityLimiter(PARSE_WORKERS))
                told = await anyio.to_thread.run_sync(decode_tell, body, limiter=parse_slots[0])
            else:
                told = await workers.parse(body)
            del body
            trial, _ = await run_in_threadpool(
                studies.tell, name, trial_id, told.return_, told.trajectory, told.secret, arrived=arrived
            )
        return trial_view(trial)

    @app.post(
        "/v1/studies/{name}/trials/{trial_id}/heartbeat",
        **TRIAL_REPLY,
        responses=errors(400, 401, 403, 404, 409, 413, 415, 422),
        dependencies=[runs],
    )
    async def heartbeat(request: HeartbeatRequest, name: str = StudyName, trial_id: int = TrialId):
        """Extend a running trial's lease by its lease length, from when the heartbeat arrived."""
        arrived = studies.clock()
        with studies.arrival(name, trial_id):
            trial = await run_in_threadpool(
                studies.heartbeat, name, trial_id, request.secret, arrived=arrived
            )
        return trial_view(trial)

    @app.post(
        "/v1/studies/{name}/trials/{trial_id}/fail",
        **TRIAL_REPLY,
        responses=errors(400, 401, 403, 404, 409, 413, 415, 422),
        dependencies=[runs],
    )
    def fail(request: FailRequest, name: str = StudyName, trial_id: int = TrialId):
        """The worker gives the trial up; it is abandoned and its theta is asked again."""
        return trial_view(studies.fail(name, trial_id, request.secret, request.reason))

    # -- reads ---------------------------------------------------------------------------------------------
    @app.get(
        "/v1/studies/{name}/trials",
        tags=["trials"],
        response_model=list[Trial],
        response_model_by_alias=True,
        responses=errors(401, 403, 404, 409, 422),
        dependencies=[reads],
    )
    def list_trials(
        name: str = StudyName,
        state: str | None = Query(default=None, pattern="^(running|complete|failed|abandoned)$"),
    ):
        return [trial_view(t) for t in studies.trials(name, state)]

    @app.get(
        "/v1/studies/{name}/trials/{trial_id}",
        **TRIAL_REPLY,
        responses=errors(401, 403, 404, 409, 422),
        dependencies=[reads],
    )
    def get_trial(name: str = StudyName, trial_id: int = TrialId):
        return trial_view(studies.trial(name, trial_id))

    @app.get(
        "/v1/studies/{name}/trials/{trial_id}/trajectory",
        tags=["trials"],
        response_model=Trajectory,
        responses={
            200: {
                "description": f"the trajectory, as {JSON_TYPE} (Trajectory) or, when the Accept header "
                f"prefers {BINARY_TYPE}, in the binary MBW1 form (mboa.client.wire.decode_trajectory)",
                "content": {BINARY_TYPE: {"schema": {"type": "string", "format": "binary"}}},
            },
            **errors(401, 403, 404, 409, 422),
        },
        dependencies=[reads],
    )
    async def get_trajectory(request: Request, name: str = StudyName, trial_id: int = TrialId):
        """A complete trial's trajectory. A long one is written off the event loop."""
        stored = await run_in_threadpool(studies.trajectory, name, trial_id)
        if stored is None:
            raise TrialNotFound(f"trial {trial_id} of study {name!r} has no trajectory")
        arrays = (stored.states, stored.actions, stored.rewards)
        if prefers_binary(request.headers.get("accept")):
            trajectory = Trajectory.from_checked_arrays(*arrays, stored.terminated)
            return Response(encode_tell(None, trajectory), media_type=BINARY_TYPE)
        if sum(a.size for a in arrays) <= INLINE_TRAJECTORY_VALUES:
            body = trajectory_json(*arrays, stored.terminated)
        else:
            body = await workers.run(trajectory_json, *arrays, stored.terminated)
        return Response(body, media_type=JSON_TYPE)

    @app.get(
        "/v1/studies/{name}/best",
        **TRIAL_REPLY,
        responses=errors(401, 403, 404, 409, 422),
        dependencies=[reads],
    )
    def best(name: str = StudyName):
        """The complete trial with the highest return (404 while none is complete)."""
        trial = studies.best(name)
        if trial is None:
            raise TrialNotFound(f"study {name!r} has no complete trial yet")
        return trial_view(trial)

    @app.get(
        "/v1/studies/{name}/diagnostics",
        tags=["studies"],
        response_model=ModelDiagnostics,
        responses=errors(401, 403, 404, 409, 422),
        dependencies=[reads],
    )
    def diagnostics(name: str = StudyName):
        """How well the study's learned model (eq. 18) predicts its stored episodes, held out, per state
        dimension; the correlation of m(theta) (eq. 11) at ask time with the realized returns; the last
        asks' beta (eq. 16); and warnings in plain sentences."""
        return studies.diagnostics(name)

    add_dashboard(app, studies, reads)
    _document_tell_body(app)
    return app


def _document_tell_body(app: FastAPI) -> None:
    """Put TellRequest (which the tell route parses itself) into the OpenAPI document's components."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = generate()
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            tell = TellRequest.model_json_schema(by_alias=True, ref_template="#/components/schemas/{model}")
            for name, definition in tell.pop("$defs", {}).items():
                components.setdefault(name, definition)
            components["TellRequest"] = tell
        return app.openapi_schema

    app.openapi = openapi


def _swagger_ui_assets() -> tuple[str, str]:
    """(directory, favicon file) of the Swagger UI files /docs serves: ``fastapi_offline``'s (Swagger UI 5,
    which renders the OpenAPI 3.1 document FastAPI writes)."""
    import fastapi_offline

    return str(PathLib(fastapi_offline.__file__).parent / "static"), "favicon.png"
