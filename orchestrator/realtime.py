"""The `realtime` clock: Algorithm 1 as a wall-clock control loop, as a real robot runs it.

`orchestrator.rollout.run_episode` is the `stepped` clock: the simulator waits while the models
think. Here the robot does not wait. One action is executed per period (1/`rate_hz`, 20 Hz by
default) on absolute deadlines, while a planner thread works out the next tick on the newest
observation:

    main thread (the clock)                       planner thread (one tick ahead)
    every period: sleep to the deadline,          actor.observe(frames since the last plan)
      run the next action, env.step(1 action)     proposal = instructor(frame)
    `lead` periods before chunk k runs out:       decided  = corrector(frame, proposal)
      plan k+1 on the newest frame                chunk    = actor.act(decided, policy_seed(seed, k))
    chunk k runs out: take chunk k+1 if ready

A plan starts `lead` control periods before the running chunk runs out (2 by default), on the
newest frame: the models get 2 periods (200 ms at 10 Hz) and the instruction comes from a frame
2-3 steps old. A lead of the chunk's length starts it as the running chunk starts: a whole
chunk's time, but a frame one chunk old; on Stack_D0 at 10 Hz (docs/benchmarks.md) that lost 3
of the 4 episodes the stepped clock won, where a lead of 2 kept them with 96% of ticks on time.
Tick 0 is planned before the clock
starts (the robot is at rest at reset). A chunk not ready when the one before has run out makes
its tick late; until it arrives every period runs a substitute, counted: `late="hold"` a hold
action (zero deltas, the gripper command of the last executed action: the arm stops where it is),
`late="tail"` the previous chunk's tail, its last action again (the commanded motion goes on).
Chunks run whole, so the previous chunk has no unexecuted actions left to run instead. A
late chunk then runs whole from its first action. A step that starts half a period or more after
its deadline (the step before it, or the machine, was too slow) is counted too, makes its tick
late, and moves the clock on from now rather than running the missed periods back to back.

The seeds are the stepped loop's (`policy_seed(seed, tick)`), and so are the step limit, the
reasons an episode ends and `EpisodeAborted`: raised by the environment or in the planner, it
ends the episode with its reason (the tick whose chunk was running is kept: some of its steps
ran); any other exception of the planner is re-raised here. The planner thread is joined
before this returns, whatever happened. A plan still in flight when the episode ends is
waited for and dropped (its tick never ran). The planner reads privileged state
(`env.sim_state()`, `env.oracle_state()`: a scripted oracle or corrector) between steps, never during one, so it
may be a step or two newer than its frame.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from orchestrator.rollout import (Actor, Corrector, Environment, Episode, EpisodeAborted, Frame, Instructor, Tick,
                                  begin_episode, decide, finish_episode, history_to_render, policy_seed)

LATE = ("hold", "tail")
DEFAULT_LEAD = 2  # control periods the next tick is planned before the running chunk runs out


def hold_action(last: np.ndarray) -> np.ndarray:
    """Stay put: zero position and rotation deltas, the gripper as last commanded."""
    hold = np.zeros_like(last)
    hold[-1] = last[-1]
    return hold


class _BetweenSteps:
    """The environment as the planner sees it: the privileged reads wait for the step in progress.
    `oracle_state` reads the state and the gripper's command under one hold of the lock, so a
    look-ahead never starts from one step's state with the next step's command."""

    def __init__(self, env: Environment, lock: threading.Lock) -> None:
        self._env, self._lock = env, lock

    def sim_state(self) -> np.ndarray:
        with self._lock:
            return self._env.sim_state()

    def oracle_state(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            return self._env.oracle_state()

    def __getattr__(self, name: str):
        return getattr(self._env, name)


@dataclass
class _Running:
    """The tick whose chunk the clock is running, and how far it got."""

    tick: Tick
    chunk: np.ndarray
    position: int = 0
    env_s: float = 0.0

    @property
    def left(self) -> int:
        return len(self.chunk) - self.position


def run_episode_realtime(
    env: Environment,
    instructor: Instructor,
    actor: Actor,
    seed: int,
    *,
    corrector: Corrector | None = None,
    rate_hz: float = 20.0,
    late: str = "hold",
    max_steps: int | None = None,
    on_tick: Callable[[Tick], None] | None = None,
    record_camera: str | None = None,
    lead: int = DEFAULT_LEAD,
    render: str = "all",
) -> Episode:
    """One episode from `seed` on the wall clock at `rate_hz` actions per second; `late` is what
    runs while a chunk is late ('hold' or 'tail'). `lead`: the control periods the planner gets
    before the running chunk runs out (at most the chunk's length: planning on the frame one
    chunk old; fewer plans on a fresher frame, if the models answer within `lead` periods). The
    episode counts its late ticks and its substituted and behind steps; otherwise as
    `run_episode` (same arguments, same Episode). `render="needed"`: the environment renders only
    the steps whose frames the next plan reads (the actor's last `history_length` frames, the
    newest for the MPM and MCM), a robot stand-in that costs what a camera costs; the environment's
    `step` must take `render=` and the actor must say its `history_length`."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz: must be a positive number of actions per second, got {rate_hz!r}")
    if late not in LATE:
        raise ValueError(f"late: must be one of {', '.join(LATE)}, got {late!r}")
    if lead < 1:
        raise ValueError(f"lead: at least 1 control period, got {lead!r}")
    history = history_to_render(env, actor, render)
    start = time.perf_counter()
    limit, frame, episode = begin_episode(env, actor, seed, max_steps)
    lock = threading.Lock()
    view = _BetweenSteps(env, lock)

    def plan(index: int, frame: Frame, unseen: list[Frame]) -> _Running:
        actor.observe(unseen)
        proposal, correction, decided, latency = decide(view, instructor, corrector, frame)
        t = time.perf_counter()
        chunk = np.clip(actor.act(decided, policy_seed(seed, index)), -1.0, 1.0)
        latency["actor"] = (time.perf_counter() - t) * 1e3
        return _Running(Tick(index, frame.step, proposal, decided, correction, frame, latency), chunk)

    try:
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner") as planner:  # joined on leaving
            _clock(env, lock, plan, planner, 1.0 / rate_hz, late, limit, frame, episode, record_camera, on_tick, lead,
                   history)
    except EpisodeAborted as exc:
        episode.reason = f"aborted: {exc}"
    return finish_episode(episode, env, start)


