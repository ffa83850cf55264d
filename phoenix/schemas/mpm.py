"""Wire types of the motion prediction module (MPM) server."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from phoenix.schemas.common import MatchedInstruction, StrictModel, TaskText
from phoenix.schemas.observation import MAX_IMAGE_CHARS

Decoding = Literal["scored", "greedy"]


class MotionRequest(StrictModel):
    image: str = Field(
        ..., min_length=1, max_length=MAX_IMAGE_CHARS,
        description="the upright image of the camera the MPM learned from (`/v1/info` details.camera; agentview "
        "by default): base64 PNG or JPEG, or a data: URI",
    )
    task: TaskText
    decoding: Decoding | None = Field(
        None,
        description="scored: the 37 instructions scored in one pass, best taken; greedy: free generation snapped "
        "to the vocabulary. Default: the server's.",
    )


class MotionResponse(StrictModel):
    instruction: MatchedInstruction = Field(..., description="the vocabulary entry, and how raw_text reached it")
    score: float | None = Field(
        None,
        description="scored: the instruction's probability renormalised over the vocabulary; greedy: the model's "
        "probability of its generated text; remote: none",
    )
    raw_text: str = Field(..., description="what the model produced before snapping")
    in_vocabulary: bool = Field(..., description="the raw text was exactly a vocabulary instruction")
    decoding: Literal["scored", "greedy", "remote-constrained", "remote-free"]
    backend: str
    model: str
    server_ms: float
    upstream_ms: float | None = None


class ReloadRequest(StrictModel):
    checkpoint: str = Field(
        ..., min_length=1, max_length=4096,
        description="an MPM checkpoint directory on the server's own disk (a run directory or its model/)",
    )


class ReloadResponse(StrictModel):
    checkpoint: str = Field(..., description="the model directory now served")
    checkpoint_id: str | None = Field(None, description="the new checkpoint's id (what /v1/info and the logs name)")
    previous_checkpoint_id: str | None = None
    trained_steps: int | None = None
    reloads: int = Field(..., description="reloads since the server started")
    load_ms: float = Field(..., description="loading and warming up the new checkpoint, before the swap")
    server_ms: float
