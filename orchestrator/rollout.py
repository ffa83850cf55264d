"""The episode loop (Algorithm 1 of the paper) over four small interfaces.

    Environment  the simulator or a robot: reset, step a chunk, horizon, privileged state
    Instructor   the next motion instruction for the current frame (oracle, MPM, a person)
    Corrector    checks a proposed instruction and may replace it (the MCM; optional)
    Actor        the policy: observes every executed frame, acts on one instruction

Each has an in-process implementation (`orchestrator/local.py`) and an HTTP one over the
services' clients (`orchestrator/remote.py`); for the same seeds both give the same episode.
Per instruction tick (4 control steps at 20 Hz, i.e. 5 Hz):

    proposal = instructor(frame)
    decided  = corrector(frame, proposal) if a corrector else proposal
    chunk    = actor(decided)              # the actor has seen every frame since its last chunk
    frames   = env.step(chunk)             # one frame per executed control step

With `speculate`, the actor is asked for the proposal's chunk while the corrector checks the
proposal (`Speculation`): most proposals stand, and then the chunk is ready with the verdict;
a corrected one is asked for again. The episode is the serial order's, call for call.

A 20 Hz policy was trained on consecutive 20 Hz frames, so the actor gets every executed
step's frame (a real robot sends the frames of the chunk it just ran, oldest first).
Evaluation, correction-data collection and the orchestrator server are callers of `run_episode`
(the `stepped` clock: the simulator waits for the models) or of `orchestrator.realtime`'s
`run_episode_realtime` (the `realtime` clock: a wall-clock control loop, the models planning the
next tick in a thread while the current chunk runs).
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from phoenix.schemas.observation import Observation


class EpisodeAborted(Exception):
    """A part failed so that the episode cannot go on (the simulator or the policy refused, the
    MPM stayed away too long); the episode ends cleanly with this reason."""


class Unavailable(Exception):
    """A part gave no answer this tick (down, late); the loop may hold on (`HoldLast`)."""


@dataclass
class Frame:
    """One observation as arrays; `wire` keeps the message it came in as (so an HTTP actor
    forwards the simulator's PNGs instead of encoding them again)."""

    images: dict[str, np.ndarray]  # camera -> upright uint8 (S, S, 3)
    proprio: np.ndarray  # (9,) eef pos, eef quat xyzw, gripper qpos
    step: int
    wire: Observation | None = None


@dataclass
class StepOutcome:
    frames: list[Frame]  # one per executed control step, oldest first
    done: bool
    success: bool


class Environment(Protocol):
    horizon: int
    task_text: str  # what the task says, e.g. "stack the red cube on the green cube"

    def reset(self, seed: int) -> Frame: ...

    def step(self, actions: np.ndarray) -> StepOutcome:
        """Run the chunk (stopping early if the episode ends); every executed step's frame."""
        ...

    def sim_state(self) -> np.ndarray:
        """The simulator's flattened state (privileged: scripted oracles and correctors only)."""
        ...

    def close(self) -> None: ...


class Instructor(Protocol):
    def next_instruction(self, env: Environment, frame: Frame) -> int: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class Correction:
    failure: bool
    instruction: int  # the decided instruction: the proposal when there is no failure
    failure_type: str | None = None
    reflection: str | None = None
    goal: str | None = None
    disagreement: str | None = None  # scripted correctors: how the proposal differs from the oracle
    phase: str | None = None  # scripted correctors: the expert's phase at this tick
    oracle: int | None = None  # scripted correctors: the oracle look-ahead's instruction, failure or not
    judged: bool | None = None  # evaluation only: a privileged judge's verdict on the proposal (JudgedCorrector)
    error: str | None = None  # the corrector failed (down, late): the proposal stood


class Corrector(Protocol):
    def check(self, env: Environment, frame: Frame, proposal: int) -> Correction: ...

    def close(self) -> None: ...


class Actor(Protocol):
    def reset(self) -> None:
        """A new episode: forget the frame history."""
        ...

    def observe(self, frames: list[Frame]) -> None:
        """Frames since the last call, oldest first."""
        ...

    def act(self, instruction: int, seed: int) -> np.ndarray:
        """(chunk, 7) actions for the frames observed so far and one instruction."""
        ...

    def close(self) -> None: ...


@dataclass
class Tick:
    tick: int
    step: int  # control step at which the instruction was chosen
    proposal: int
    decided: int
    correction: Correction | None = None
    frame: Frame | None = None  # the frame the instruction was chosen from
    latency: dict[str, float] = field(default_factory=dict)  # ms: instructor, corrector, actor, env
    success: bool = False  # the task's success check after this tick's chunk
    late: bool = False  # realtime clock: its chunk missed its deadline, or a step of it fell behind the clock


@dataclass
class Episode:
    seed: int
    success: bool
    steps: int
    ticks: list[Tick] = field(default_factory=list)
    seconds: float = 0.0
    reason: str = ""  # success | horizon | max_steps | aborted: <why>
    # When recorded: (image, decided instruction, corrected?) per executed step; the last frame
    # (the outcome) has instruction None.
    frames: list[tuple[np.ndarray, int | None, bool]] = field(default_factory=list)
    # The realtime clock (orchestrator/realtime.py); all 0 in a stepped episode.
    late_ticks: int = 0  # ticks marked late
    held_steps: int = 0  # steps that ran a hold action while a chunk was late
    tail_steps: int = 0  # steps that repeated the previous chunk's last action while a chunk was late
    behind_steps: int = 0  # steps that started half a period or more after their time (the step or the machine was slow)

    @property
    def instructions(self) -> list[int]:
        return [t.decided for t in self.ticks]


def policy_seed(seed: int, tick: int) -> int:
    """The sampling-noise seed of a tick: the same episode gets the same noise in or out of process."""
    return seed * 10_000 + tick


def run_episode(
    env: Environment,
    instructor: Instructor,
    actor: Actor,
    seed: int,
    *,
    corrector: Corrector | None = None,
    max_steps: int | None = None,
    record_camera: str | None = None,
    on_tick: Callable[[Tick], None] | None = None,
    render: str = "all",
    speculate: bool = False,
) -> Episode:
    """One episode from `seed`, cut at `max_steps` (default: the horizon; a cut episode that has
    not succeeded is a failure). With `record_camera`, every step's frame of that camera is kept
    with the instruction it was executed under (for videos). The simulator waits for the models:
    the `stepped` clock (`orchestrator.realtime.run_episode_realtime` is the wall-clock one).
    `render="needed"`: each chunk's steps before the actor's last `history_length` are run
    without rendering (no model reads their frames; a video, when recorded, still gets every
    frame), as in the realtime clock; the environment's `step` must take `render=`.
    `speculate`: the proposal's chunk is asked for while the corrector checks it (`Speculation`;
    only with a corrector, whose check must not use the actor)."""
    history = None if record_camera is not None else history_to_render(env, actor, render)
    start = time.perf_counter()
    limit, frame, episode = begin_episode(env, actor, seed, max_steps)
    speculation = Speculation(actor) if speculate and corrector is not None else None
    try:
        _loop(env, instructor, actor, corrector, seed, limit, frame, episode, record_camera, on_tick, history,
              speculation)
    except EpisodeAborted as exc:
        episode.reason = f"aborted: {exc}"
    finally:
        if speculation is not None:
            speculation.close()
    return finish_episode(episode, env, start)


def begin_episode(env: Environment, actor: Actor, seed: int, max_steps: int | None) -> tuple[int, Frame, Episode]:
    """Reset the environment and the actor (which sees the first frame): the step limit, the
    first frame and the empty episode."""
    limit = min(env.horizon, max_steps or env.horizon)
    frame = env.reset(seed)
    actor.reset()
    actor.observe([frame])
    return limit, frame, Episode(seed=seed, success=False, steps=0)


def finish_episode(episode: Episode, env: Environment, start: float) -> Episode:
    """The reason an episode that was not aborted ended, and its wall time since `start`."""
    if not episode.reason:
        episode.reason = "success" if episode.success else ("horizon" if episode.steps >= env.horizon else "max_steps")
    episode.seconds = time.perf_counter() - start
    return episode


def decide(env: Environment, instructor: Instructor, corrector: Corrector | None, frame: Frame,
           on_proposal: Callable[[int], None] | None = None) -> tuple[int, Correction | None, int, dict[str, float]]:
    """One tick's instruction: the instructor's proposal, the corrector's verdict on it (None
    without a corrector), the decided instruction, and the ms each took. `on_proposal` hears the
    proposal before the corrector is asked (a speculative chunk starts there)."""
    t0 = time.perf_counter()
    proposal = instructor.next_instruction(env, frame)
    t1 = time.perf_counter()
    if on_proposal is not None:
        on_proposal(proposal)
    correction = corrector.check(env, frame, proposal) if corrector is not None else None
    decided = correction.instruction if correction is not None and correction.failure else proposal
    latency = {"instructor": (t1 - t0) * 1e3}
    if corrector is not None:
        latency["corrector"] = (time.perf_counter() - t1) * 1e3
    return proposal, correction, decided, latency


RENDER = ("all", "needed")  # every step's frames, or only those a model reads


def history_to_render(env: Environment, actor: Actor, render: str) -> int | None:
    """None: render every step; else the actor's history length (render="needed": only the
    frames a model reads are rendered)."""
    if render == "all":
        return None
    if render not in RENDER:
        raise ValueError(f"render: must be {' or '.join(map(repr, RENDER))}, got {render!r}")
    history = getattr(actor, "history_length", None)
    if "render" not in inspect.signature(env.step).parameters or not history:
        raise ValueError("render='needed': the environment's step must take render= and the actor must say its "
                         "history_length")
    return int(history)


def step_chunk(env: Environment, chunk: np.ndarray, history: int | None) -> StepOutcome:
    """Run a chunk; with `history`, the steps before its last `history` skip the cameras."""
    blind = 0 if history is None else max(0, len(chunk) - history)
    if not blind:
        return env.step(chunk)
    first = env.step(chunk[:blind], render=False)
    if first.done:
        return first
    rest = env.step(chunk[blind:])
    return StepOutcome(first.frames + rest.frames, rest.done, rest.success)


class Speculation:
    """The actor's chunk for a tick's proposal, asked for on a thread while the corrector checks
    the proposal. Most proposals stand, and then the chunk is ready when the verdict is (the
    tick costs the longer of the two calls, not their sum: the MCM and the policy are separate
    servers); a corrected proposal's chunk is dropped and the decided instruction asked for.
    A chunk depends only on the frames observed, the instruction and the seed, so the episode
    is the serial order's. The actor is never called twice at once: the second call waits for
    the first. Latency: `actor` is the used call's ms, `actor_discarded` a dropped call's."""

    def __init__(self, actor: Actor) -> None:
        self.actor = actor
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="speculative-chunk")
        self.pending: tuple[int, int, Future] | None = None

    def _timed(self, instruction: int, seed: int) -> tuple[np.ndarray, float]:
        t = time.perf_counter()
        return self.actor.act(instruction, seed), (time.perf_counter() - t) * 1e3

    def start(self, instruction: int, seed: int) -> None:
        self.pending = (instruction, seed, self.pool.submit(self._timed, instruction, seed))

    def chunk(self, decided: int, seed: int) -> tuple[np.ndarray, dict[str, float]]:
        """The chunk for `decided` and its latency entries."""
        if self.pending is None:
            chunk, ms = self._timed(decided, seed)
            return chunk, {"actor": ms}
        (instruction, started_seed, future), self.pending = self.pending, None
        if (instruction, started_seed) == (decided, seed):
            chunk, ms = future.result()  # its failure is the serial order's failure
            return chunk, {"actor": ms}
        t = time.perf_counter()
        try:
            _, dropped = future.result()
        except EpisodeAborted:  # the serial order would never have asked for it
            dropped = (time.perf_counter() - t) * 1e3
        chunk, ms = self._timed(decided, seed)
        return chunk, {"actor": ms, "actor_discarded": dropped}

    def drop(self) -> None:
        """Forget a started chunk once it has finished (its tick ended before needing it)."""
        if self.pending is not None:
            (_, _, future), self.pending = self.pending, None
            future.exception()

    def close(self) -> None:
        """Wait for a chunk still running (the actor may be closed next)."""
        self.pending = None
        self.pool.shutdown(wait=True)


