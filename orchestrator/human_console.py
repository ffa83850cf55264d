"""A person in the loop of a served episode: pause, step, override, accept or reject, from the
operator console (orchestrator/console/) or any HTTP client.

The one hook into the loop is `ConsoleCorrector`, a Corrector wrapping the episode's own (the
MCM, or none): it asks the inner corrector first (the MCM still runs, as the person's advisor),
then, when the episode is paused, or in `human` mode at a tick the MCM flags (or every k ticks),
blocks on the episode's `EpisodeConsole` until a decision arrives. Nothing else in the loop
knows a person exists, so `orchestrator/rollout.py` keeps its interfaces, and a console that
nobody watches costs a tick one lock.

Only the holder of an episode's controls acts (a key handed out by `take`); anyone may watch.
Every action goes to the log's `human_actions` table with the operator's name: decisions
(override, accept, reject) beside the tick they decided, whose row then says `decided_by =
human`; pause, resume, step, take and release with the tick they happened before.
"""

from __future__ import annotations

import contextlib
import json
import secrets
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

from orchestrator.correction_log import CorrectionLog
from orchestrator.rollout import Correction, Corrector, EpisodeAborted, Frame, Tick
from phoenix.failures import FAILURE_TYPES, reflection
from phoenix.schemas.common import MatchedInstruction
from phoenix.schemas.orchestrator import (
    ConsoleState,
    OverrideRequest,
    PendingTick,
    Verdict,
)
from phoenix.serving import ServiceError

DECISIONS = ("override", "accept", "reject")  # the actions that decide a tick (the export's human records)
STOPPED = "stopped"
POLL_S = 0.1  # a waiting tick looks at the stop flag this often


def verdict_of(c: Correction | None) -> Verdict | None:
    if c is None:
        return None
    return Verdict(failure=c.failure, instruction=MatchedInstruction.of_index(c.instruction), failure_type=c.failure_type,
                   reflection=c.reflection, goal=c.goal, error=c.error)


def human_actions(log: CorrectionLog, episode_id: int | None = None) -> list[dict]:
    """The log's human actions (oldest first), of one episode or all."""
    query, args = "SELECT * FROM human_actions", ()
    if episode_id is not None:
        query, args = query + " WHERE episode_id=?", (episode_id,)
    cur = log.db.execute(query + " ORDER BY id", args)
    names = [d[0] for d in cur.description]
    return [dict(zip(names, row)) for row in cur.fetchall()]


def tick_decisions(log: CorrectionLog, episode_id: int) -> dict[int, dict]:
    """tick -> the human decision that decided it."""
    return {a["tick"]: a for a in human_actions(log, episode_id) if a["action"] in DECISIONS}


@dataclass(frozen=True)
class TickDecision:
    """Who decided a logged tick, for its event: a person (operator, action) or nobody; and the
    MCM's own verdict, when it ran."""

    operator: str | None = None
    action: str | None = None
    advice: Verdict | None = None


@dataclass
class _Decision:
    action: str  # override | accept | reject | default
    operator: str | None
    correction: Correction | None = None  # override: the person's correction


@dataclass
class _Pending:
    tick: int
    step: int
    proposal: int
    advice: Correction | None
    frame: Frame
    why: str
    deadline: float | None


