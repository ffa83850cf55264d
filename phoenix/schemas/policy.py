"""The policy service's wire: observations in, a chunk of actions out.

Observations are the shared `Observation` (the simulator's own message); the policy reads the
camera it was trained on by name (`GET /v1/info` says which, and at what size) and the proprio.
Two modes of `POST /v1/act`, both sending `observations`, oldest first:
  stateless  the last H frames (fewer than H at the start of an episode: the oldest is
             repeated, as in training)
  session    open `POST /v1/sessions`, then send with `session_id` every frame since the last
             call (the frames of every control step of the chunk just executed; the server keeps
             the last H). A policy trained at 20 Hz must see consecutive 20 Hz frames.
The instruction is either `instruction` (any text: snapped to the vocabulary, parser first, then
text-embedding similarity) or `instruction_index` (0..36); the response says which entry was used.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator

from phoenix.schemas.common import MatchedInstruction, StrictModel
from phoenix.schemas.observation import Observation
from phoenix.vocabulary import VOCABULARY_SIZE

MAX_INSTRUCTION_CHARS = 500
MAX_FRAMES = 16


class ActRequest(StrictModel):
    instruction: str | None = Field(default=None, max_length=MAX_INSTRUCTION_CHARS)
    instruction_index: int | None = Field(default=None, ge=0, le=VOCABULARY_SIZE - 1)
    session_id: str | None = Field(default=None, min_length=1, max_length=64)
    observations: list[Observation] = Field(
        ..., max_length=MAX_FRAMES,
        description="oldest first; stateless: the last H frames (at least one); session: every frame since the "
                    "last call (none: act again on the frames already sent, e.g. for a corrected instruction)",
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
    def _one_instruction(self) -> "ActRequest":
        if (self.instruction is None) == (self.instruction_index is None):
            raise ValueError("instruction / instruction_index: give exactly one of them")
        if not self.observations and self.session_id is None:
            raise ValueError("observations: at least one frame without a session_id (a session may send none to act "
                             "again on its frames)")
        return self


class ActResponse(BaseModel):
    actions: list[list[float]] = Field(description="chunk x 7: OSC_POSE deltas + gripper, to run open-loop at 20 Hz")
    instruction: MatchedInstruction = Field(description="the vocabulary entry the policy was conditioned on")
    session_id: str | None
    frames: int = Field(description="frames of real history used (the rest padded by repeating the oldest)")
    sampler: str
    steps: int
    checkpoint_id: str
    server_ms: float


class PolicySessionResponse(BaseModel):
    session_id: str
    history: int = Field(description="H: frames the policy looks at")
    server_ms: float
