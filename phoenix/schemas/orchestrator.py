"""The orchestrator's wire: episodes it runs against the simulator (their state, their tick
events), and control sessions through which an external robot controller sends its own
observations and gets action chunks back.

Episodes: `POST /v1/episodes` starts one in the background; `GET /v1/episodes/{id}/events` is a
server-sent-event stream of `TickEvent`s (`event: tick`, `id:` the tick index) ending with one
`EndEvent` (`event: end`). Control: `POST /v1/control/sessions`, then per chunk
`POST /v1/control/sessions/{id}/step` with the frames observed since the last call (the shared
`Observation`, what the simulator returns) -> `ControlStepResponse`: the chunk, already clipped to
the session's workspace and per-step limit, and a deadline after which the robot must hold.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, Field, model_validator

from phoenix.schemas.common import MatchedInstruction, StrictModel, TaskText, vector
from phoenix.schemas.observation import CameraName, Observation

Method = Literal["motion", "phoenix", "oracle", "human"]
Clock = Literal["stepped", "realtime"]
ControlMethod = Literal["motion", "phoenix"]
EpisodeState = Literal["running", "done", "stopped", "failed"]
MAX_CONTROL_FRAMES = 16  # what the policy keeps of a history; more would be dropped unseen


class StartEpisodeRequest(StrictModel):
    task: str = Field(min_length=1, max_length=64, description="a simulator task name, e.g. Lift (the simulator's GET /v1/tasks)")
    variant: str | None = Field(default=None, max_length=32)
    method: Method = Field(description="motion: the MPM alone; phoenix: MPM + MCM; oracle: the scripted expert's "
                                       "instruction every tick (needs a --privileged simulator); human: the MPM proposes, "
                                       "the MCM advises and a person at the console decides")
    seed: int = Field(ge=0, le=2**31 - 1)
    max_steps: int | None = Field(default=None, ge=1, le=10_000, description="cut the episode here (default: the task's horizon)")
    human_every: int = Field(default=0, ge=0, le=10_000, description="human: also wait for the person every k ticks "
                             "(0: only at the ticks the MCM flags)")
    human_timeout_s: float = Field(default=10.0, gt=0.0, le=600.0, description="human: how long a tick waits for the "
                                   "person before the proposal stands")
    clock: Clock = Field(default="stepped", description="stepped: the simulator waits for the models; realtime: a "
                         "wall-clock loop at rate_hz, the next tick planned while the current chunk runs, a late chunk "
                         "replaced by holding still")
    rate_hz: float = Field(default=20.0, gt=0.0, le=1000.0, description="realtime: actions per second")
    render: Literal["all", "needed"] = Field(default="all", description="'all' renders every step's frames; "
                                             "'needed' only those the next plan reads (realtime: a camera that keeps "
                                             "up at 20 Hz where rendering every step does not; stepped: half the "
                                             "rendering of a 4-step chunk)")


class Verdict(BaseModel):
    """A corrector's answer about one proposal (the MCM's, when it advises a person)."""

    failure: bool
    instruction: MatchedInstruction | None = Field(default=None, description="the corrected instruction (the proposal "
                                                   "when there is no failure)")
    failure_type: str | None = None
    reflection: str | None = None
    goal: str | None = None
    error: str | None = Field(default=None, description="the corrector did not answer")


class TickEvent(BaseModel):
    tick: int
    step: int = Field(description="control step at which the instruction was chosen")
    proposal: MatchedInstruction = Field(description="the instructor's instruction (MPM or oracle)")
    decided: MatchedInstruction = Field(description="the instruction the policy ran: the correction on a failure")
    decided_by: str = Field(description="instructor, or the corrector that replaced the proposal")
    failure: bool
    failure_type: str | None = None
    reflection: str | None = None
    goal: str | None = None
    corrector_error: str | None = Field(default=None, description="the MCM did not answer: the proposal stood")
    latency_ms: dict[str, float] = Field(description="instructor, corrector, actor, env")
    success: bool = Field(description="the task's success check after this tick's chunk")
    late: bool = Field(default=False, description="realtime clock: the chunk missed its deadline or fell behind the clock")
    frame_url: str | None = Field(default=None, description="the frame the instruction was chosen from (PNG)")
    operator: str | None = Field(default=None, description="the person who decided this tick (decided_by human)")
    human_action: str | None = Field(default=None, description="override | accept | reject, when a person decided")
    advice: Verdict | None = Field(default=None, description="the MCM's own verdict, when a person could overrule it")


class EndEvent(BaseModel):
    state: EpisodeState
    success: bool
    steps: int
    reason: str


class EpisodeSummary(BaseModel):
    episode_id: int = Field(description="the episode's id in the correction log")
    task: str
    variant: str | None
    method: Method
    seed: int
    max_steps: int | None
    clock: Clock = "stepped"
    state: EpisodeState
    success: bool | None = Field(description="None while running")
    steps: int = Field(description="control steps run; while running, the step the latest tick started at")
    reason: str | None = Field(description="success | horizon | max_steps | stopped | aborted: ... | failed: ...")
    tick_count: int
    started: float = Field(description="server wall-clock time (s since the epoch)")
    ended: float | None


class EpisodeDetail(EpisodeSummary):
    ticks: list[TickEvent]


class EpisodeList(BaseModel):
    episodes: list[EpisodeSummary]


class Workspace(StrictModel):
    """An axis-aligned box for the end effector, in metres in the robot base frame (`eef_pos`)."""

    min: vector(3)  # type: ignore[valid-type]
    max: vector(3)  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _ordered(self) -> "Workspace":
        if any(lo >= hi for lo, hi in zip(self.min, self.max)):
            raise ValueError(f"min must be below max on every axis, got min {self.min} max {self.max}")
        return self


class ControlSessionRequest(StrictModel):
    task: TaskText
    method: ControlMethod = Field(default="motion", description="motion: the MPM's instruction; phoenix: checked by the MCM")
    camera: CameraName | None = Field(default=None, description="the camera the MPM looks at; default: the one the "
                                      "served MPM learned from (the MCM looks through the camera it learned from; "
                                      "the response's `cameras` lists every image a step must carry)")
    workspace: Workspace | None = Field(default=None, description="clip every chunk so the end effector stays inside")
    max_delta: float | None = Field(default=None, gt=0.0, le=1.0, description="per-step limit on each arm component "
                                    "(xyz, rotation) of an action, in the action's normalised units")
    position_scale_m: float = Field(default=0.05, gt=0.0, le=1.0, description="metres of travel per unit of xyz action "
                                    "(robosuite's OSC_POSE output_max); predicts positions for the workspace check")
    seed: int = Field(default=0, ge=0, le=2**31 - 1, description="seeds the policy's sampling noise, per tick")


class ControlSessionResponse(BaseModel):
    session_id: str
    episode_id: int = Field(description="where this session's ticks are in the correction log (method 'control')")
    task: str
    method: ControlMethod
    chunk_budget_s: float = Field(description="each chunk's deadline is its answer's time plus this")
    workspace: Workspace | None
    max_delta: float | None
    cameras: list[str] = Field(default_factory=list, description="the images every step's newest frame must carry: the "
                               "MPM's camera, the policy's, and for phoenix the camera the MCM learned from")


class ControlStepRequest(StrictModel):
    observations: list[Observation] = Field(min_length=1, max_length=MAX_CONTROL_FRAMES,
                                            description="every frame since the last call, oldest first")


class CorrectionInfo(BaseModel):
    failure: bool
    failure_type: str | None = None
    reflection: str | None = None
    goal: str | None = None
    error: str | None = Field(default=None, description="the MCM did not answer: the proposal stood")


class ControlStepResponse(BaseModel):
    hold: bool = Field(description="true: execute nothing (the session was stopped, or no chunk could be made)")
    reason: str | None = None
    tick: int | None = None
    actions: list[list[float]] = Field(default_factory=list, description="chunk x 7, after clipping; run at 20 Hz")
    clipped: bool = Field(default=False, description="the workspace or the per-step limit changed some action")
    proposal: MatchedInstruction | None = None
    instruction: MatchedInstruction | None = Field(default=None, description="the instruction the chunk was made for")
    correction: CorrectionInfo | None = None
    latency_ms: dict[str, float] = Field(default_factory=dict, description="round trip per server: mpm, mcm, policy")
    server_ms: float | None = None
    deadline: float | None = Field(default=None, description="server wall-clock time (s since the epoch) after which "
                                   "the robot must hold instead of running what is left of the chunk")
    budget_s: float | None = Field(default=None, description="the same deadline as seconds from this answer")


class StopResponse(BaseModel):
    id: str
    state: str


# -- the operator console: human decisions ------------------------------------------------------
OperatorName = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[^\x00-\x1f<>]+$",
                                    description="the person's name, kept with every action in the log")]
ControlKey = Annotated[str, Field(min_length=8, max_length=128, description="the key POST .../controls gave the holder")]


class TakeControlsRequest(StrictModel):
    operator: OperatorName
    force: bool = Field(default=False, description="take the controls from whoever holds them")


class ControlsRequest(StrictModel):
    """Any action of the holder of an episode's controls (pause, resume, step, accept, reject, release)."""

    key: ControlKey


