"""What every Phoenix FastAPI server shares: one error type, error shapes, request size bounds,
health and info.

Every error answers `{"detail": "FIELD: message", "errors": [{"field", "message"}]}`; routes under
`/v1/chat` add OpenAI's `error` object, so OpenAI SDKs show the message. Validation errors answer
422 with one line per problem naming the field (e.g. `body.actions.0.3: Input should be a finite
number`). The offending input is not echoed: it may be huge, or NaN, which JSON cannot carry.
A server raises `ServiceError` for anything a client got wrong that the schema could not see
(an unknown session, a frame of the wrong size, a full session table); a 5xx means a bug, or
an upstream MLLM server that failed (502/504, also a `ServiceError`).
"""

from __future__ import annotations

from typing import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.types import ASGIApp, Receive, Scope, Send

DEFAULT_MAX_BODY_BYTES = 16 * 1024 * 1024


class ServiceError(Exception):
    """A request the server refuses: HTTP `status`, the `field` at fault (None: the request as a
    whole, e.g. a full session table) and a message that says what is wrong and what to do."""

    def __init__(self, status: int, field: str | None, message: str, *, kind: str = "invalid_request_error") -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.status, self.field, self.message, self.kind = status, field, message, kind

    @property
    def detail(self) -> str:
        return str(self)


def error_content(exc: ServiceError, path: str) -> dict:
    content: dict = {"detail": exc.detail, "errors": [{"field": exc.field or "", "message": exc.message}]}
    if path.startswith("/v1/chat"):
        content["error"] = {"message": exc.detail, "type": exc.kind, "param": exc.field, "code": None}
    return content


def _field(loc: tuple) -> str:
    return ".".join(str(part) for part in loc)


def validation_errors(exc: RequestValidationError) -> list[dict]:
    return [{"field": _field(e.get("loc", ())), "message": e.get("msg", "invalid")} for e in exc.errors()]


