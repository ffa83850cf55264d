"""The operator console: a page (`GET /console`, static files under `static/`, no build step,
nothing fetched from elsewhere) and the routes it and any other client use.

Person in the loop (orchestrator/human_console.py), for any running episode:
    POST   /v1/episodes/{id}/controls          {operator, force?} -> the key; the page says who holds them
    DELETE /v1/episodes/{id}/controls          {key}  release
    POST   /v1/episodes/{id}/pause|resume|step {key}
    POST   /v1/episodes/{id}/accept|reject     {key}  the MCM's correction of the waiting tick
    POST   /v1/episodes/{id}/override          {key, instruction, failure_type, goal, reflection?}
    GET    /v1/episodes/{id}/console           ConsoleState (also `event: state` on /events?state=true)
What the page needs: GET /v1/console/options (vocabulary, failure types, tasks, methods),
GET /v1/console/taxonomy?task=&variant= (failure types, the task's subgoals),
GET /v1/console/reflection?failure_type=&goal= (the templated sentence).
Review, from the log: GET /v1/log/episodes, GET /v1/log/episodes/{id} (the timeline).
"""

from __future__ import annotations

import threading
from pathlib import Path

from fastapi import Body, FastAPI, Query
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from orchestrator.console.subgoals import task_subgoals
from orchestrator.correction_log import CorrectionLog
from orchestrator.episodes import EpisodeBoard
from orchestrator.human_console import DECISIONS, advice_of, human_actions
from phoenix.failures import FAILURE_TYPES, REFLECTIONS, reflection
from phoenix.schemas.common import ErrorResponse, MatchedInstruction
from phoenix.schemas.orchestrator import (ConsoleOptions, ConsoleState, ControlsRequest, ControlsResponse,
                                          FailureTypeInfo, HumanActionInfo, LogEpisode, LogEpisodeList, OverrideRequest,
                                          ReflectionResponse, TakeControlsRequest, TaskInfo, Taxonomy, Timeline,
                                          TimelineTick, VocabularyEntry)
from phoenix.serving import ServiceError
from phoenix.vocabulary import DIRECTIONS, VOCABULARY, decompose

STATIC = Path(__file__).with_name("static")
PAGE_PATHS = ("/console",)
PAGE_PREFIXES = ("/console/",)  # the page and its files need no token: it signs in itself
_ERRORS = {403: {"model": ErrorResponse}, 404: {"model": ErrorResponse}, 409: {"model": ErrorResponse},
           422: {"model": ErrorResponse}}


def _failure_types() -> list[FailureTypeInfo]:
    return [FailureTypeInfo(name=n, template=REFLECTIONS[n]) for n in FAILURE_TYPES]


