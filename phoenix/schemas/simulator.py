"""The simulator service's wire: sessions, observations, steps, tasks and privileged state."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, Field

from phoenix.schemas.common import StrictModel, vector
from phoenix.schemas.observation import Observation

ACTION_DIM = 7
MAX_ACTIONS_PER_STEP = 64

Action = Annotated[
    list[Annotated[float, Field(allow_inf_nan=False, ge=-1.0, le=1.0)]],
    Field(min_length=ACTION_DIM, max_length=ACTION_DIM, description="7-D OSC_POSE delta + gripper, each in [-1, 1]"),
]


class CreateSessionRequest(StrictModel):
    task: str = Field(min_length=1, max_length=64)
    seed: int | None = Field(default=None, ge=0, le=2**31 - 1)
    cameras: list[str] = Field(default_factory=lambda: ["agentview"], max_length=2)
    image_size: int = Field(default=84, ge=8, le=512)
    variant: str | None = Field(default=None, max_length=32)
    shadows: bool = Field(default=False, description="render shadows (a frame costs about 2x)")
    reflections: bool = Field(default=False, description="render floor/table reflections (a frame costs about 2x)")


class ResetRequest(StrictModel):
    seed: int | None = Field(default=None, ge=0, le=2**31 - 1)


class StepRequest(StrictModel):
    actions: Annotated[list[Action], Field(min_length=1, max_length=MAX_ACTIONS_PER_STEP)]
    return_observations: Literal["all"] | Annotated[int, Field(ge=1, le=MAX_ACTIONS_PER_STEP)] = Field(
        default=1,
        description="observations to return, oldest first: the last N executed steps' (default 1, the newest), "
        "or 'all' (one per executed step: what a 20 Hz policy's history needs)",
    )
    render: bool = Field(
        default=True,
        description="false: skip the cameras for these steps (a step whose frame no model reads, about 46 ms "
        "saved per 84x84 frame on 2 cores); their observations carry no images",
    )
    return_images: Literal["all"] | Annotated[int, Field(ge=0, le=MAX_ACTIONS_PER_STEP)] = Field(
        default="all",
        description="how many of the returned observations, the newest, carry images (the others carry "
        "proprio only, sparing their PNG work): 'all', or N, e.g. a policy's history H",
    )


class StepResponse(BaseModel):
    session_id: str
    observations: list[Observation] = Field(description="oldest first; the last is the current observation")
    reward: float
    done: bool
    success: bool
    steps_executed: int = Field(description="actions run; a chunk stops early when the episode ends")
    server_ms: float

    @property
    def observation(self) -> Observation:
        return self.observations[-1]


class CreateSessionResponse(StepResponse):
    task: str
    description: str
    horizon: int
    variant: str | None


class TaskDescription(BaseModel):
    name: str
    description: str
    horizon: int
    variants: dict[str, str] = Field(description="variant name -> its task text")


class ObjectState(BaseModel):
    pos: vector(3)  # type: ignore[valid-type]
    quat: vector(4)  # type: ignore[valid-type]
    grasped: bool


class PrivilegedStateResponse(BaseModel):
    """Simulator truth for scripted correctors; the endpoint is off unless enabled."""

    task: str
    step: int
    eef_pos: list[float]
    eef_quat: list[float]
    gripper_qpos: list[float]
    objects: dict[str, ObjectState]
    targets: dict[str, list[float]]
    table_height: float
    success: bool
    phase: str
    subgoal: str
    sim_state: list[float]
    server_ms: float


class OracleResponse(BaseModel):
    """The scripted corrector at a session's current state (privileged; computed server-side
    from the session's own model and state). Without a `proposal` only the oracle part is set."""

    step: int
    oracle_index: int = Field(description="the scripted expert's next motion (look-ahead annotation)")
    oracle_instruction: str
    phase: str = Field(description="the expert's phase, e.g. approach, grasp, carry")
    goal: str = Field(description="the expert's current subgoal: the correction goal")
    proposal: int | None = None
    disagreement: str | None = Field(None, description="how the proposal differs from the oracle")
    failure: bool | None = Field(None, description="the disagreement is a failure under the rule")
    failure_type: str | None = None
    reflection: str | None = None
    decided: int | None = Field(None, description="the oracle's instruction on a failure, else the proposal")
    rule: list[str] = Field(description="the disagreement kinds counted as failures")
    threshold: float
    server_ms: float
