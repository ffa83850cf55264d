"""Episodes over the four servers, every tick in the correction log: what `phoenix eval table`
and the orchestrator server share (`Servers`, `ServerClients`, `run_logged_episode`), and the
server's table of episodes running in background threads (`EpisodeBoard`).

Methods: `motion` (the MPM alone, its last instruction held while it is briefly away), `phoenix`
(MPM + MCM), `oracle` (the scripted expert's look-ahead every tick, from the simulator's oracle
route: the human-intervention row), `human` (the MPM proposes, the MCM advises, a person at the
console decides: orchestrator/human_console.py). Every served episode, whatever its method, can
be paused, stepped and overridden from the console.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from orchestrator.correction_log import CorrectionLog, TickLogger
from orchestrator.human_console import STOPPED, ConsoleCorrector, EpisodeConsole, TickDecision
from orchestrator.realtime import run_episode_realtime
from orchestrator.remote import (RemoteEnvironment, RemoteMCMCorrector, RemoteMPMInstructor, RemoteOracleInstructor,
                                 RemotePolicyActor, served_camera)
from orchestrator.rollout import EpisodeAborted, Episode, HoldLast, Tick, run_episode
from phoenix.client import ServiceClientError
from phoenix.schemas.common import MatchedInstruction
from phoenix.schemas.orchestrator import EndEvent, EpisodeDetail, EpisodeSummary, StartEpisodeRequest, TickEvent
from phoenix.serving import ServiceError
from services.mcm.client import MCMClient
from services.mpm.client import MPMClient
from services.policy.client import PolicyClient
from services.simulator.client import SimulatorClient

METHODS = ("motion", "phoenix", "oracle")  # what a table evaluates; the server also runs "human"
CAMERA = "agentview"
_log = logging.getLogger("phoenix.orchestrator")


@dataclass(frozen=True)
class Servers:
    simulator: str
    policy: str
    mpm: str | None = None
    mcm: str | None = None
    api_key: str | None = None  # the bearer token the servers were started with, if any

    @classmethod
    def resolve(cls, config_file: Path | None = None, **flags) -> "Servers":
        """Flags over environment (PHOENIX_SIMULATOR_URL, PHOENIX_POLICY_URL, PHOENIX_MPM_URL,
        PHOENIX_MCM_URL, PHOENIX_API_KEY) over a JSON config file over the local defaults."""
        values = {"simulator": "http://127.0.0.1:8004", "policy": "http://127.0.0.1:8003",
                  "mpm": "http://127.0.0.1:8001", "mcm": "http://127.0.0.1:8002", "api_key": None}
        if config_file is not None:
            try:
                loaded = json.loads(Path(config_file).read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ValueError(f"--config {config_file}: {exc}") from None
            unknown = set(loaded) - set(values)
            if unknown:
                raise ValueError(f"--config {config_file}: unknown key(s) {sorted(unknown)}; known: {sorted(values)}")
            values.update(loaded)
        for name in values:
            env = os.environ.get("PHOENIX_API_KEY" if name == "api_key" else f"PHOENIX_{name.upper()}_URL")
            if env:
                values[name] = env
        values.update({k: v for k, v in flags.items() if v is not None})
        return cls(**values)

    def urls(self) -> dict[str, str | None]:
        """The addresses without the token (what a run records)."""
        return {k: v for k, v in self.__dict__.items() if k != "api_key"}

    def infos(self) -> dict:
        """Each server's /v1/info for a run's row (checkpoint ids, vocabulary hashes, the MPM an
        MCM was trained against, its failure threshold), or why it could not be read."""
        kinds = {"simulator": SimulatorClient, "policy": PolicyClient, "mpm": MPMClient, "mcm": MCMClient}
        infos: dict = {}
        for name, url in self.urls().items():
            if url is None:
                continue
            try:
                with kinds[name](url, timeout_s=3.0, api_key=self.api_key, retries=0) as client:
                    info = client.info()
                # checkpoint_id where the in-process runs put it: `phoenix log export` reads it there
                infos[name] = {"url": url, "checkpoint_id": info.get("details", {}).get("checkpoint_id"), "info": info}
            except ServiceClientError as exc:
                infos[name] = {"url": url, "error": str(exc)}
        return infos

    def run_row(self, infos: dict | None = None) -> dict:
        """What a run's row records of its servers: their addresses and `infos()` (read now unless given)."""
        return {"servers": self.urls(), **(self.infos() if infos is None else infos)}


