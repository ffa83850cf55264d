"""FastAPI server of the motion prediction module (`phoenix serve mpm`).

- `POST /v1/motion`: image + task -> one of the 37 instructions.
- `POST /v1/chat/completions`, `GET /v1/models`: OpenAI-compatible, so any OpenAI client (or
  another Phoenix server's `openai` backend) can use this MPM.
- `GET /v1/info`, `GET /healthz`.

Bad input answers 422 naming the field; an upstream failure of the `openai` backend answers
502 (bad or unusable reply) or 504 (timeout) with a message naming the upstream.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from phoenix import __version__
from phoenix.imaging import ImageDecodeError, decode_image
from phoenix.mllm.openai_client import UpstreamError
from phoenix.schemas.common import ErrorResponse
from phoenix.schemas.mpm import MotionRequest, MotionResponse
from phoenix.schemas.openai_chat import (
    AssistantMessage,
    ChatChoice,
    ChatCompletion,
    ChatCompletionRequest,
    ImagePart,
    ModelCard,
    ModelList,
    OpenAIErrorResponse,
    TextPart,
    Usage,
)
from phoenix.serving import install_common, install_health_and_info
from phoenix.timing import elapsed_ms

MAX_BODY_BYTES = 8 * 1024 * 1024
DEFAULT_CHAT_TOKENS = 48
_ERRORS = {422: {"model": ErrorResponse}, 502: {"model": ErrorResponse}, 504: {"model": ErrorResponse}}


@dataclass(frozen=True)
class MPMServerConfig:
    backend: str = "local"  # local | openai
    checkpoint: Path | None = None
    decoding: str = "scored"
    threads: int = 1
    served_model_name: str | None = None  # the `model` name clients use on /v1/chat/completions
    base_url: str | None = None
    remote_model: str | None = None
    api_key: str | None = None
    timeout_s: float = 5.0
    choice_field: str = "structured_outputs"
    min_similarity: float = 0.5
    warm_up: bool = True


class FieldError(Exception):
    def __init__(self, field: str, message: str, status: int = 422) -> None:
        super().__init__(f"{field}: {message}")
        self.field, self.message, self.status = field, message, status


def make_backend(config: MPMServerConfig):
    from services.mpm.backends import LocalBackend, OpenAIBackend

    if config.backend == "local":
        if config.checkpoint is None:
            raise ValueError("the local backend needs --checkpoint DIR")
        return LocalBackend(config.checkpoint, config.decoding, config.threads)
    if config.backend == "openai":
        if not config.base_url or not config.remote_model:
            raise ValueError("the openai backend needs --base-url URL and --model NAME")
        return OpenAIBackend(config.base_url, config.remote_model, config.api_key, config.timeout_s,
                             config.choice_field, config.min_similarity)  # type: ignore[arg-type]
    raise ValueError(f"unknown backend {config.backend!r}; choose local or openai")


def _decode(field: str, data: str):
    try:
        return decode_image(data)
    except ImageDecodeError as exc:
        raise FieldError(field, str(exc)) from None


def _chat_inputs(req: ChatCompletionRequest) -> tuple[str, str, str]:
    """(image data, text, field of the image) from the last user message."""
    users = [(i, m) for i, m in enumerate(req.messages) if m.role == "user"]
    if not users:
        raise FieldError("body.messages", "no user message")
    i, message = users[-1]
    if isinstance(message.content, str) or message.content is None:
        raise FieldError(f"body.messages.{i}.content", "the MLLM needs one image_url part (a data: URI) besides the text")
    images = [(j, p) for j, p in enumerate(message.content) if isinstance(p, ImagePart)]
    texts = [p.text for p in message.content if isinstance(p, TextPart)]
    if len(images) != 1:
        raise FieldError(f"body.messages.{i}.content", f"exactly one image_url part is needed, got {len(images)}")
    j, part = images[0]
    field = f"body.messages.{i}.content.{j}.image_url.url"
    if not part.image_url.url.startswith("data:"):
        raise FieldError(field, "only data: URIs are accepted (this server fetches nothing)")
    text = "\n".join(t for t in texts if t.strip()).strip()
    if not text:
        raise FieldError(f"body.messages.{i}.content", "no text part")
    return part.image_url.url, text, field


def create_app(config: MPMServerConfig, backend=None) -> FastAPI:
    backend = backend or make_backend(config)
    if config.warm_up:
        backend.warm_up()  # first-call costs (lazy init, allocator) before /healthz says ready
    served_name = config.served_model_name or backend.model
    started = int(time.time())

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI):
        yield
        backend.close()

    app = FastAPI(title="Phoenix motion prediction module", version=__version__, lifespan=lifespan)
    app.state.backend = backend
    install_common(app, max_body_bytes=MAX_BODY_BYTES)

    @app.exception_handler(FieldError)
    async def field_error(request: Request, exc: FieldError) -> JSONResponse:
        detail = f"{exc.field}: {exc.message}"
        content: dict = {"detail": detail, "errors": [{"field": exc.field, "message": exc.message}]}
        if request.url.path.startswith("/v1/chat"):
            content["error"] = {"message": detail, "type": "invalid_request_error", "param": exc.field, "code": None}
        return JSONResponse(status_code=exc.status, content=content)

    @app.exception_handler(UpstreamError)
    async def upstream_error(request: Request, exc: UpstreamError) -> JSONResponse:
        content: dict = {"detail": exc.message}
        if request.url.path.startswith("/v1/chat"):
            content["error"] = {"message": exc.message, "type": "upstream_error", "param": None, "code": None}
        return JSONResponse(status_code=exc.status, content=content)

    install_health_and_info(app, "mpm", lambda: {**backend.info(), "served_model_name": served_name})

    @app.post("/v1/motion", response_model=MotionResponse, responses=_ERRORS)
    def motion(req: MotionRequest) -> MotionResponse:
        start = time.perf_counter()
        image = _decode("body.image", req.image)
        result = backend.predict(image, req.task, req.decoding)
        return MotionResponse(
            instruction=result.instruction,
            index=result.index,
            score=result.score,
            raw_text=result.raw_text,
            in_vocabulary=result.in_vocabulary,
            snap=result.snap,
            similarity=result.similarity,
            decoding=result.decoding,
            backend=backend.name,
            model=backend.model,
            server_ms=elapsed_ms(start),
            upstream_ms=result.upstream_ms,
        )

    @app.get("/v1/models", response_model=ModelList)
    def models() -> ModelList:
        return ModelList(data=[ModelCard(id=served_name, created=started)])

    @app.post(
        "/v1/chat/completions",
        response_model=ChatCompletion,
        responses={400: {"model": OpenAIErrorResponse}, 404: {"model": OpenAIErrorResponse}, **_ERRORS},
    )
    def chat(req: ChatCompletionRequest) -> ChatCompletion:
        start = time.perf_counter()
        if req.model != served_name:
            raise FieldError("body.model", f"model {req.model!r} is not served here; GET /v1/models lists {served_name!r}", 404)
        if req.stream:
            raise FieldError("body.stream", "streaming is not supported; send stream=false", 400)
        data, text, field = _chat_inputs(req)
        image = _decode(field, data)
        result = backend.chat(image, text, req.token_limit or DEFAULT_CHAT_TOKENS, req.temperature or 0.0, req.seed, req.choices)
        return ChatCompletion(
            model=served_name,
            choices=[ChatChoice(message=AssistantMessage(content=result.text), finish_reason=result.finish_reason)],
            usage=Usage(
                prompt_tokens=result.prompt_tokens,
                completion_tokens=result.completion_tokens,
                total_tokens=result.prompt_tokens + result.completion_tokens,
            ),
            server_ms=elapsed_ms(start),
        )

    return app