def _loop(env: Environment, instructor: Instructor, actor: Actor, corrector: Corrector | None, seed: int, limit: int,
          frame: Frame, episode: Episode, record_camera: str | None, on_tick: Callable[[Tick], None] | None,
          history: int | None = None, speculation: Speculation | None = None) -> None:
    done = False
    while not done and episode.steps < limit:
        index = len(episode.ticks)
        tick_seed = policy_seed(seed, index)
        start = (lambda p: speculation.start(p, tick_seed)) if speculation is not None else None
        proposal, correction, decided, latency = decide(env, instructor, corrector, frame, start)
        if speculation is not None:
            chunk, spent = speculation.chunk(decided, tick_seed)
        else:
            t2 = time.perf_counter()
            chunk = actor.act(decided, tick_seed)
            spent = {"actor": (time.perf_counter() - t2) * 1e3}
        chunk = chunk[: limit - episode.steps]
        t3 = time.perf_counter()
        outcome = step_chunk(env, np.clip(chunk, -1.0, 1.0), history)
        t4 = time.perf_counter()
        latency.update(spent, env=(t4 - t3) * 1e3)
        if record_camera is not None:
            before = [frame, *outcome.frames[:-1]]  # the frame each action was chosen from
            episode.frames.extend((f.images[record_camera], decided, decided != proposal) for f in before)
        actor.observe(outcome.frames)
        tick = Tick(index, frame.step, proposal, decided, correction, frame, latency, outcome.success)
        episode.ticks.append(tick)
        if on_tick is not None:
            on_tick(tick)
        frame = outcome.frames[-1]
        episode.steps = frame.step
        done, episode.success = outcome.done, outcome.success
    if record_camera is not None:
        episode.frames.append((frame.images[record_camera], None, False))


class HoldLast:
    """An instructor that survives its inner one going quiet: when it is `Unavailable`, the last
    instruction is held for at most `max_held` ticks in a row, then the episode is aborted."""

    def __init__(self, inner: Instructor, max_held: int = 5) -> None:
        self.inner, self.max_held = inner, max_held
        self.last: int | None = None
        self.held = 0
        self.held_total = 0

    def next_instruction(self, env: Environment, frame: Frame) -> int:
        try:
            self.last = self.inner.next_instruction(env, frame)
            self.held = 0
            return self.last
        except Unavailable as exc:
            self.held += 1
            self.held_total += 1
            if self.last is None or self.held > self.max_held:
                raise EpisodeAborted(f"instructor unavailable for {self.held} tick(s): {exc}") from None
            return self.last

    def close(self) -> None:
        self.inner.close()