class OverrideRequest(StrictModel):
    """A full correction of the next (or the waiting) tick: what runs and why."""

    key: ControlKey
    instruction: int = Field(ge=0, le=36, description="the vocabulary index to run")
    failure_type: str = Field(min_length=1, max_length=64, description="one of the taxonomy's failure types "
                              "(GET /v1/console/taxonomy)")
    goal: str = Field(min_length=1, max_length=200, description="the correction goal, e.g. a subgoal of the task")
    reflection: str | None = Field(default=None, max_length=400, description="default: the failure type's template "
                                   "filled from the goal")


class PendingTick(BaseModel):
    """A tick waiting for the person: the proposal and the MCM's verdict are in, nothing has run."""

    tick: int
    step: int
    proposal: MatchedInstruction
    advice: Verdict | None = Field(description="the MCM's verdict (None: no MCM in this episode)")
    why: Literal["paused", "flagged", "every"]
    deadline: float | None = Field(description="server time (s since the epoch) after which the default stands; "
                                   "None: paused, waits until told")
    default: MatchedInstruction = Field(description="what runs when the tick is released without a decision")
    frame_url: str


class ConsoleState(BaseModel):
    episode_id: int
    method: Method
    paused: bool
    operator: str | None = Field(description="who holds the controls (None: nobody)")
    operator_since: float | None
    waiting: PendingTick | None
    queued_override: MatchedInstruction | None = Field(description="an override waiting for the next tick")
    human_every: int
    human_timeout_s: float
    version: int = Field(description="increases with every change (the event stream sends `state` on each)")