def _clock(env: Environment, lock: threading.Lock, plan: Callable[..., _Running], planner: ThreadPoolExecutor,
           period: float, late: str, limit: int, frame: Frame, episode: Episode, record_camera: str | None,
           on_tick: Callable[[Tick], None] | None, lead: int = DEFAULT_LEAD, history: int | None = None) -> None:
    running = plan(0, frame, [])  # before the clock starts: the robot is at rest at reset
    pending: Future | None = None  # the next tick, being planned
    ready: _Running | None = None  # the next tick, planned, waiting for the running chunk to run out
    unseen: list[Frame] = []  # frames since the last plan, oldest first
    last = running.chunk[0]  # the last executed action (a substitute runs only after the first chunk's)
    late_now = False  # the next tick's chunk has missed its deadline
    success = done = False

    def finish(r: _Running) -> None:
        r.tick.latency["env"] = r.env_s * 1e3
        r.tick.success = success
        episode.ticks.append(r.tick)
        episode.late_ticks += r.tick.late
        if on_tick is not None:
            on_tick(r.tick)

    deadline = time.perf_counter()
    try:
        while not done and episode.steps < limit:
            now = time.perf_counter()
            behind = now - deadline >= period / 2  # the step before ran long: go on from now
            if behind:
                episode.behind_steps += 1
                deadline = now
            elif now < deadline:
                time.sleep(deadline - now)
            if pending is not None and pending.done():
                finished, pending = pending, None
                ready = finished.result()  # raises what the planner raised
            if running.left == 0 and ready is not None:
                finish(running)
                running, ready = ready, None
                running.tick.late, late_now = late_now, False
            if running.left > 0:
                action = running.chunk[running.position]
                running.position += 1
                running.tick.late |= behind
            else:  # the next chunk is late
                late_now = True
                if late == "tail":
                    action = last
                    episode.tail_steps += 1
                else:
                    action = hold_action(last)
                    episode.held_steps += 1
            # The next plan starts `lead` periods before this chunk runs out (this step is one).
            if pending is None and ready is None and unseen and running.left < lead and episode.steps + running.left < limit:
                pending = planner.submit(plan, running.tick.tick + 1, unseen[-1], unseen)
                unseen = []
            if record_camera is not None:
                decided = running.tick.decided
                episode.frames.append((frame.images[record_camera], decided, decided != running.tick.proposal))
            # With `history`, only the steps whose frames the next plan reads are rendered: the
            # last `history` before it starts (its newest is the MPM's and the MCM's frame).
            needed = history is None or record_camera is not None or lead + history > len(running.chunk) or (
                running.left > 0 and lead <= running.left < lead + history)
            t = time.perf_counter()
            with lock:
                outcome = env.step(action[None, :]) if history is None else env.step(action[None, :], render=needed)
            running.env_s += time.perf_counter() - t
            deadline += period
            last = action
            frame = outcome.frames[-1]
            unseen.extend(outcome.frames)
            episode.steps = frame.step
            done, success = outcome.done, outcome.success
            episode.success = success
    except EpisodeAborted:
        if running.position:  # some of its steps ran: the tick is kept
            finish(running)
        raise
    finally:
        if pending is not None:  # planned for a step that never came: wait for it, drop it
            try:
                pending.result()
            except EpisodeAborted:
                pass  # the episode has ended already (or ends with the exception in flight)
    finish(running)
    if record_camera is not None:
        episode.frames.append((frame.images[record_camera], None, False))