class BodySizeLimit:
    """Reject request bodies over a byte limit with 413, before they are read into memory."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._reject(send)
            return
        received = 0

        async def limited_receive():
            nonlocal received
            message = await receive()
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                raise _TooLarge()
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _TooLarge:
            await self._reject(send)

    async def _reject(self, send: Send) -> None:
        response = JSONResponse(status_code=413, content={"detail": f"request body larger than {self.max_bytes} bytes"})
        await send({"type": "http.response.start", "status": 413, "headers": response.raw_headers})
        await send({"type": "http.response.body", "body": response.body})


class _TooLarge(Exception):
    pass


def install_common(app: FastAPI, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES) -> None:
    """Error handlers and the body size bound for a Phoenix server."""

    @app.exception_handler(ServiceError)
    async def on_service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse(status_code=exc.status, content=error_content(exc, request.url.path))

    @app.exception_handler(RequestValidationError)
    async def on_validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = validation_errors(exc)
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors)
        content: dict = {"detail": detail, "errors": errors}
        if request.url.path.startswith("/v1/chat"):
            param = errors[0]["field"] if errors else None
            content["error"] = {"message": detail, "type": "invalid_request_error", "param": param, "code": None}
        return JSONResponse(status_code=422, content=content)

    app.add_middleware(BodySizeLimit, max_bytes=max_body_bytes)


def install_health_and_info(app: FastAPI, service: str, details: Callable[[], dict]) -> None:
    """`GET /healthz` and `GET /v1/info` (service, version, vocabulary hash, `details()`)."""
    from phoenix import __version__
    from phoenix.schemas.common import Health, ServiceInfo
    from phoenix.vocabulary import VOCABULARY_SIZE, vocabulary_hash

    @app.get("/healthz", response_model=Health)
    def healthz() -> Health:
        return Health()

    @app.get("/v1/info", response_model=ServiceInfo)
    def info() -> ServiceInfo:
        return ServiceInfo(
            service=service,
            version=__version__,
            vocabulary_hash=vocabulary_hash(),
            vocabulary_size=VOCABULARY_SIZE,
            details=details(),
        )


# -- authentication -----------------------------------------------------------------------------
OPEN_PATHS = ("/healthz",)  # a load balancer's health check needs no token
LOOPBACK = ("127.0.0.1", "localhost", "::1")
SESSION_COOKIE = "phoenix_session"
SESSION_PATH = "/v1/auth/session"


class BrowserSessions:
    """Session cookies for browsers, which cannot send a bearer header on a page load or an
    EventSource: `POST /v1/auth/session` exchanges the token for one, valid `ttl_s`."""

    def __init__(self, ttl_s: float = 12 * 3600.0, max_sessions: int = 1024) -> None:
        import threading

        self.ttl_s, self.max_sessions = ttl_s, max_sessions
        self._expiry: dict[str, float] = {}
        self._lock = threading.Lock()

    def issue(self) -> tuple[str, float]:
        import secrets
        import time

        session, expires = secrets.token_urlsafe(32), time.time() + self.ttl_s
        with self._lock:
            self._drop_expired()
            if len(self._expiry) >= self.max_sessions:  # the oldest goes: a flood of sign-ins cannot grow it
                del self._expiry[min(self._expiry, key=self._expiry.__getitem__)]
            self._expiry[session] = expires
        return session, expires

    def valid(self, session: str) -> bool:
        import time

        with self._lock:
            expires = self._expiry.get(session)
            if expires is not None and expires <= time.time():
                del self._expiry[session]
                return False
            return expires is not None

    def revoke(self, session: str) -> None:
        with self._lock:
            self._expiry.pop(session, None)

    def _drop_expired(self) -> None:
        import time

        now = time.time()
        for session in [k for k, t in self._expiry.items() if t <= now]:
            del self._expiry[session]


def _cookie(headers: dict, name: str) -> str | None:
    from http.cookies import CookieError, SimpleCookie

    raw = headers.get(b"cookie")
    if not raw:
        return None
    try:
        jar = SimpleCookie(raw.decode("latin-1"))
    except CookieError:
        return None
    return jar[name].value if name in jar else None


class BearerAuth:
    """Every route but /healthz (and `open_paths`, `open_prefixes`) needs `Authorization: Bearer
    <token>` when a token is set, or, with `sessions`, a valid session cookie."""

    def __init__(self, app: ASGIApp, token: str, sessions: BrowserSessions | None = None,
                 open_paths: tuple[str, ...] = OPEN_PATHS, open_prefixes: tuple[str, ...] = ()) -> None:
        import hmac

        self.app, self.token, self._compare = app, token.encode(), hmac.compare_digest
        self.sessions, self.open_paths, self.open_prefixes = sessions, open_paths, open_prefixes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        opened = path in self.open_paths or bool(self.open_prefixes and path.startswith(self.open_prefixes))
        if scope["type"] != "http" or opened:
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers", []))
        header = headers.get(b"authorization", b"")
        scheme, _, given = header.partition(b" ")
        if scheme.lower() == b"bearer" and self._compare(given.strip(), self.token):
            await self.app(scope, receive, send)
            return
        session = _cookie(headers, SESSION_COOKIE) if self.sessions is not None else None
        if session is not None and self.sessions.valid(session):
            await self.app(scope, receive, send)
            return
        why = ("wrong" if header else "missing") + " bearer token"
        if session is not None and not header:
            why = "session expired (sign in again) and no bearer token"
        response = JSONResponse(status_code=401, headers={"WWW-Authenticate": "Bearer"}, content={
            "detail": f"authorization: {why}", "errors": [{"field": "authorization", "message": why}]})
        await response(scope, receive, send)


def install_auth(app: FastAPI, token: str | None, *, browser_sessions: BrowserSessions | None = None,
                 open_paths: tuple[str, ...] = (), open_prefixes: tuple[str, ...] = ()) -> None:
    """The bearer token guard; with `browser_sessions`, also `POST /v1/auth/session` ({"token"}
    -> an HttpOnly, SameSite=Strict session cookie the guard accepts) and `DELETE` (sign out).
    `open_paths`/`open_prefixes`: what needs no token (a sign-in page's static files)."""
    if not token:
        return
    opened = OPEN_PATHS + tuple(open_paths) + ((SESSION_PATH,) if browser_sessions is not None else ())
    app.add_middleware(BearerAuth, token=token, sessions=browser_sessions, open_paths=opened, open_prefixes=open_prefixes)
    if browser_sessions is not None:
        _install_session_routes(app, token, browser_sessions)


def client_identity(request: Request) -> str:
    """Who is asking, for per-client session bounds: a digest of the bearer token or of the
    browser session cookie, else the client's address. (Behind one shared token, every client
    of that token is one client; the table's idle reclaim still protects them from each other.)"""
    import hashlib

    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return "token:" + hashlib.sha256(header[7:].strip().encode()).hexdigest()[:16]
    cookie = request.cookies.get(SESSION_COOKIE)
    if cookie:
        return "browser:" + hashlib.sha256(cookie.encode()).hexdigest()[:16]
    return "address:" + (request.client.host if request.client else "unknown")


class SessionRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    token: str = Field(min_length=1, max_length=4096, description="the server's bearer token")


class SessionResponse(BaseModel):
    expires: float = Field(description="server time (s since the epoch) when the cookie stops working")


def _install_session_routes(app: FastAPI, token: str, sessions: BrowserSessions) -> None:
    import hmac

    @app.post(SESSION_PATH, response_model=SessionResponse)
    def sign_in(req: SessionRequest, request: Request) -> JSONResponse:
        if not hmac.compare_digest(req.token.strip().encode(), token.encode()):
            raise ServiceError(401, "token", "not this server's token")
        session, expires = sessions.issue()
        response = JSONResponse(SessionResponse(expires=expires).model_dump())
        response.set_cookie(SESSION_COOKIE, session, max_age=int(sessions.ttl_s), httponly=True, samesite="strict",
                            secure=request.url.scheme == "https", path="/")
        return response

    @app.delete(SESSION_PATH, response_model=SessionResponse)
    def sign_out(request: Request) -> JSONResponse:
        session = request.cookies.get(SESSION_COOKIE)
        if session:
            sessions.revoke(session)
        response = JSONResponse(SessionResponse(expires=0.0).model_dump())
        response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
        return response


def check_exposure(host: str, token: str | None, insecure: bool) -> None:
    """Binding beyond loopback without a token takes an explicit --insecure (ValueError otherwise)."""
    if host not in LOOPBACK and not token and not insecure:
        raise ValueError(f"--host {host} exposes this server beyond loopback without a token: set --auth-token-env VAR "
                         "(a bearer token every client must send), or pass --insecure on a trusted network")


def token_from_env(variable: str | None) -> str | None:
    """The token held by environment variable `variable` (ValueError when it is named but unset)."""
    import os

    if not variable:
        return None
    value = os.environ.get(variable, "").strip()
    if not value:
        raise ValueError(f"--auth-token-env {variable}: that environment variable is not set")
    return value


HTTP_PARSERS = ("auto", "httptools", "h11")


def run_server(app: FastAPI, host: str, port: int) -> None:
    """Serve `app` until Ctrl-C. uvicorn's `auto` takes httptools' C parser and uvloop when
    installed (both are dependencies: with the pure-Python h11 parser, HTTP parsing holds the
    interpreter lock the batched model also needs); `PHOENIX_HTTP=h11` picks the old parser,
    for comparing the two (benchmarks/server_batching.py --http)."""
    import os

    import uvicorn

    from phoenix.console import fail

    http = os.environ.get("PHOENIX_HTTP", "auto")
    if http not in HTTP_PARSERS:
        fail(f"PHOENIX_HTTP must be one of {', '.join(HTTP_PARSERS)}, got {http!r}")
    loop = "asyncio" if http == "h11" else "auto"
    freeze_startup_objects()
    uvicorn.run(app, host=host, port=port, log_level="warning", http=http, loop=loop)


def freeze_startup_objects() -> None:
    """Keep the garbage collector off everything loaded so far (torch, transformers, the model):
    a full collection walks every tracked object, and with a model server's million of them it
    stopped every request for 20-150 ms a few times a minute, which was a policy server's p99
    under load (benchmarks/server_batching.py). Objects made later are collected as usual."""
    import gc

    gc.collect()
    gc.freeze()