class ControlsResponse(BaseModel):
    state: ConsoleState
    key: str | None = Field(default=None, description="only to the taker: send it with every action")


class VocabularyEntry(BaseModel):
    index: int
    text: str
    directions: list[str] = Field(description="one or two direction words; empty for the slight adjustment")
    gripper: Literal["open", "closed"] | None


class FailureTypeInfo(BaseModel):
    name: str
    template: str


class TaskInfo(BaseModel):
    name: str
    description: str
    horizon: int
    variants: list[str]


class ConsoleOptions(BaseModel):
    vocabulary: list[VocabularyEntry]
    directions: list[str]
    failure_types: list[FailureTypeInfo]
    tasks: list[TaskInfo]
    methods: list[Method] = Field(description="what this orchestrator's servers can run")


class Taxonomy(BaseModel):
    task: str
    variant: str | None
    failure_types: list[FailureTypeInfo]
    subgoals: list[str] = Field(description="the task's expert subgoals, then goals seen in this log")


class ReflectionResponse(BaseModel):
    failure_type: str
    goal: str
    reflection: str


# -- review: the log --------------------------------------------------------------------------
class LogEpisode(BaseModel):
    episode_id: int
    run_id: int
    task: str
    variant: str | None
    seed: int
    method: str
    started: float
    ended: float | None
    success: bool | None
    steps: int | None
    reason: str | None
    ticks: int
    corrections: int = Field(description="ticks whose instruction was replaced (by the MCM or a person)")
    human_decisions: int
    operators: list[str]


class LogEpisodeList(BaseModel):
    episodes: list[LogEpisode]


class HumanActionInfo(BaseModel):
    action: str
    operator: str
    time: float
    advice: Verdict | None = None


class TimelineTick(BaseModel):
    tick: int
    step: int
    proposal: MatchedInstruction
    decided: MatchedInstruction
    decided_by: str
    failure: bool
    failure_type: str | None
    reflection: str | None
    goal: str | None
    corrector_error: str | None
    latency_ms: dict[str, float]
    success: bool
    frame_url: str | None
    human: HumanActionInfo | None


class Timeline(BaseModel):
    episode: LogEpisode
    ticks: list[TimelineTick]


# -- review: result pictures (evaluation tables, lifelong curves) ------------------------------
ResultKind = Literal["table", "lifelong", "other"]


class ResultPicture(BaseModel):
    index: int = Field(description="its place in this listing: `GET /v1/results/{index}` serves it")
    root: int = Field(description="which folder it was found under: 0 the run directory, then each --results in order")
    path: str = Field(description="relative to that folder (`GET /v1/results/{root}/{path}` serves it too)")
    kind: ResultKind = Field(description="table: `phoenix eval table`'s table.png; lifelong: `phoenix lifelong`'s "
                                         "lifelong.png; other: any other PNG")
    modified: float = Field(description="the file's modification time, seconds since the epoch")
    url: str
    markdown: str | None = Field(default=None, description="the table beside it (table.md, lifelong.md), when present")


class ResultList(BaseModel):
    roots: list[str] = Field(description="the folders searched, the run directory first")
    results: list[ResultPicture] = Field(description="newest first")
