"""FastAPI server around the task environments (`phoenix serve simulator`)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from dataclasses import dataclass

import numpy as np
from fastapi import FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool

from phoenix import __version__
from phoenix.imaging import encode_png
from phoenix.schemas.common import ErrorResponse
from phoenix.schemas.observation import Observation, Proprio
from phoenix.schemas.simulator import (
    CreateSessionRequest,
    CreateSessionResponse,
    ObjectState,
    OracleResponse,
    PrivilegedStateResponse,
    ResetRequest,
    StepRequest,
    StepResponse,
    TaskDescription,
)
from phoenix.serving import ServiceError, client_identity, install_auth, install_common, install_health_and_info, token_from_env
from phoenix.sessions import SessionStore, bounds_from_env
from phoenix.timing import elapsed_ms
from phoenix.vocabulary import VOCABULARY, VOCABULARY_SIZE
from services.simulator import environment
from services.simulator.environment import TaskEnv
from services.simulator.sessions import Session
from services.simulator.tasks import TASKS, UnknownTaskError, get_task

_ERRORS = {400: {"model": ErrorResponse}, 404: {"model": ErrorResponse}, 409: {"model": ErrorResponse},
           429: {"model": ErrorResponse}}


@dataclass(frozen=True)
class SimulatorConfig:
    max_sessions: int = 8
    idle_timeout_s: float = 600.0
    privileged: bool = False  # expose simulator truth (for the scripted corrector only)
    max_sessions_per_client: int | None = None  # None: max_sessions (see phoenix.sessions)
    reclaim_idle_s: float = 60.0

    auth_token: str | None = None  # bearer token every route but /healthz requires

    @classmethod
    def from_env(cls) -> "SimulatorConfig":
        return cls(
            max_sessions=int(os.environ.get("PHOENIX_SIM_MAX_SESSIONS", cls.max_sessions)),
            idle_timeout_s=float(os.environ.get("PHOENIX_SIM_IDLE_TIMEOUT_S", cls.idle_timeout_s)),
            privileged=os.environ.get("PHOENIX_SIM_PRIVILEGED", "0").lower() in ("1", "true", "yes"),
            **bounds_from_env("PHOENIX_SIM", cls.reclaim_idle_s),
            auth_token=token_from_env(os.environ.get("PHOENIX_AUTH_TOKEN_ENV")),
        )


# On the wire encoding time matters, not bytes: level 0 costs 0.3 ms an 84x84 frame against 0.7 ms
# at level 1 (28 kB against 12 kB).
WIRE_PNG_LEVEL = 0


def observation_message(obs: environment.Observation, images: bool = True) -> Observation:
    """`images=False`: proprio only."""
    return Observation(
        images={cam: encode_png(img, WIRE_PNG_LEVEL) for cam, img in obs.images.items()} if images else {},
        proprio=Proprio(
            eef_pos=obs.eef_pos.tolist(), eef_quat=obs.eef_quat.tolist(), gripper_qpos=obs.gripper_qpos.tolist()
        ),
        step=obs.step,
    )


def _run_chunk(env: TaskEnv, actions: list[list[float]], keep: int | str, render: bool = True,
               with_images: int | str = "all") -> tuple[list[Observation], float, bool, bool, int]:
    """Run the chunk; encode only the observations the caller asked for, and images only for the
    newest `with_images` of them (PNG costs ~0.3 ms a frame). `render=False` skips the cameras:
    those observations carry no images."""
    if env.step_count >= env.horizon:
        raise ServiceError(409, None, f"episode reached its horizon ({env.horizon} steps); reset the session")
    reward, done, success = 0.0, False, False
    observed: list[environment.Observation] = []
    for action in actions:
        obs, reward, done, success = env.step(np.asarray(action), render=render)
        observed.append(obs)
        if done:
            break
    wanted = observed if keep == "all" else observed[-int(keep):]
    imaged = len(wanted) if with_images == "all" else min(int(with_images), len(wanted))
    if not render:
        imaged = 0  # nothing was rendered
    messages = [observation_message(o, images=i >= len(wanted) - imaged) for i, o in enumerate(wanted)]
    return messages, reward, done, success, len(observed)


def _reset(env: TaskEnv, seed: int | None) -> Observation:
    return observation_message(env.reset(seed))


def _privileged(env: TaskEnv) -> dict:
    from services.simulator.experts import EXPERT_TASKS, make_expert

    state = env.privileged()
    phase, subgoal = "none", ""  # a task without a scripted expert has no phases
    if env.spec.name in EXPERT_TASKS:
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
    sessions: SessionStore[Session] = SessionStore(config.max_sessions, config.idle_timeout_s, kind="simulator session",
                                                   max_per_client=config.max_sessions_per_client,
                                                   reclaim_idle_s=config.reclaim_idle_s)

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
    install_auth(app, config.auth_token)

    install_health_and_info(
        app,
        "simulator",
        lambda: {
            "tasks": list(TASKS),
            "sessions": len(sessions),
            "max_sessions": config.max_sessions,
            "max_sessions_per_client": sessions.max_per_client,
            "reclaims": sessions.reclaims,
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

    @app.post("/v1/sessions", response_model=CreateSessionResponse, responses=_ERRORS)
    def create_session(req: CreateSessionRequest, request: Request) -> CreateSessionResponse:
        start = time.perf_counter()
        try:
            get_task(req.task, req.variant)
        except UnknownTaskError as exc:
            raise ServiceError(400, "variant" if req.task in TASKS else "task", str(exc)) from None
        try:
            key, session = sessions.create(lambda: Session(
                task=req.task, variant=req.variant, cameras=tuple(req.cameras), image_size=req.image_size,
                shadows=req.shadows, reflections=req.reflections, seed=req.seed,
            ), client_identity(request))
        except ValueError as exc:  # unknown camera, bad size: said by TaskEnv
            raise ServiceError(400, "cameras/image_size", str(exc)) from None
        obs = session.run(_reset, req.seed)
        spec = session.env.spec
        return CreateSessionResponse(
            session_id=key, task=spec.name, description=spec.text(req.variant), horizon=spec.horizon,
            variant=req.variant, observations=[obs], reward=0.0, done=False, success=False, steps_executed=0,
            server_ms=elapsed_ms(start),
        )

    @app.post("/v1/sessions/{session_id}/reset", response_model=StepResponse, responses=_ERRORS)
    def reset(session_id: str, req: ResetRequest | None = None) -> StepResponse:
        start = time.perf_counter()
        with sessions.use(session_id) as session:
            obs = session.run(_reset, req.seed if req else None)
        return StepResponse(
            session_id=session_id, observations=[obs], reward=0.0, done=False, success=False, steps_executed=0,
            server_ms=elapsed_ms(start),
        )

    @app.post("/v1/sessions/{session_id}/step", response_model=StepResponse, responses=_ERRORS)
    def step(session_id: str, req: StepRequest) -> StepResponse:
        start = time.perf_counter()
        with sessions.use(session_id) as session:
            observations, reward, done, success, executed = session.run(_run_chunk, req.actions, req.return_observations, req.render,
                                                                       req.return_images)
        return StepResponse(
            session_id=session_id, observations=observations, reward=reward, done=done, success=success,
            steps_executed=executed, server_ms=elapsed_ms(start),
        )

    @app.get("/v1/sessions/{session_id}/observation", response_model=Observation, responses=_ERRORS)
    def observation(session_id: str) -> Observation:
        with sessions.use(session_id) as session:
            return session.run(lambda env: observation_message(env.observation()))

    @app.delete("/v1/sessions/{session_id}", responses=_ERRORS)
    def delete(session_id: str) -> dict:
        sessions.delete(session_id)
        return {"deleted": session_id}

    @app.get("/v1/sessions/{session_id}/privileged", response_model=PrivilegedStateResponse,
             responses={403: {"model": ErrorResponse}, **_ERRORS})
    def privileged(session_id: str) -> PrivilegedStateResponse:
        if not config.privileged:
            raise ServiceError(403, None, "privileged state is disabled; start the server with --privileged")
        start = time.perf_counter()
        with sessions.use(session_id) as session:
            state = session.run(_privileged)
        return PrivilegedStateResponse(**state, server_ms=elapsed_ms(start))

    @app.get("/v1/sessions/{session_id}/oracle", response_model=OracleResponse,
             responses={403: {"model": ErrorResponse}, **_ERRORS})
    def oracle(
        session_id: str,
        proposal: int | None = Query(None, ge=0, le=VOCABULARY_SIZE - 1, description="an instruction index to judge"),
        threshold: float = Query(0.3, gt=0.0, le=4.0, description="annotation threshold of the look-ahead"),
        kinds: str = Query("all", max_length=200, description="failure rule: 'all' or disagreement kinds, comma-separated"),
    ) -> OracleResponse:
        """The scripted corrector (the paper's human, in simulation) at the current state."""
        if not config.privileged:
            raise ServiceError(403, None, "the oracle reads privileged state, which is disabled; start the server with --privileged")
        from services.simulator.correction import FailureRule, judge
        from services.simulator.experts import EXPERT_TASKS

        try:
            rule = FailureRule.parse(kinds)
        except ValueError as exc:
            raise ServiceError(422, "kinds", str(exc)) from None
        start = time.perf_counter()
        with sessions.use(session_id) as session:
            if session.env.spec.name not in EXPERT_TASKS:
                raise ServiceError(409, None, f"task {session.env.spec.name!r} has no scripted expert, so no oracle")

            def look(env: TaskEnv) -> tuple[int, int, str, str]:
                oracle, phase, goal = session.corrector(threshold).look(env.sim_state(), env.gripper_command())
                return env.step_count, oracle, phase, goal

            step, oracle_index, phase, goal = session.run(look)
        body = dict(step=step, oracle_index=oracle_index, oracle_instruction=VOCABULARY[oracle_index], phase=phase,
                    goal=goal, rule=sorted(rule.kinds), threshold=threshold)
        if proposal is not None:
            v = judge(proposal, oracle_index, phase, goal, rule)
            body.update(proposal=proposal, disagreement=v.disagreement, failure=v.failure, failure_type=v.failure_type,
                        reflection=v.reflection, decided=v.decided)
        return OracleResponse(**body, server_ms=elapsed_ms(start))

    return app
