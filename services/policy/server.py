"""FastAPI server around a policy checkpoint (`phoenix serve policy --checkpoint DIR`)."""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import io
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fastapi import FastAPI, Request
from PIL import Image

from phoenix import __version__
from phoenix.batching import BatchSettings, MicroBatcher
from phoenix.imaging import ImageDecodeError, decode_image
from phoenix.instruction_snap import snap_instruction
from phoenix.schemas.common import ErrorResponse, MatchedInstruction
from phoenix.schemas.observation import Observation
from phoenix.schemas.policy import ActRequest, ActResponse, PolicySessionResponse
from phoenix.serving import ServiceError, client_identity, install_auth, install_common, install_health_and_info, token_from_env
from phoenix.sessions import SessionStore, bounds_from_env
from phoenix.timing import elapsed_ms
from services.policy.inference import ChunkRequest, History, PolicyRunner, traced_by_default

MAX_BODY_BYTES = 8 * 1024 * 1024  # 16 frames of 84x84 PNG are ~0.5 MB; this leaves room for bigger cameras
_ERRORS = {404: {"model": ErrorResponse}, 422: {"model": ErrorResponse}, 429: {"model": ErrorResponse}}


@dataclass(frozen=True)
class PolicyServerConfig:
    checkpoint: Path
    max_sessions: int = 64
    idle_timeout_s: float = 600.0
    threads: int = 1
    batch: BatchSettings = BatchSettings()  # concurrent /v1/act requests share a forward pass
    max_sessions_per_client: int | None = None  # None: max_sessions (see phoenix.sessions)
    reclaim_idle_s: float = 60.0
    frame_cache: int = 4096  # encoded frames kept for reuse while they stay in a history (0: off)
    eager: bool = False  # no TorchScript (services/policy/tracing.py): for debugging and comparison

    auth_token: str | None = None  # bearer token every route but /healthz requires

    @classmethod
    def from_env(cls) -> "PolicyServerConfig":
        return cls(
            checkpoint=Path(os.environ.get("PHOENIX_POLICY_CHECKPOINT", "runs/policy/cpu")),
            max_sessions=int(os.environ.get("PHOENIX_POLICY_MAX_SESSIONS", cls.max_sessions)),
            idle_timeout_s=float(os.environ.get("PHOENIX_POLICY_IDLE_TIMEOUT_S", cls.idle_timeout_s)),
            threads=int(os.environ.get("PHOENIX_POLICY_THREADS", cls.threads)),
            batch=BatchSettings.from_env("PHOENIX_POLICY"),
            **bounds_from_env("PHOENIX_POLICY", cls.reclaim_idle_s),
            frame_cache=int(os.environ.get("PHOENIX_POLICY_FRAME_CACHE", cls.frame_cache)),
            eager=not traced_by_default(),
            auth_token=token_from_env(os.environ.get("PHOENIX_AUTH_TOKEN_ENV")),
        )