def install_console(app: FastAPI, board: EpisodeBoard, log: CorrectionLog, log_lock: threading.Lock,
                    methods: list[str]) -> None:
    """The page, the person-in-the-loop routes and the review routes. `methods`: what the
    orchestrator's servers can run (the page offers only those)."""

    @app.get("/console", response_class=FileResponse, include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})

    app.mount("/console/static", StaticFiles(directory=STATIC), name="console-static")

    # -- the person in the loop -----------------------------------------------------------------
    def console_of(episode_id: int):
        episode = board.get(episode_id)
        if episode.reason is not None:
            raise ServiceError(409, "episode_id", f"episode {episode_id} has ended ({episode.reason})")
        return episode.console

    @app.get("/v1/episodes/{episode_id}/console", response_model=ConsoleState, responses=_ERRORS)
    def console_state(episode_id: int) -> ConsoleState:
        return board.get(episode_id).console.state()

    @app.post("/v1/episodes/{episode_id}/controls", response_model=ControlsResponse, responses=_ERRORS)
    def take_controls(episode_id: int, req: TakeControlsRequest) -> ControlsResponse:
        console = console_of(episode_id)
        key = console.take(req.operator.strip(), req.force)
        return ControlsResponse(state=console.state(), key=key)

    @app.delete("/v1/episodes/{episode_id}/controls", response_model=ControlsResponse, responses=_ERRORS)
    def release_controls(episode_id: int, req: ControlsRequest = Body()) -> ControlsResponse:
        console = board.get(episode_id).console
        console.release(req.key)
        return ControlsResponse(state=console.state())

    def action(name: str, doc: str) -> None:
        def route(episode_id: int, req: ControlsRequest) -> ConsoleState:
            console = console_of(episode_id)
            getattr(console, name)(req.key)
            return console.state()

        route.__doc__ = doc
        app.post(f"/v1/episodes/{{episode_id}}/{name}", response_model=ConsoleState, responses=_ERRORS,
                 name=f"{name}_episode")(route)

    action("pause", "Stop at the next tick (its proposal and the MCM's verdict in) until resumed or stepped.")
    action("resume", "Run on; a tick waiting because of the pause runs what it would have run.")
    action("step", "Run the waiting tick as it would have run, then wait at the next one.")
    action("accept", "The waiting tick runs the MCM's correction (its proposal when the MCM saw no failure).")
    action("reject", "The waiting tick runs its proposal, whatever the MCM said.")

    @app.post("/v1/episodes/{episode_id}/override", response_model=ConsoleState, responses=_ERRORS)
    def override(episode_id: int, req: OverrideRequest) -> ConsoleState:
        """A full correction for the waiting tick, or else the next one."""
        console = console_of(episode_id)
        console.override(req)
        return console.state()

    # -- what the page needs --------------------------------------------------------------------
    @app.get("/v1/console/options", response_model=ConsoleOptions, responses={503: {"model": ErrorResponse}})
    def options() -> ConsoleOptions:
        vocabulary = []
        for i, text in enumerate(VOCABULARY):
            words, gripper = decompose(i)
            vocabulary.append(VocabularyEntry(index=i, text=text, directions=list(words), gripper=gripper))
        tasks = [TaskInfo(name=t["name"], description=t["description"], horizon=t["horizon"], variants=list(t["variants"]))
                 for t in board.tasks()]
        return ConsoleOptions(vocabulary=vocabulary, directions=list(DIRECTIONS), failure_types=_failure_types(),
                              tasks=tasks, methods=methods)

    @app.get("/v1/console/taxonomy", response_model=Taxonomy, responses=_ERRORS)
    def taxonomy(task: str = Query(min_length=1, max_length=64), variant: str | None = Query(None, max_length=32)) -> Taxonomy:
        goals = task_subgoals(task, variant)
        with log_lock:  # goals people and correctors wrote for this task before
            seen = [r[0] for r in log.db.execute(
                "SELECT DISTINCT t.goal FROM ticks t JOIN episodes e ON e.id = t.episode_id "
                "WHERE e.task=? AND t.goal IS NOT NULL AND t.goal != '' LIMIT 50", (task,)).fetchall()]
        return Taxonomy(task=task, variant=variant, failure_types=_failure_types(),
                        subgoals=goals + [g for g in seen if g not in goals])

    @app.get("/v1/console/reflection", response_model=ReflectionResponse, responses=_ERRORS)
    def templated_reflection(failure_type: str = Query(max_length=64),
                             goal: str = Query(min_length=1, max_length=200)) -> ReflectionResponse:
        if failure_type not in FAILURE_TYPES:
            raise ServiceError(422, "failure_type", f"unknown failure type {failure_type!r}; known: {', '.join(FAILURE_TYPES)}")
        return ReflectionResponse(failure_type=failure_type, goal=goal, reflection=reflection(failure_type, goal))

    # -- review ---------------------------------------------------------------------------------
    def log_episode(row: dict, n_ticks: int, corrected: int, actions: list[dict]) -> LogEpisode:
        decisions = [a for a in actions if a["action"] in DECISIONS]
        return LogEpisode(
            episode_id=row["id"], run_id=row["run_id"], task=row["task"], variant=row["variant"], seed=row["seed"],
            method=row["method"], started=row["started"], ended=row["ended"],
            success=None if row["success"] is None else bool(row["success"]), steps=row["steps"], reason=row["reason"],
            ticks=n_ticks, corrections=corrected,
            human_decisions=len(decisions), operators=sorted({a["operator"] for a in actions}))

    @app.get("/v1/log/episodes", response_model=LogEpisodeList)
    def log_episodes(limit: int = Query(200, ge=1, le=5000)) -> LogEpisodeList:
        """Every episode of this run directory's log, newest first, with outcome and corrections."""
        with log_lock:
            rows = log.db.execute("SELECT * FROM episodes ORDER BY id DESC LIMIT ?", (limit,))
            names = [d[0] for d in rows.description]
            episodes = [dict(zip(names, r)) for r in rows.fetchall()]
            counts = {r[0]: (r[1], r[2]) for r in log.db.execute(
                "SELECT episode_id, COUNT(*), SUM(decided != proposal) FROM ticks GROUP BY episode_id").fetchall()}
            actions = human_actions(log)
        by_episode: dict[int, list[dict]] = {}
        for a in actions:
            by_episode.setdefault(a["episode_id"], []).append(a)
        out = []
        for e in episodes:
            n, corrected = counts.get(e["id"], (0, 0))
            out.append(log_episode(e, n, int(corrected or 0), by_episode.get(e["id"], [])))
        return LogEpisodeList(episodes=out)

    @app.get("/v1/log/episodes/{episode_id}", response_model=Timeline, responses=_ERRORS)
    def timeline(episode_id: int) -> Timeline:
        """An episode's ticks from the log: instructions, verdicts, who decided, latency, frames."""
        with log_lock:
            cur = log.db.execute("SELECT * FROM episodes WHERE id=?", (episode_id,))
            row = cur.fetchone()
            if row is None:
                raise ServiceError(404, "episode_id", f"no episode {episode_id} in this server's log")
            row = dict(zip([d[0] for d in cur.description], row))
            ticks = log.ticks(episode_id)
            actions = human_actions(log, episode_id)
        decided = {a["tick"]: a for a in actions if a["action"] in DECISIONS}
        base = f"/v1/episodes/{episode_id}/frames"
        out = []
        for t in ticks:
            a = decided.get(t["tick"])
            out.append(TimelineTick(
                tick=t["tick"], step=t["step"], proposal=MatchedInstruction.of_index(t["proposal"]),
                decided=MatchedInstruction.of_index(t["decided"]), decided_by=t["decided_by"], failure=bool(t["failure"]),
                failure_type=t["failure_type"], reflection=t["reflection"], goal=t["goal"],
                corrector_error=t["corrector_error"], latency_ms=t["latency"], success=bool(t["success_so_far"]),
                frame_url=f"{base}/{t['tick']}.png" if t["frame"] else None,
                human=HumanActionInfo(action=a["action"], operator=a["operator"], time=a["time"], advice=advice_of(a))
                if a else None))
        corrected = sum(t["decided"] != t["proposal"] for t in ticks)
        return Timeline(episode=log_episode(row, len(ticks), corrected, actions), ticks=out)


__all__ = ["PAGE_PATHS", "PAGE_PREFIXES", "install_console"]