class EpisodeConsole:
    """One episode's controls and its person-in-the-loop state; thread-safe. The episode thread
    calls `decide` (through `ConsoleCorrector`); HTTP handlers call the actions."""

    def __init__(self, episode_id: int, method: str, log: CorrectionLog, log_lock: threading.Lock, *,
                 every: int = 0, timeout_s: float = 10.0, camera: str = "agentview") -> None:
        self.episode_id, self.method, self.log, self.log_lock = episode_id, method, log, log_lock
        self.every, self.timeout_s, self.camera = every, timeout_s, camera
        self.human = method == "human"
        self._cond = threading.Condition()
        self.paused = False
        self.operator: str | None = None
        self.operator_since: float | None = None
        self._key: str | None = None
        self.pending: _Pending | None = None
        self._decision: _Decision | None = None
        self._queued: _Decision | None = None  # an override for the next tick
        self._decided: dict[int, _Decision] = {}  # tick -> the person's decision, until its row is written
        self._advice: dict[int, Correction] = {}  # tick -> the MCM's verdict, until its row is written
        self._waited_ms: dict[int, float] = {}
        self.next_tick = 0
        self.version = 0

    # -- the episode thread ---------------------------------------------------------------------
    def _default(self, proposal: int, advice: Correction | None) -> Correction | None:
        """What runs without a decision: in human mode the proposal (the MCM only advises),
        otherwise what the episode's own corrector said."""
        if self.human or advice is None:
            return None
        return advice

    def _why(self, tick: int, advice: Correction | None) -> str | None:
        if self.paused:
            return "paused"
        if self.human and advice is not None and advice.failure:
            return "flagged"
        if self.human and self.every and tick % self.every == 0:
            return "every"
        return None

    def decide(self, tick: int, frame: Frame, proposal: int, advice: Correction | None,
               stop: threading.Event | None) -> Correction | None:
        """The correction this tick runs (None: the proposal), waiting for the person when the
        episode is paused or the human mode asks; raises EpisodeAborted when stopped meanwhile."""
        start = time.perf_counter()
        if advice is not None:
            self._advice[tick] = advice
        with self._cond:
            self.next_tick = tick
            decision, why = self._queued, None
            self._queued = None
            if decision is None:
                why = self._why(tick, advice)
            if why is not None:
                deadline = None if why == "paused" else time.time() + self.timeout_s
                self.pending = _Pending(tick, frame.step, proposal, advice, frame, why, deadline)
                self._decision = None
                self._changed()
                while self._decision is None:
                    if stop is not None and stop.is_set():
                        self.pending = None
                        self._changed()
                        raise EpisodeAborted(STOPPED)
                    p = self.pending
                    if p.deadline is not None and time.time() >= p.deadline:
                        self._decision = _Decision("timeout", None)
                        break
                    self._cond.wait(POLL_S)
                decision = self._decision
                self.pending, self._decision = None, None
                self._waited_ms[tick] = (time.perf_counter() - start) * 1e3
                self._changed()
            elif decision is not None:  # a queued override was used up
                self._changed()
            self.next_tick = tick + 1
        if decision is None or decision.action == "default":
            return self._default(proposal, advice)
        if decision.action == "timeout":
            return Correction(failure=False, instruction=proposal,
                              error=f"no decision from the console within {self.timeout_s:g} s: the proposal stood")
        self._decided[tick] = decision
        if decision.action == "override":
            return decision.correction
        if decision.action == "accept" and advice is not None and advice.failure:
            return advice
        return Correction(failure=False, instruction=proposal)  # reject, or accepting a proposal nobody flagged

    def tick_logged(self, tick: Tick) -> TickDecision:
        """After the tick's row is written (under the log lock): record a person's decision
        beside it, and say who decided (the episode thread only)."""
        decision, advice = self._decided.pop(tick.tick, None), self._advice.pop(tick.tick, None)
        if decision is None:
            return TickDecision(advice=verdict_of(advice))
        self.log.db.execute("UPDATE ticks SET decided_by='human' WHERE episode_id=? AND tick=?", (self.episode_id, tick.tick))
        self._record(decision.operator or "", decision.action, tick.tick, correction=tick.correction, advice=advice)
        return TickDecision(decision.operator, decision.action, verdict_of(advice))

    def latency(self, tick: int) -> float | None:
        """ms the tick waited for the person (None: it did not wait)."""
        return self._waited_ms.pop(tick, None)

    # -- the holder's actions -------------------------------------------------------------------
    def take(self, operator: str, force: bool = False) -> str:
        with self._cond:
            if self.operator is not None and not force and self.operator != operator:
                raise ServiceError(409, "operator", f"{self.operator} holds the controls of episode {self.episode_id}; "
                                                    "ask them to release, or take over with force")
            self.operator, self.operator_since, self._key = operator, time.time(), secrets.token_urlsafe(18)
            self._changed()
            key = self._key
        self._log_action(operator, "take")
        return key

    def _holder(self, key: str) -> str:
        """The operator whose key this is (403 naming `key` otherwise). Call holding the lock."""
        if self._key is None or not secrets.compare_digest(key, self._key):
            who = f"{self.operator} holds them" if self.operator else "nobody holds them"
            raise ServiceError(403, "key", f"not the key of the controls of episode {self.episode_id} ({who}); "
                                           "take the controls first")
        return self.operator or ""

    @contextlib.contextmanager
    def _acting(self, key: str, action: str) -> Iterator[str]:
        """The body of a holder's action: under the lock, with the holder's name (403 for any
        other key); then the state's version moves on and the action is logged, outside the lock."""
        with self._cond:
            operator = self._holder(key)
            yield operator
            self._changed()
        self._log_action(operator, action)

    def release(self, key: str) -> None:
        with self._acting(key, "release"):
            self.operator = self.operator_since = self._key = None

    def pause(self, key: str) -> None:
        with self._acting(key, "pause"):
            self.paused = True
            if self.pending is not None:
                self.pending.deadline = None  # a paused tick waits until told
                self.pending.why = "paused"

    def resume(self, key: str) -> None:
        """Unpause; a tick waiting because of the pause runs its default."""
        with self._acting(key, "resume") as operator:
            self.paused = False
            if self.pending is not None and self.pending.why == "paused":
                self._decision = _Decision("default", operator)

    def step(self, key: str) -> None:
        """Run the waiting tick with its default and stop at the next one (pauses if running)."""
        with self._acting(key, "step") as operator:
            self.paused = True
            if self.pending is not None:
                self._decision = _Decision("default", operator)

    def _decide_pending(self, key: str, action: str) -> None:
        with self._cond:
            operator = self._holder(key)
            if self.pending is None:
                raise ServiceError(409, None, f"episode {self.episode_id} has no tick waiting for a decision "
                                              "(pause it first, or wait for the MCM to flag one)")
            self._decision = _Decision(action, operator)
            self._changed()

    def accept(self, key: str) -> None:
        """The MCM's correction of the waiting tick runs (its proposal, when the MCM saw no failure)."""
        self._decide_pending(key, "accept")

    def reject(self, key: str) -> None:
        """The waiting tick runs its proposal, whatever the MCM said."""
        self._decide_pending(key, "reject")

    def override(self, req: OverrideRequest) -> bool:
        """A person's full correction: for the waiting tick, or else the next one. True when a
        waiting tick took it."""
        if req.failure_type not in FAILURE_TYPES:
            raise ServiceError(422, "failure_type", f"unknown failure type {req.failure_type!r}; "
                                                    f"known: {', '.join(FAILURE_TYPES)}")
        goal = " ".join(req.goal.split())
        text = (req.reflection or "").strip() or reflection(req.failure_type, goal)
        correction = Correction(failure=True, instruction=req.instruction, failure_type=req.failure_type,
                                reflection=text, goal=goal)
        with self._cond:
            decision = _Decision("override", self._holder(req.key), correction)
            waiting = self.pending is not None
            if waiting:
                self._decision = decision
            else:
                self._queued = decision
            self._changed()
            return waiting

    # -- reading --------------------------------------------------------------------------------
    def state(self) -> ConsoleState:
        with self._cond:
            p = self.pending
            waiting = None
            if p is not None:
                default = self._default(p.proposal, p.advice)
                waiting = PendingTick(
                    tick=p.tick, step=p.step, proposal=MatchedInstruction.of_index(p.proposal), advice=verdict_of(p.advice),
                    why=p.why, deadline=p.deadline,
                    default=MatchedInstruction.of_index(default.instruction if default and default.failure else p.proposal),
                    frame_url=f"/v1/episodes/{self.episode_id}/frames/{p.tick}.png")
            queued = self._queued.correction.instruction if self._queued and self._queued.correction else None
            return ConsoleState(
                episode_id=self.episode_id, method=self.method, paused=self.paused, operator=self.operator,
                operator_since=self.operator_since, waiting=waiting,
                queued_override=MatchedInstruction.of_index(queued) if queued is not None else None,
                human_every=self.every, human_timeout_s=self.timeout_s, version=self.version)

    def pending_image(self, tick: int):
        """The waiting tick's frame (not logged yet), or None."""
        with self._cond:
            p = self.pending
            return p.frame.images.get(self.camera) if p is not None and p.tick == tick else None

    def wake(self) -> None:
        """The episode is stopping: a waiting tick looks at its stop flag now."""
        with self._cond:
            self._cond.notify_all()

    # -- internals ------------------------------------------------------------------------------
    def _changed(self) -> None:
        self.version += 1
        self._cond.notify_all()

    def _log_action(self, operator: str, action: str) -> None:
        with self.log_lock:
            self._record(operator, action, self.next_tick)

    def _record(self, operator: str, action: str, tick: int, *, correction: Correction | None = None,
                advice: Correction | None = None) -> None:
        c = correction
        advice_json = verdict_of(advice).model_dump_json() if advice is not None else None
        self.log.db.execute(
            "INSERT INTO human_actions (episode_id, tick, operator, action, instruction, failure_type, reflection, goal, "
            "advice, time) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (self.episode_id, tick, operator, action, c.instruction if c else None, c.failure_type if c else None,
             c.reflection if c else None, c.goal if c else None, advice_json, time.time()))


