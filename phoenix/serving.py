"""What every Phoenix FastAPI server shares: error shapes and request size bounds.

Validation errors answer 422 with one line per problem naming the field (e.g.
`body.actions.0.3: Input should be a finite number`). The offending input is not echoed: it may
be huge, or NaN, which JSON cannot carry.
"""

from __future__ import annotations

from typing import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

DEFAULT_MAX_BODY_BYTES = 16 * 1024 * 1024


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

    @app.exception_handler(RequestValidationError)
    async def on_validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = validation_errors(exc)
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors)
        return JSONResponse(status_code=422, content={"detail": detail, "errors": errors})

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
