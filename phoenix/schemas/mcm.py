"""Wire types of the motion correction module (MCM) server."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from phoenix.schemas.common import MatchedInstruction, StrictModel, TaskText
from phoenix.schemas.mpm import Decoding
from phoenix.schemas.observation import MAX_IMAGE_CHARS
from phoenix.vocabulary import VOCABULARY_SIZE

MAX_INSTRUCTION_CHARS = 500
MAX_PREVIOUS = 16  # earlier instructions a request may carry; the MCM keeps as many as it was trained with


class CorrectRequest(StrictModel):
    image: str = Field(..., min_length=1, max_length=MAX_IMAGE_CHARS,
                       description="the upright agentview frame: base64 PNG or JPEG, or a data: URI")
    task: TaskText
    proposal: str | None = Field(None, max_length=MAX_INSTRUCTION_CHARS,
                                 description="the MPM's instruction as text (snapped to the vocabulary)")
    proposal_index: int | None = Field(None, ge=0, le=VOCABULARY_SIZE - 1, description="or as a vocabulary index")
    decoding: Decoding | None = Field(None, description="scored (default) or greedy; default: the server's")
    failure_threshold: float | None = Field(
        None, gt=0.0, lt=1.0, description="scored: flag a failure when P(Yes) reaches this; default: the checkpoint's "
                                          "(chosen on a held-out split, /v1/info details.failure_threshold), else 0.5")
    exact_probability: bool = Field(
        False, description="scored: compute P(Yes) on every call; by default a call whose upper bound on it is under "
                           "the threshold (most) gets its verdict from the bound (the same verdict) and reports the bound")
    previous: list[Annotated[int, Field(ge=0, le=VOCABULARY_SIZE - 1)]] = Field(
        default_factory=list, max_length=MAX_PREVIOUS,
        description="vocabulary indices of the instructions that ran at the last ticks, oldest first: an MCM trained "
                    "with a history (/v1/info details.history) is shown its last ones; others ignore them")

    @field_validator("proposal")
    @classmethod
    def _proposal_not_blank(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("proposal is empty")
        return value

    @model_validator(mode="after")
    def _one_proposal(self) -> "CorrectRequest":
        if (self.proposal is None) == (self.proposal_index is None):
            raise ValueError("proposal / proposal_index: give exactly one of them")
        return self


class CorrectResponse(StrictModel):
    failure: bool
    failure_type: str | None = Field(None, description="the taxonomy type the reflection names (phoenix/failures.py)")
    reflection: str | None
    goal: str | None = Field(None, description="the correction goal (turn 1, after its last 'I need to')")
    proposal: MatchedInstruction = Field(description="the proposal as understood")
    instruction: MatchedInstruction = Field(description="the decided instruction: the correction, or the proposal")
    turn1_text: str
    turn2_text: str | None
    failure_probability: float | None = Field(
        None, description="scored: P(some 'Yes.' answer) against 'No.'; None when the verdict came from failure_bound")
    failure_bound: float | None = Field(
        None, description="scored: an upper bound on that P(Yes), from the tokens every 'Yes.' answer opens with; "
                          "when it is under the threshold the answers are not scored (exact_probability: always scored)")
    failure_threshold: float | None = Field(None, description="scored: the P(Yes) at which a failure was flagged")
    decoding: Literal["scored", "greedy", "remote"]
    backend: str
    model: str
    checkpoint_id: str | None
    server_ms: float
    upstream_ms: float | None = None