def decode_frame(obs: Observation, field: str, camera: str, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A wire observation -> (uint8 (S, S, 3) image of `camera`, (9,) proprio); errors name `field`."""
    data = obs.images.get(camera)
    if data is None:
        raise ServiceError(422, f"{field}.images", f"no {camera!r} image (the camera this policy was trained on); got {sorted(obs.images)}")
    try:
        raw = base64.b64decode(data.partition(",")[2] if data.startswith("data:") else data, validate=True)
        with Image.open(io.BytesIO(raw)) as header:  # only the header is read here
            mode = header.mode
    except (binascii.Error, ValueError, OSError):
        mode = None  # decode_image below gives the precise message
    try:
        if mode is not None and mode != "RGB":
            raise ImageDecodeError(f"image must have 3 channels (RGB), got mode {mode}")
        image = decode_image(data, expected_size=(size, size))
    except ImageDecodeError as exc:
        raise ServiceError(422, f"{field}.images.{camera}", str(exc)) from None
    return image, obs.proprio.flat()


def create_app(config: PolicyServerConfig | None = None) -> FastAPI:
    import torch

    config = config or PolicyServerConfig.from_env()
    torch.set_num_threads(max(1, config.threads))
    runner = PolicyRunner.from_checkpoint(config.checkpoint, fast=not config.eager, frame_cache=config.frame_cache,
                                          concurrency=config.batch.workers)
    cfg, meta = runner.config, runner.meta
    warm = runner.new_history()
    warm.push(np.zeros((cfg.image_size, cfg.image_size, 3), np.uint8), np.zeros(cfg.proprio_dim, np.float32))
    runner.act(warm, 0)  # first-call allocations happen now, not in a client's request
    batcher = MicroBatcher(runner.act_many, config.batch, name="policy-batcher")
    camera = cfg.image_key.removesuffix("_image")
    sessions: SessionStore[History] = SessionStore(config.max_sessions, config.idle_timeout_s, kind="policy session",
                                                   max_per_client=config.max_sessions_per_client,
                                                   reclaim_idle_s=config.reclaim_idle_s)

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI):
        yield
        batcher.close()

    app = FastAPI(title="Phoenix motion-conditioned diffusion policy", version=__version__, lifespan=lifespan)
    app.state.runner = runner
    install_common(app, max_body_bytes=MAX_BODY_BYTES)
    install_auth(app, config.auth_token)

    install_health_and_info(
        app,
        "policy",
        lambda: {
            "preset": cfg.preset,
            "history": cfg.history,
            "chunk": cfg.chunk,
            "action_dim": cfg.action_dim,
            "image_size": cfg.image_size,
            "camera": camera,
            "condition_mode": cfg.condition_mode,
            "sampler": cfg.sampler,
            "inference_steps": cfg.inference_steps,
            "checkpoint_id": meta.checkpoint_id,
            "train_step": meta.step,
            "tasks": meta.tasks,
            "sessions": len(sessions),
            "max_sessions": config.max_sessions,
            "max_sessions_per_client": sessions.max_per_client,
            "reclaims": sessions.reclaims,
            "batching": batcher.info(),
            "frame_cache": runner.frames.info() if runner.frames is not None else None,
            "traced": runner.policy.fast_inference_info(),
        },
    )

    @app.post("/v1/sessions", response_model=PolicySessionResponse, responses=_ERRORS)
    def create_session(request: Request) -> PolicySessionResponse:
        start = time.perf_counter()
        key, _ = sessions.create(runner.new_history, client_identity(request))
        return PolicySessionResponse(session_id=key, history=cfg.history, server_ms=elapsed_ms(start))

    @app.post("/v1/sessions/{session_id}/reset", response_model=PolicySessionResponse, responses=_ERRORS)
    def reset_session(session_id: str) -> PolicySessionResponse:
        """Clear the history: call at every episode start."""
        start = time.perf_counter()
        sessions.get(session_id).reset()
        return PolicySessionResponse(session_id=session_id, history=cfg.history, server_ms=elapsed_ms(start))

    @app.delete("/v1/sessions/{session_id}", responses=_ERRORS)
    def delete_session(session_id: str) -> dict:
        sessions.delete(session_id)
        return {"deleted": session_id}

    # Async: the route awaits the batcher instead of parking one thread-pool thread per waiting
    # robot; with 32 robots those threads' wake-ups fought the batch for the GIL.
    @app.post("/v1/act", response_model=ActResponse, responses=_ERRORS)
    async def act(req: ActRequest) -> ActResponse:
        start = time.perf_counter()
        if req.steps is not None and req.steps > cfg.train_timesteps:
            raise ServiceError(422, "steps", f"at most {cfg.train_timesteps} (the training schedule's length), got {req.steps}")
        # Instruction and frames are checked before anything is pushed: a bad request must not
        # leave half its frames in a session's history.
        if req.instruction_index is not None:
            instruction = MatchedInstruction.of_index(req.instruction_index)
        else:
            instruction = snap_instruction(req.instruction or "").matched()
        if req.session_id is None and len(req.observations) > cfg.history:
            raise ServiceError(422, "observations", f"at most {cfg.history} frames (the policy's history H) without a session, got {len(req.observations)}")
        frames = [decode_frame(obs, f"observations.{i}", camera, cfg.image_size) for i, obs in enumerate(req.observations)]
        with sessions.use(req.session_id) if req.session_id is not None else nullcontext(History(cfg.history)) as history:
            for frame in frames:
                history.push(*frame)
            if not len(history):
                raise ServiceError(422, "observations", "the session has no frames yet: send at least one")
            images, proprio = history.stacked()
            actions = await asyncio.wrap_future(batcher.submit(
                ChunkRequest(images, proprio, instruction.index, req.sampler, req.steps, req.seed)))
        return ActResponse(
            actions=actions.tolist(),
            instruction=instruction,
            session_id=req.session_id,
            frames=len(history),
            sampler=req.sampler or cfg.sampler,
            steps=req.steps or cfg.inference_steps,
            checkpoint_id=meta.checkpoint_id,
            server_ms=elapsed_ms(start),
        )

    return app
