"""Wire types every service uses: finite floats, fixed-length vectors, health and info."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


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


class ErrorResponse(BaseModel):
    detail: str
