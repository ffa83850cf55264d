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
import os
import time
from dataclasses import dataclass
from pathlib import Path

from fastapi import FastAPI

from phoenix import __version__
from phoenix.openai_routes import attach_openai_routes, decode_field
from phoenix.schemas.common import ErrorResponse
from phoenix.schemas.mpm import MotionRequest, MotionResponse
from phoenix.serving import install_common, install_health_and_info
from phoenix.timing import elapsed_ms

MAX_BODY_BYTES = 8 * 1024 * 1024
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

    @classmethod
    def from_env(cls) -> "MPMServerConfig":
        """PHOENIX_MPM_* variables (the container's configuration); the upstream's key is read
        from the variable PHOENIX_MPM_API_KEY_ENV names, never stored in the config itself."""
        env = os.environ.get
        checkpoint = env("PHOENIX_MPM_CHECKPOINT")
        key_var = env("PHOENIX_MPM_API_KEY_ENV")
        return cls(
            backend=env("PHOENIX_MPM_BACKEND", cls.backend),
            checkpoint=Path(checkpoint) if checkpoint else None,
            decoding=env("PHOENIX_MPM_DECODING", cls.decoding),
            threads=int(env("PHOENIX_MPM_THREADS", cls.threads)),
            served_model_name=env("PHOENIX_MPM_SERVED_MODEL_NAME") or None,
            base_url=env("PHOENIX_MPM_BASE_URL") or None,
            remote_model=env("PHOENIX_MPM_MODEL") or None,
            api_key=os.environ.get(key_var) if key_var else None,
            timeout_s=float(env("PHOENIX_MPM_TIMEOUT_S", cls.timeout_s)),
            choice_field=env("PHOENIX_MPM_CHOICE_FIELD", cls.choice_field),
            min_similarity=float(env("PHOENIX_MPM_MIN_SIMILARITY", cls.min_similarity)),
        )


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


def create_app(config: MPMServerConfig | None = None, backend=None) -> FastAPI:
    config = config or MPMServerConfig.from_env()
    backend = backend or make_backend(config)
    if config.warm_up:
        backend.warm_up()  # first-call costs (lazy init, allocator) before /healthz says ready
    served_name = config.served_model_name or backend.model

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI):
        yield
        backend.close()

    app = FastAPI(title="Phoenix motion prediction module", version=__version__, lifespan=lifespan)
    app.state.backend = backend
    install_common(app, max_body_bytes=MAX_BODY_BYTES)
    install_health_and_info(app, "mpm", lambda: {**backend.info(), "served_model_name": served_name})

    @app.post("/v1/motion", response_model=MotionResponse, responses=_ERRORS)
    def motion(req: MotionRequest) -> MotionResponse:
        start = time.perf_counter()
        image = decode_field("body.image", req.image)
        result = backend.predict(image, req.task, req.decoding)
        return MotionResponse(
            instruction=result.matched(),
            score=result.score,
            raw_text=result.raw_text,
            in_vocabulary=result.in_vocabulary,
            decoding=result.decoding,
            backend=backend.name,
            model=backend.model,
            server_ms=elapsed_ms(start),
            upstream_ms=result.upstream_ms,
        )

    attach_openai_routes(app, backend, served_name, _ERRORS)
    return app