@dataclass
class ServerClients:
    """One client of each server and one policy session: a worker thread's or an episode's."""

    sim: SimulatorClient
    policy: PolicyClient
    actor: RemotePolicyActor
    image_size: int
    mpm: MPMClient | None
    mcm: MCMClient | None

    @classmethod
    def open(cls, servers: Servers) -> "ServerClients":
        key = servers.api_key
        sim, policy = SimulatorClient(servers.simulator, api_key=key), PolicyClient(servers.policy, api_key=key)
        try:
            size = policy.info()["details"]["image_size"]
            actor = RemotePolicyActor(policy)
        except Exception:
            sim.close()
            policy.close()
            raise
        return cls(sim, policy, actor, size, MPMClient(servers.mpm, api_key=key) if servers.mpm else None,
                   MCMClient(servers.mcm, api_key=key) if servers.mcm else None)

    def close(self) -> None:
        try:
            self.actor.close()
        except ServiceClientError:
            pass  # a policy server that went away has dropped the session anyway
        for client in (self.sim, self.policy, self.mpm, self.mcm):
            if client is not None:
                client.close()


class _Stoppable:
    """An instructor that ends the episode before its next tick once `stop` is set, so a stop
    lands between ticks: the tick in flight finishes and is logged."""

    def __init__(self, inner, stop: threading.Event) -> None:
        self.inner, self.stop = inner, stop

    def next_instruction(self, env, frame) -> int:
        if self.stop.is_set():
            raise EpisodeAborted(STOPPED)
        return self.inner.next_instruction(env, frame)

    def close(self) -> None:
        self.inner.close()


def run_logged_episode(clients: ServerClients, log: CorrectionLog, lock: threading.Lock, run_id: int, task: str,
                       method: str, seed: int, *, variant: str | None = None, max_steps: int | None = None,
                       max_held: int = 5, episode_id: int | None = None, on_tick=None,
                       stop: threading.Event | None = None, console: EpisodeConsole | None = None,
                       clock: str = "stepped", rate_hz: float = 20.0, render: str = "all",
                       speculate: bool = True) -> Episode:
    """One episode of `method` through the servers, each tick committed to `log` (calls to it
    hold `lock`, shared by every thread writing that log). `episode_id`: a row already started;
    `stop`: once set, the episode ends before its next tick with reason "stopped"; `console`: a
    person may pause, step and decide ticks (`on_tick` then also gets the tick's `TickDecision`:
    who decided it); `clock` "realtime": on the wall clock at `rate_hz`, a late chunk replaced by
    holding still (orchestrator/realtime.py), rendering `render` ("all" or "needed") frames.
    `speculate` (stepped clock, with a corrector): the policy is asked for the proposal's chunk
    while the MCM checks it, and asked again only for a corrected instruction
    (`orchestrator.rollout.Speculation`: the same episode, a tick shorter by about the policy's call)."""
    use_mcm = method == "phoenix" or (method == "human" and clients.mcm is not None)
    mcm_camera = served_camera(clients.mcm) if use_mcm else CAMERA
    mpm_camera = served_camera(clients.mpm) if method != "oracle" and clients.mpm is not None else CAMERA
    # The MPM and the MCM may each look through another camera than the policy: the session renders them all.
    cameras = tuple(dict.fromkeys((CAMERA, mpm_camera, mcm_camera)))
    # No video here: the models read the newest H frames of a chunk, the log its last one.
    env = RemoteEnvironment(clients.sim, task, variant=variant, cameras=cameras, image_size=clients.image_size, seed=seed,
                            image_history=clients.actor.history_length)
    try:
        corrector = None
        if method == "oracle":
            instructor = RemoteOracleInstructor()
        else:
            instructor = HoldLast(RemoteMPMInstructor(clients.mpm, env.task_text, mpm_camera), max_held)
            if use_mcm:
                corrector = RemoteMCMCorrector(clients.mcm, env.task_text, mcm_camera)
        gate = None
        if console is not None:  # the one place a person enters the loop
            corrector = gate = ConsoleCorrector(corrector, console, stop)
        if stop is not None:
            instructor = _Stoppable(instructor, stop)
        if episode_id is None:
            with lock:
                episode_id = log.start_episode(run_id, task, seed, method, variant)
        logger = TickLogger(log, episode_id, CAMERA, frames=True, decided_by="mcm" if method == "phoenix" else "corrector",
                            realtime=clock == "realtime")

        def logged(tick: Tick) -> None:
            decision = None
            if gate is not None:
                gate.fix_latency(tick)
            with lock:
                logger(tick)
                if gate is not None:
                    decision = gate.console.tick_logged(tick)
            if on_tick is not None:
                on_tick(tick, decision) if gate is not None else on_tick(tick)

        run = (functools.partial(run_episode, render=render, speculate=speculate) if clock == "stepped"
               else functools.partial(run_episode_realtime, rate_hz=rate_hz, render=render))
        episode = run(env, instructor, clients.actor, seed, corrector=corrector, max_steps=max_steps, on_tick=logged)
        if stop is not None and episode.reason == f"aborted: {STOPPED}":
            episode.reason = STOPPED
        # Not after an abort: the simulator may be what failed.
        lost = not episode.success and not episode.reason.startswith("aborted")
        end_phase = _end_phase(clients.sim, env.session_id) if lost else None
        with lock:
            log.end_episode(episode_id, episode.success, episode.steps, episode.reason, end_phase)
        return episode
    finally:
        try:
            env.close()
        except ServiceClientError:
            pass  # the outcome is written; an unreachable simulator expires the session itself


