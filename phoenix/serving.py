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


class BearerAuth:
    """Every route but /healthz needs `Authorization: Bearer <token>` when a token is set."""

    def __init__(self, app: ASGIApp, token: str) -> None:
        import hmac

        self.app, self.token, self._compare = app, token.encode(), hmac.compare_digest

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in OPEN_PATHS:
            await self.app(scope, receive, send)
            return
        header = dict(scope.get("headers", [])).get(b"authorization", b"")
        scheme, _, given = header.partition(b" ")
        if scheme.lower() == b"bearer" and self._compare(given.strip(), self.token):
            await self.app(scope, receive, send)
            return
        why = "missing" if not header else "wrong"
        response = JSONResponse(status_code=401, headers={"WWW-Authenticate": "Bearer"}, content={
            "detail": f"authorization: {why} bearer token", "errors": [{"field": "authorization", "message": f"{why} bearer token"}]})
        await response(scope, receive, send)


def install_auth(app: FastAPI, token: str | None) -> None:
    if token:
        app.add_middleware(BearerAuth, token=token)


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
