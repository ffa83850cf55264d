"""FastAPI server of the motion correction module (`phoenix serve mcm`).

- `POST /v1/correct`: image + task + proposed instruction -> failure flag, failure type,
  reflection, goal and the corrected instruction (the proposal when there is no failure).
- `POST /v1/chat/completions`, `GET /v1/models`: OpenAI-compatible (the shared routes); a request
  carrying the first exchange as history gets the second answer.
- `GET /v1/info`, `GET /healthz`.

The MCM sees only what a robot gives it: the frame, the task text and the proposal. Bad input
answers 4xx naming the field; an upstream failure of the `openai` backend answers 502 or 504.
"""

from __future__ import annotations

import time

from fastapi import FastAPI

from phoenix.failures import read_failure_type
from phoenix.instruction_snap import snap_instruction
from phoenix.mllm.server_config import MLLMServerConfig, mllm_app
from phoenix.openai_routes import attach_openai_routes, decode_field
from phoenix.schemas.common import ErrorResponse, MatchedInstruction
from phoenix.schemas.mcm import CorrectRequest, CorrectResponse
from phoenix.serving import ServiceError
from phoenix.timing import elapsed_ms

MAX_BODY_BYTES = 8 * 1024 * 1024
_ERRORS = {422: {"model": ErrorResponse}, 502: {"model": ErrorResponse}, 504: {"model": ErrorResponse}}


class MCMServerConfig(MLLMServerConfig):
    ENV_PREFIX = "PHOENIX_MCM"


def make_backend(config: MCMServerConfig):
    from services.mcm.backends import LocalBackend, OpenAIBackend

    arguments = config.backend_arguments()
    return (LocalBackend if config.backend == "local" else OpenAIBackend)(*arguments)


def _proposal(req: CorrectRequest) -> MatchedInstruction:
    if req.proposal_index is not None:
        return MatchedInstruction.of_index(req.proposal_index)
    snapped = snap_instruction(req.proposal or "")
    if snapped.method == "embedding" and snapped.similarity < 0.5:
        raise ServiceError(422, "proposal", f"{req.proposal[:80]!r} is not a motion instruction "
                                            f"(nearest {snapped.instruction!r} at similarity {snapped.similarity:.2f})")
    return snapped.matched()


def create_app(config: MCMServerConfig | None = None, backend=None) -> FastAPI:
    config = config or MCMServerConfig.from_env()
    app, served_name = mllm_app("Phoenix motion correction module", "mcm", config, backend or make_backend(config), MAX_BODY_BYTES)
    backend = app.state.backend

    @app.post("/v1/correct", response_model=CorrectResponse, responses=_ERRORS)
    def correct(req: CorrectRequest) -> CorrectResponse:
        start = time.perf_counter()
        proposal = _proposal(req)
        image = decode_field("body.image", req.image)
        result = backend.correct(image, req.task, proposal.index, req.decoding, req.failure_threshold, req.previous,
                                 req.exact_probability)
        if result.failure and result.turn2 is not None:
            instruction = result.turn2.matched()
        else:
            instruction = proposal
        return CorrectResponse(
            failure=result.failure,
            failure_type=read_failure_type(result.reflection or "") if result.failure else None,
            reflection=result.reflection, goal=result.goal, proposal=proposal, instruction=instruction,
            turn1_text=result.turn1_text, turn2_text=result.turn2.raw_text if result.turn2 else None,
            failure_probability=result.failure_probability, decoding=result.decoding, backend=backend.name,
            failure_threshold=result.failure_threshold, failure_bound=result.failure_bound,
            model=backend.model, checkpoint_id=backend.checkpoint_id, server_ms=elapsed_ms(start),
            upstream_ms=result.turn2.upstream_ms if result.turn2 else None,
        )

    attach_openai_routes(app, backend, served_name, _ERRORS)
    return app
