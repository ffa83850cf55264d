"""The policy service's wire: observations in, a chunk of actions out.

Two modes of `POST /v1/act`:
  stateless  the client sends `observations`, the last H frames, oldest first (fewer than H at the
             start of an episode: the oldest is repeated, as in training)
  session    the client opens `POST /v1/sessions`, then sends one `observation` per tick with its
             `session_id`; the server keeps the H-frame history (reset on `.../reset`)
The instruction is either `instruction` (any text: snapped to the vocabulary, parser first, then
text-embedding similarity) or `instruction_index` (0..36); the response says which entry was used.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator

from phoenix.schemas.common import StrictModel, vector
from phoenix.vocabulary import VOCABULARY_SIZE

MAX_IMAGE_CHARS = 2_000_000  # base64 of one frame; an 84x84 PNG is ~20 kB
MAX_INSTRUCTION_CHARS = 500
MAX_FRAMES = 16
PROPRIO_DIM = 9

Match = Literal["index", "exact", "parsed", "embedding"]


class PolicyObservation(StrictModel):
    image: str = Field(
        min_length=1, max_length=MAX_IMAGE_CHARS,
        description="upright base64 PNG (or JPEG) of the camera the policy was trained on, RGB, image_size square",
    )
    proprio: vector(PROPRIO_DIM) = Field(  # type: ignore[valid-type]
        description="eef pos (3), eef quat xyzw (4), gripper qpos (2): robomimic's robot0_* observations"
    )


class ActRequest(StrictModel):
    instruction: str | None = Field(default=None, max_length=MAX_INSTRUCTION_CHARS)
    instruction_index: int | None = Field(default=None, ge=0, le=VOCABULARY_SIZE - 1)
    session_id: str | None = Field(default=None, min_length=1, max_length=64)
    observation: PolicyObservation | None = Field(default=None, description="session mode: the newest frame")
    observations: list[PolicyObservation] | None = Field(
        default=None, min_length=1, max_length=MAX_FRAMES, description="stateless mode: up to H frames, oldest first"
    )
    sampler: Literal["ddpm", "ddim"] | None = Field(default=None, description="default: the checkpoint's")
    steps: int | None = Field(default=None, ge=1, le=1000, description="denoising steps; default: the checkpoint's")
    seed: int | None = Field(default=None, ge=0, le=2**31 - 1, description="seed of the sampling noise")

    @field_validator("instruction")
    @classmethod
    def _not_blank(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("instruction is empty")
        return value

    @model_validator(mode="after")
    def _one_of_each(self) -> "ActRequest":
        if (self.instruction is None) == (self.instruction_index is None):
            raise ValueError("instruction / instruction_index: give exactly one of them")
        if self.session_id is not None:
            if self.observation is None:
                raise ValueError("observation: session mode (session_id given) needs the newest observation")
            if self.observations is not None:
                raise ValueError("observations: not allowed with session_id (the server keeps the history)")
        else:
            if self.observations is None:
                raise ValueError("observations: stateless mode needs the frame history (or open a session and send session_id)")
            if self.observation is not None:
                raise ValueError("observation: only used with session_id; stateless mode takes observations")
        return self


class ActResponse(BaseModel):
    actions: list[list[float]] = Field(description="chunk x 7: OSC_POSE deltas + gripper, to run open-loop at 20 Hz")
    instruction: str = Field(description="the vocabulary entry the policy was conditioned on")
    instruction_index: int
    match: Match = Field(description="how the entry was found: given index, exact text, parsed, or embedding similarity")
    similarity: float = Field(description="1.0 unless matched by embedding")
    session_id: str | None
    frames: int = Field(description="frames of real history used (the rest padded by repeating the oldest)")
    sampler: str
    steps: int
    checkpoint_id: str
    server_ms: float


class CreatePolicySession(StrictModel):
    pass


class PolicySession(BaseModel):
    session_id: str
    history: int
    server_ms: float
