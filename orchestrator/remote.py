"""HTTP implementations of the loop's interfaces, adapting the services' clients: the
simulator (or anything that speaks its API, a robot bridge), the policy server and the MPM
server. For the same seeds they give the same episode as `orchestrator/local.py`: frames travel
as lossless PNG, actions and proprio as JSON floats, and the policy's sampling noise is seeded
per tick by the loop.

Which frames cross the wire: the simulator answers every executed step's observation
(`return_observations="all"`), with images for the newest H of them when the environment is
built with `image_history=H` (no step's frame older than the policy's history is read by any
model), and the policy's session receives the newest H with the next act, oldest first, so its
H-frame history holds consecutive 20 Hz frames as in training.
"""

from __future__ import annotations

import functools
import re

import numpy as np

from orchestrator.recent import RecentInstructions
from orchestrator.rollout import Correction, EpisodeAborted, Frame, StepOutcome, Unavailable
from phoenix.schemas.mcm import MAX_PREVIOUS
from phoenix.schemas.observation import Observation
from phoenix.client import ServiceClientError
from services.mcm.client import MCMClient
from services.mpm.client import MPMClient
from services.policy.client import PolicyClient, observation_from_arrays
from services.simulator.client import SimulatorClient, decode_observation


def _frame(obs: Observation, previous: Frame | None = None) -> Frame:
    """An observation sent without images (a step not rendered, or older than the images asked
    for) carries `previous`'s, as an in-process environment's unrendered steps keep the last
    rendered images; nothing is decoded twice."""
    if not obs.images and previous is not None and previous.wire is not None and previous.wire.images:
        obs = obs.model_copy(update={"images": previous.wire.images})
        return Frame(images=previous.images, proprio=obs.proprio.flat(), step=obs.step or 0, wire=obs)
    decoded = decode_observation(obs)
    return Frame(images=decoded.images, proprio=decoded.proprio, step=obs.step or 0, wire=obs)


def _wire(frame: Frame) -> Observation:
    return frame.wire if frame.wire is not None else observation_from_arrays(frame.images, frame.proprio, frame.step)


class RemoteEnvironment:
    """One simulator session; `sim_state` needs a server started with --privileged. `seed`
    seeds the session's construction, as in `LocalEnvironment`. `image_history` N: each step
    call brings images for its newest N frames only (the policy's history H is what the models
    read; the older frames carry the previous images, so a video needs None, every frame)."""

    def __init__(self, client: SimulatorClient, task: str, *, variant: str | None = None,
                 cameras: tuple[str, ...] = ("agentview",), image_size: int = 84, seed: int | None = None,
                 image_history: int | None = None) -> None:
        self.client = client
        created = client.create_session(task, seed=seed, cameras=cameras, image_size=image_size, variant=variant)
        self.session_id = created.session_id
        self.horizon = created.horizon
        self.task_text = created.description
        self.return_images = "all" if image_history is None else int(image_history)
        self.last: Frame | None = None

    def reset(self, seed: int) -> Frame:
        self.last = _frame(self.client.reset(self.session_id, seed).observation)
        return self.last

    def step(self, actions: np.ndarray, render: bool = True) -> StepOutcome:
        """`render=False`: the simulator skips the cameras; the frames keep the last rendered images."""
        try:
            answer = self.client.step(self.session_id, actions, return_observations="all", render=render,
                                      return_images=self.return_images)
        except ServiceClientError as exc:  # never retried: the chunk may have run
            raise EpisodeAborted(f"simulator step failed: {exc}") from None
        frames = []
        for obs in answer.observations:
            self.last = _frame(obs, self.last)
            frames.append(self.last)
        return StepOutcome(frames, answer.done, answer.success)

    def sim_state(self) -> np.ndarray:
        return np.asarray(self.client.privileged(self.session_id).sim_state)

    def close(self) -> None:
        self.client.close_session(self.session_id)


REFUSED = (400, 413, 422)  # statuses a server answers before touching a session


class PolicyRefused(EpisodeAborted):
    """The policy server refused an act for what it was sent (a 4xx): the session's history is
    as it was. `field` names the frame by its index among those observed since the last chunk."""

    def __init__(self, message: str, status: int, field: str | None, detail: str) -> None:
        super().__init__(message)
        self.status, self.field, self.detail = status, field, detail


def _shift_field(field: str | None, offset: int) -> str | None:
    """'observations.2.images' of the frames sent -> the index among the frames observed."""
    match = re.match(r"observations\.(\d+)", field or "")
    if not match or not offset:
        return field
    return f"observations.{int(match.group(1)) + offset}{field[match.end():]}"


