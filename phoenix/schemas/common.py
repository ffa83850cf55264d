"""Wire types every service uses: finite floats, fixed-length vectors, health and info."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
MAX_TASK_CHARS = 500


def _task_text(value: str) -> str:
    value = " ".join(value.split())
    if not value:
        raise ValueError("task is empty")
    return value


TaskText = Annotated[str, Field(max_length=MAX_TASK_CHARS, description='task text, e.g. "stack the red cube on the '
                                                                       'green cube"'), AfterValidator(_task_text)]


def vector(n: int) -> type:
    """A list of exactly n finite floats."""
    return Annotated[list[FiniteFloat], Field(min_length=n, max_length=n)]


class StrictModel(BaseModel):
    """Unknown fields are an error, so a typo in a client is caught rather than ignored."""

    model_config = ConfigDict(extra="forbid")


class Health(BaseModel):
    status: str = "ok"


class ServiceInfo(BaseModel):
    service: str
    version: str
    vocabulary_hash: str
    vocabulary_size: int
    details: dict = Field(default_factory=dict)


class FieldErrorItem(BaseModel):
    field: str
    message: str


class ErrorResponse(BaseModel):
    """Every Phoenix error: `detail` is `field: message`; `errors` lists them one by one."""

    detail: str
    errors: list[FieldErrorItem] = Field(default_factory=list)


MatchMethod = Literal["index", "exact", "parsed", "embedding", "scored"]


class MatchedInstruction(BaseModel):
    """Which vocabulary entry, and how it was reached: `index` (given as an index), `exact`
    (the text was a vocabulary entry), `parsed` (our parser read its directions and gripper),
    `embedding` (nearest entry by text-embedding similarity) or `scored` (a model scored every
    entry and this one won, so no text was matched)."""

    index: int = Field(..., ge=0)
    text: str = Field(..., description="the vocabulary entry")
    match: MatchMethod
    similarity: float | None = Field(None, description="text-embedding similarity, when match is embedding")

    @classmethod
    def of_index(cls, index: int) -> "MatchedInstruction":
        """An entry given by its index."""
        from phoenix.vocabulary import VOCABULARY

        return cls(index=index, text=VOCABULARY[index], match="index")