class ConsoleCorrector:
    """The loop's Corrector for a served episode: the inner corrector's verdict (the MCM's, or
    none), then the console's decision. Latency: `corrector` is the inner corrector's alone;
    the person's wait is reported apart (`EpisodeConsole.latency`)."""

    def __init__(self, inner: Corrector | None, console: EpisodeConsole, stop: threading.Event | None = None) -> None:
        self.inner, self.console, self.stop = inner, console, stop
        self.tick = 0
        self.inner_ms: dict[int, float] = {}

    def check(self, env, frame: Frame, proposal: int) -> Correction:
        tick, self.tick = self.tick, self.tick + 1
        t0 = time.perf_counter()
        advice = self.inner.check(env, frame, proposal) if self.inner is not None else None
        if self.inner is not None:
            self.inner_ms[tick] = (time.perf_counter() - t0) * 1e3
        decided = self.console.decide(tick, frame, proposal, advice, self.stop)
        return decided if decided is not None else Correction(failure=False, instruction=proposal,
                                                              error=advice.error if advice else None)

    def fix_latency(self, tick: Tick) -> None:
        """Put the tick's measured times right: the loop timed the MCM and the person together."""
        inner = self.inner_ms.pop(tick.tick, None)
        if inner is None:
            tick.latency.pop("corrector", None)
        else:
            tick.latency["corrector"] = inner
        waited = self.console.latency(tick.tick)
        if waited is not None:
            tick.latency["human"] = waited

    def close(self) -> None:
        if self.inner is not None:
            self.inner.close()


def advice_of(action: dict) -> Verdict | None:
    return Verdict(**json.loads(action["advice"])) if action.get("advice") else None