def _end_phase(sim: SimulatorClient, session_id: str) -> str | None:
    """The scripted expert's phase at a failed episode's last state (where it was lost), from a
    --privileged simulator; None from any other (a robot has no expert phases)."""
    try:
        phase = sim.privileged(session_id).phase
    except ServiceClientError:
        return None
    return phase if phase != "none" else None


# -- the server's episodes ----------------------------------------------------------------------
def state_of(reason: str | None) -> str:
    if reason is None:
        return "running"
    if reason == STOPPED:
        return "stopped"
    return "failed" if reason.startswith(("aborted", "failed")) else "done"


def tick_event(tick: Tick, decided_by: str, frame_url: str | None, who: TickDecision = TickDecision()) -> TickEvent:
    c = tick.correction
    by = "human" if who.action else (decided_by if c is not None and c.failure else "instructor")
    return TickEvent(
        tick=tick.tick, step=tick.step, proposal=MatchedInstruction.of_index(tick.proposal),
        decided=MatchedInstruction.of_index(tick.decided), decided_by=by,
        failure=bool(c and c.failure), failure_type=c.failure_type if c else None, reflection=c.reflection if c else None,
        goal=c.goal if c else None, corrector_error=c.error if c else None,
        latency_ms={k: round(v, 2) for k, v in tick.latency.items()}, success=tick.success, late=tick.late,
        frame_url=frame_url,
        operator=who.operator, human_action=who.action, advice=who.advice,
    )


@dataclass
class ServedEpisode:
    """One episode of the server. The episode thread only appends to `events` under a short
    lock; readers (SSE streams, GETs) copy slices, so a slow reader never slows the episode."""

    episode_id: int
    request: StartEpisodeRequest
    console: EpisodeConsole
    started: float = field(default_factory=time.time)
    ended: float | None = None
    success: bool | None = None
    steps: int = 0
    reason: str | None = None
    events: list[TickEvent] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)
    thread: threading.Thread | None = None

    def add(self, event: TickEvent, steps: int) -> None:
        with self.lock:
            self.events.append(event)
            self.steps = steps

    def finish(self, success: bool, steps: int, reason: str) -> None:
        with self.lock:
            self.success, self.steps, self.reason, self.ended = success, steps, reason, time.time()

    def since(self, first: int) -> tuple[list[TickEvent], EndEvent | None]:
        """The events from tick `first` on, and the end event when the episode has ended (taken
        together, so an end seen here comes after every tick)."""
        with self.lock:
            events = self.events[first:]
            end = None if self.reason is None else EndEvent(state=state_of(self.reason), success=bool(self.success),
                                                           steps=self.steps, reason=self.reason)
            return events, end

    def summary(self) -> EpisodeSummary:
        r = self.request
        with self.lock:
            return EpisodeSummary(episode_id=self.episode_id, task=r.task, variant=r.variant, method=r.method, seed=r.seed,
                                  max_steps=r.max_steps, clock=r.clock, state=state_of(self.reason), success=self.success,
                                  steps=self.steps, reason=self.reason, tick_count=len(self.events), started=self.started, ended=self.ended)

    def detail(self) -> EpisodeDetail:
        summary = self.summary()
        with self.lock:
            return EpisodeDetail(**summary.model_dump(), ticks=list(self.events))