class RemotePolicyActor:
    """A policy-server session: the frames observed since the last chunk go with the next act.

    A refused act (4xx) leaves the frames waiting for the next one, since none entered the
    session's history; after any other failure (a timeout, a 5xx) whether they did is unknown,
    so every later act aborts until `reset` (the speculative chunk's retry relies on both)."""

    def __init__(self, client: PolicyClient, *, sampler: str | None = None, steps: int | None = None) -> None:
        self.client = client
        self.options = {k: v for k, v in (("sampler", sampler), ("steps", steps)) if v is not None}
        self.session_id = client.create_session()
        self.pending: list[Observation] = []
        self.lost: str | None = None  # why the session's history is no longer known

    @functools.cached_property
    def history_length(self) -> int:
        """The frames each chunk reads (the realtime clock's render="needed" renders only those)."""
        return int(self.client.info()["details"]["history"])

    def reset(self) -> None:
        self.client.reset_session(self.session_id)
        self.pending, self.lost = [], None

    def observe(self, frames: list[Frame]) -> None:
        self.pending.extend(_wire(f) for f in frames)

    def observe_wire(self, observations: list[Observation]) -> None:
        """Frames that are already wire observations (a robot's, through the control endpoint)."""
        self.pending.extend(observations)

    def drop_pending(self) -> None:
        """Forget frames that were refused (their sender sends new ones)."""
        self.pending = []

    def act(self, instruction: int, seed: int) -> np.ndarray:
        if self.lost is not None:
            raise EpisodeAborted(f"policy failed: the session's history is unknown since: {self.lost}")
        try:
            history = self.history_length
        except ServiceClientError as exc:
            raise EpisodeAborted(f"policy failed: no /v1/info: {exc}") from None
        # The server's session keeps the newest H frames: older ones would only be decoded and dropped.
        observed, self.pending = self.pending, []
        sent = observed[-history:]
        try:
            answer = self.client.act(sent, instruction=instruction, session_id=self.session_id, seed=seed, **self.options)
        except ServiceClientError as exc:
            if exc.status in REFUSED:  # nothing entered the session's history
                self.pending = observed
                raise PolicyRefused(f"policy failed: {exc}", exc.status,
                                    _shift_field(exc.field, len(observed) - len(sent)), exc.detail) from None
            self.lost = str(exc)
            raise EpisodeAborted(f"policy failed: {exc}") from None
        return np.asarray(answer.actions, dtype=np.float64)

    def close(self) -> None:
        self.client.delete_session(self.session_id)


class RemoteMPMInstructor:
    """The MPM server's instruction for the frame of `camera` (sent as the simulator's PNG)."""

    def __init__(self, client: MPMClient, task_text: str, camera: str | None = None, decoding: str | None = None) -> None:
        """`camera` None: the one the server's MPM learned from (its `/v1/info`); the environment
        must render it."""
        self.client, self.task_text, self.decoding = client, task_text, decoding
        self.camera = camera or served_camera(client)

    def next_instruction(self, env, frame: Frame) -> int:
        image = frame.wire.images[self.camera] if frame.wire is not None else frame.images[self.camera]
        try:
            return self.client.motion(image, self.task_text, self.decoding).instruction.index
        except ServiceClientError as exc:  # down, late or refusing: the loop may hold the last instruction
            raise Unavailable(str(exc)) from None

    def close(self) -> None:
        pass


class RemoteOracleInstructor:
    """The scripted expert's next motion, from the simulator's oracle route (--privileged)."""

    def __init__(self, threshold: float = 0.3) -> None:
        self.threshold = threshold

    def next_instruction(self, env: RemoteEnvironment, frame: Frame) -> int:
        try:
            return env.client.oracle(env.session_id, threshold=self.threshold).oracle_index
        except ServiceClientError as exc:
            raise EpisodeAborted(f"oracle failed (is the simulator --privileged?): {exc}") from None

    def close(self) -> None:
        pass


class RemoteScriptedCorrector:
    """The scripted corrector computed by the simulator server at the session's own state."""

    def __init__(self, threshold: float = 0.3, kinds: str = "all") -> None:
        self.threshold, self.kinds = threshold, kinds

    def check(self, env: RemoteEnvironment, frame: Frame, proposal: int) -> Correction:
        v = env.client.oracle(env.session_id, proposal, threshold=self.threshold, kinds=self.kinds)
        return Correction(failure=bool(v.failure), instruction=int(v.decided), failure_type=v.failure_type,
                          reflection=v.reflection, goal=v.goal, disagreement=v.disagreement, phase=v.phase,
                          oracle=v.oracle_index)

    def close(self) -> None:
        pass


def served_camera(client: MPMClient | MCMClient | None) -> str:
    """The camera the served MPM or MCM learned from; agentview without a server, or when it
    cannot say now (down: its calls will report that, tick by tick)."""
    try:
        return client.camera() if client is not None else "agentview"
    except ServiceClientError:
        return "agentview"


class RemoteMCMCorrector:
    """The MCM server as the loop's Corrector. An MCM that is down or refuses does not stop the
    episode: the tick runs the MPM's proposal and the correction says why (`error`)."""

    def __init__(self, client: MCMClient, task_text: str, camera: str | None = None, decoding: str | None = None) -> None:
        """`camera` None: the one the server's MCM learned from (its `/v1/info`); the environment
        must render it."""
        self.client, self.task_text, self.decoding = client, task_text, decoding
        self.camera = camera or served_camera(client)
        # Up to what a request may carry: the server keeps as many as its MCM was trained with
        # (none for most), so the corrector need not ask it, and a server down at the start costs nothing.
        self.recent = RecentInstructions(MAX_PREVIOUS)

    def check(self, env, frame: Frame, proposal: int) -> Correction:
        image = frame.wire.images[self.camera] if frame.wire is not None else frame.images[self.camera]
        previous = self.recent.before(frame.step)
        try:
            v = self.client.correct(image, self.task_text, proposal, self.decoding, previous=previous or None)
        except ServiceClientError as exc:
            self.recent.ran(proposal)
            return Correction(failure=False, instruction=proposal, error=str(exc))
        self.recent.ran(v.instruction.index)
        return Correction(failure=v.failure, instruction=v.instruction.index, failure_type=v.failure_type,
                          reflection=v.reflection, goal=v.goal)

    def close(self) -> None:
        pass
