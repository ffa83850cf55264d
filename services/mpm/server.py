"""FastAPI server of the motion prediction module (`phoenix serve mpm`).

- `POST /v1/motion`: image + task -> one of the 37 instructions.
- `POST /v1/chat/completions`, `GET /v1/models`: OpenAI-compatible, so any OpenAI client (or
  another Phoenix server's `openai` backend) can use this MPM.
- `GET /v1/info`, `GET /healthz`.

Bad input answers 422 naming the field; an upstream failure of the `openai` backend answers
502 (bad or unusable reply) or 504 (timeout) with a message naming the upstream.
"""

from __future__ import annotations

import time

from fastapi import FastAPI

from phoenix.mllm.server_config import MLLMServerConfig, mllm_app
from phoenix.openai_routes import attach_openai_routes, decode_field
from phoenix.schemas.common import ErrorResponse
from phoenix.schemas.mpm import MotionRequest, MotionResponse
from phoenix.timing import elapsed_ms

MAX_BODY_BYTES = 8 * 1024 * 1024
_ERRORS = {422: {"model": ErrorResponse}, 502: {"model": ErrorResponse}, 504: {"model": ErrorResponse}}


class MPMServerConfig(MLLMServerConfig):
    ENV_PREFIX = "PHOENIX_MPM"


def make_backend(config: MPMServerConfig):
    from services.mpm.backends import LocalBackend, OpenAIBackend

    arguments = config.backend_arguments()
    return (LocalBackend if config.backend == "local" else OpenAIBackend)(*arguments)


def create_app(config: MPMServerConfig | None = None, backend=None) -> FastAPI:
    config = config or MPMServerConfig.from_env()
    app, served_name = mllm_app("Phoenix motion prediction module", "mpm", config, backend or make_backend(config), MAX_BODY_BYTES)
    backend = app.state.backend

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