class EpisodeBoard:
    """The episodes a server runs, at most `max_running` at a time, each in its own thread with
    its own clients and sessions. Finished episodes beyond `keep` are forgotten (oldest first);
    their rows stay in the log."""

    def __init__(self, servers: Servers, log: CorrectionLog, lock: threading.Lock, run_id: int, *,
                 max_running: int = 2, keep: int = 256, max_held: int = 5, speculate: bool = True) -> None:
        self.servers, self.log, self.lock, self.run_id = servers, log, lock, run_id
        self.max_running, self.keep, self.max_held, self.speculate = max_running, keep, max_held, speculate
        self._episodes: dict[int, ServedEpisode] = {}
        self._table_lock = threading.Lock()
        self._tasks: list[dict] | None = None  # the simulator's GET /v1/tasks, asked once

    def tasks(self) -> list[dict]:
        """The simulator's tasks (name, description, variants, ...), asked once."""
        if self._tasks is None:
            try:
                with SimulatorClient(self.servers.simulator, timeout_s=10.0, api_key=self.servers.api_key) as sim:
                    self._tasks = list(sim.tasks())
            except ServiceClientError as exc:
                raise ServiceError(503, None, f"cannot list the simulator's tasks: {exc}") from None
        return self._tasks

    def _check_task(self, req: StartEpisodeRequest) -> None:
        variants = {t["name"]: list(t["variants"]) for t in self.tasks()}
        if req.task not in variants:
            raise ServiceError(422, "task", f"unknown task {req.task!r}; the simulator has {', '.join(variants)}")
        if req.variant is not None and req.variant not in variants[req.task]:
            raise ServiceError(422, "variant", f"{req.task} has no variant {req.variant!r}; it has {variants[req.task] or 'none'}")

    def start(self, req: StartEpisodeRequest) -> ServedEpisode:
        self._check_task(req)
        with self._table_lock:
            running = sum(e.reason is None for e in self._episodes.values())
            if running >= self.max_running:
                raise ServiceError(429, None, f"{running} episodes are running (at most {self.max_running}); "
                                              "wait for one to end or stop one")
            with self.lock:
                episode_id = self.log.start_episode(self.run_id, req.task, req.seed, req.method, req.variant)
            console = EpisodeConsole(episode_id, req.method, self.log, self.lock, every=req.human_every,
                                     timeout_s=req.human_timeout_s, camera=CAMERA)
            episode = ServedEpisode(episode_id, req, console)
            self._episodes[episode_id] = episode
            self._forget_old()
        episode.thread = threading.Thread(target=self._run, args=(episode,), name=f"episode-{episode_id}", daemon=True)
        episode.thread.start()
        return episode

    def _forget_old(self) -> None:
        finished = [k for k, e in self._episodes.items() if e.reason is not None]
        for k in finished[: max(0, len(finished) - self.keep)]:
            del self._episodes[k]

    def _run(self, episode: ServedEpisode) -> None:
        req, base = episode.request, f"/v1/episodes/{episode.episode_id}/frames"
        decided_by = "mcm" if req.method == "phoenix" else "corrector"

        def on_tick(tick: Tick, who: TickDecision) -> None:  # called after the tick's row and frame are committed
            episode.add(tick_event(tick, decided_by, f"{base}/{tick.tick}.png", who), tick.step)

        clients = None
        try:
            clients = ServerClients.open(self.servers)
            result = run_logged_episode(clients, self.log, self.lock, self.run_id, req.task, req.method, req.seed,
                                        variant=req.variant, max_steps=req.max_steps, max_held=self.max_held,
                                        episode_id=episode.episode_id, on_tick=on_tick, stop=episode.stop,
                                        console=episode.console, clock=req.clock, rate_hz=req.rate_hz, render=req.render,
                                        speculate=self.speculate)
            episode.finish(result.success, result.steps, result.reason)
        except Exception as exc:  # a server refused or vanished before the loop could: end with the reason, stay up
            if isinstance(exc, ServiceClientError):
                reason = f"failed: {exc}"
            else:  # a bug: keep the traceback in the server's log
                _log.exception("episode %s failed", episode.episode_id)
                reason = f"failed: {type(exc).__name__}: {exc}"
            with self.lock:
                self.log.end_episode(episode.episode_id, False, episode.steps, reason)
            episode.finish(False, episode.steps, reason)
        finally:
            if clients is not None:
                clients.close()

    def get(self, episode_id: int) -> ServedEpisode:
        with self._table_lock:
            found = self._episodes.get(episode_id)
        if found is None:
            raise ServiceError(404, "episode_id", f"no episode {episode_id} on this server (never started, or forgotten "
                                                  f"after {self.keep} newer ones; the log keeps its rows)")
        return found

    def list(self) -> list[ServedEpisode]:
        with self._table_lock:
            return list(self._episodes.values())

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop every running episode after its current tick and wait for them to be written."""
        episodes = self.list()
        for e in episodes:
            e.stop.set()
            e.console.wake()
        deadline = time.monotonic() + timeout_s
        for e in episodes:
            if e.thread is not None:
                e.thread.join(max(0.0, deadline - time.monotonic()))
