"""FastAPI server around the task environments (`phoenix serve simulator`)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from dataclasses import dataclass

import numpy as np
from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from phoenix import __version__
from phoenix.imaging import encode_png
from phoenix.schemas.common import ErrorResponse
from phoenix.serving import install_common, install_health_and_info
from phoenix.schemas.simulator import (
    CreateSession,
    ObjectState,
    ObservationMsg,
    PrivilegedMsg,
    Proprio,
    ResetRequest,
    SessionCreated,
    StepRequest,
    StepResult,
    TaskDescription,
)
from phoenix.timing import elapsed_ms
from services.simulator.environment import Observation, TaskEnv
from services.simulator.sessions import EpisodeOver, SessionError, SessionManager
from services.simulator.tasks import TASKS, UnknownTaskError

_ERRORS = {400: {"model": ErrorResponse}, 404: {"model": ErrorResponse}, 409: {"model": ErrorResponse}}


@dataclass(frozen=True)
class SimulatorConfig:
    max_sessions: int = 8
    idle_timeout_s: float = 600.0
    privileged: bool = False  # expose simulator truth (for the scripted corrector only)

    @classmethod
    def from_env(cls) -> "SimulatorConfig":
        return cls(
            max_sessions=int(os.environ.get("PHOENIX_SIM_MAX_SESSIONS", cls.max_sessions)),
            idle_timeout_s=float(os.environ.get("PHOENIX_SIM_IDLE_TIMEOUT_S", cls.idle_timeout_s)),
            privileged=os.environ.get("PHOENIX_SIM_PRIVILEGED", "0").lower() in ("1", "true", "yes"),
        )


def observation_msg(obs: Observation) -> ObservationMsg:
    return ObservationMsg(
        images={cam: encode_png(img) for cam, img in obs.images.items()},
        proprio=Proprio(
            eef_pos=obs.eef_pos.tolist(), eef_quat=obs.eef_quat.tolist(), gripper_qpos=obs.gripper_qpos.tolist()
        ),
        step=obs.step,
    )


def _run_chunk(env: TaskEnv, actions: list[list[float]]) -> tuple[ObservationMsg, float, bool, bool, int]:
    if env.step_count >= env.horizon:
        raise EpisodeOver(f"episode reached its horizon ({env.horizon} steps); reset the session")
    reward, done, success, executed = 0.0, False, False, 0
    obs = None
    for action in actions:
        obs, reward, done, success = env.step(np.asarray(action))
        executed += 1
        if done:
            break
    return observation_msg(obs), reward, done, success, executed


def _reset(env: TaskEnv, seed: int | None) -> ObservationMsg:
    return observation_msg(env.reset(seed))


def _privileged(env: TaskEnv) -> dict:
    state = env.privileged()
    phase, subgoal = "unknown", ""
    with contextlib.suppress(ImportError, KeyError):
        from services.simulator.experts import make_expert

        current = make_expert(env.spec.name).phase(state)
        phase, subgoal = current.name, current.subgoal
    return dict(
        task=state.task,
        step=state.step,
        eef_pos=state.eef_pos.tolist(),
        eef_quat=state.eef_quat.tolist(),
        gripper_qpos=state.gripper_qpos.tolist(),
        objects={
            k: ObjectState(pos=v.pos.tolist(), quat=v.quat.tolist(), grasped=v.grasped) for k, v in state.objects.items()
        },
        targets={k: v.tolist() for k, v in state.targets.items()},
        table_height=state.table_height,
        success=state.success,
        phase=phase,
        subgoal=subgoal,
        sim_state=env.sim_state().tolist(),
    )


def create_app(config: SimulatorConfig | None = None) -> FastAPI:
    config = config or SimulatorConfig.from_env()
    sessions = SessionManager(config.max_sessions, config.idle_timeout_s)

    async def reap_forever() -> None:
        while True:
            await asyncio.sleep(max(1.0, min(30.0, config.idle_timeout_s / 4)))
            await run_in_threadpool(sessions.reap_idle)

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI):
        reaper = asyncio.create_task(reap_forever())
        yield
        reaper.cancel()
        sessions.close_all()

    app = FastAPI(title="Phoenix simulator", version=__version__, lifespan=lifespan)
    app.state.sessions = sessions
    install_common(app, max_body_bytes=1024 * 1024)

    @app.exception_handler(SessionError)
    async def session_error(_: Request, exc: SessionError) -> JSONResponse:
        return JSONResponse(status_code=exc.status, content={"detail": str(exc)})

    @app.exception_handler(UnknownTaskError)
    async def unknown_task(_: Request, exc: UnknownTaskError) -> JSONResponse:
        return JSONResponse(status_code=400, content={"detail": f"task: {exc}"})

    install_health_and_info(
        app,
        "simulator",
        lambda: {
            "tasks": list(TASKS),
            "sessions": len(sessions),
            "max_sessions": config.max_sessions,
            "idle_timeout_s": config.idle_timeout_s,
            "privileged": config.privileged,
        },
    )

    @app.get("/v1/tasks", response_model=list[TaskDescription])
    def tasks() -> list[TaskDescription]:
        return [
            TaskDescription(
                name=t.name,
                description=t.description,
                horizon=t.horizon,
                variants={k: v.description for k, v in t.variants.items()},
            )
            for t in TASKS.values()
        ]

    @app.post("/v1/sessions", response_model=SessionCreated, responses=_ERRORS)
    def create_session(req: CreateSession) -> SessionCreated:
        start = time.perf_counter()
        try:
            session = sessions.create(
                task=req.task,
                variant=req.variant,
                cameras=tuple(req.cameras),
                image_size=req.image_size,
                shadows=req.shadows,
                reflections=req.reflections,
                seed=req.seed,
            )
        except ValueError as exc:  # unknown camera, bad size: said by TaskEnv
            raise SessionError(f"cameras/image_size: {exc}") from None
        obs = session.run(_reset, req.seed)
        spec = session.env.spec
        return SessionCreated(
            session_id=session.id,
            task=spec.name,
            description=spec.text(req.variant),
            horizon=spec.horizon,
            variant=req.variant,
            observation=obs,
            reward=0.0,
            done=False,
            success=False,
            steps_executed=0,
            server_ms=elapsed_ms(start),
        )

    @app.post("/v1/sessions/{session_id}/reset", response_model=StepResult, responses=_ERRORS)
    def reset(session_id: str, req: ResetRequest | None = None) -> StepResult:
        start = time.perf_counter()
        session = sessions.get(session_id)
        obs = session.run(_reset, req.seed if req else None)
        return StepResult(
            session_id=session_id, observation=obs, reward=0.0, done=False, success=False, steps_executed=0,
            server_ms=elapsed_ms(start),
        )

    @app.post("/v1/sessions/{session_id}/step", response_model=StepResult, responses=_ERRORS)
    def step(session_id: str, req: StepRequest) -> StepResult:
        start = time.perf_counter()
        session = sessions.get(session_id)
        obs, reward, done, success, executed = session.run(_run_chunk, req.actions)
        return StepResult(
            session_id=session_id, observation=obs, reward=reward, done=done, success=success,
            steps_executed=executed, server_ms=elapsed_ms(start),
        )

    @app.get("/v1/sessions/{session_id}/observation", response_model=ObservationMsg, responses=_ERRORS)
    def observation(session_id: str) -> ObservationMsg:
        session = sessions.get(session_id)
        return session.run(lambda env: observation_msg(env.observation()))

    @app.delete("/v1/sessions/{session_id}", responses=_ERRORS)
    def delete(session_id: str) -> dict:
        sessions.delete(session_id)
        return {"deleted": session_id}

    @app.get("/v1/sessions/{session_id}/privileged", response_model=PrivilegedMsg, responses=_ERRORS)
    def privileged(session_id: str) -> PrivilegedMsg:
        if not config.privileged:
            return JSONResponse(  # type: ignore[return-value]
                status_code=403,
                content={"detail": "privileged state is disabled; start the server with --privileged"},
            )
        start = time.perf_counter()
        session = sessions.get(session_id)
        state = session.run(_privileged)
        return PrivilegedMsg(**state, server_ms=elapsed_ms(start))

    return app
