"""FastAPI server around a policy checkpoint (`phoenix serve policy --checkpoint DIR`)."""

from __future__ import annotations

import base64
import binascii
import io
import os
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from PIL import Image

from phoenix import __version__
from phoenix.imaging import ImageDecodeError, decode_image
from phoenix.instruction_snap import snap_instruction
from phoenix.schemas.common import ErrorResponse
from phoenix.schemas.policy import ActRequest, ActResponse, PolicyObservation, PolicySession
from phoenix.serving import install_common, install_health_and_info
from phoenix.vocabulary import VOCABULARY
from phoenix.timing import elapsed_ms
from services.policy.inference import History, PolicyRunner

MAX_BODY_BYTES = 8 * 1024 * 1024  # 16 frames of 84x84 PNG are ~0.5 MB; this leaves room for bigger cameras
_ERRORS = {404: {"model": ErrorResponse}, 422: {"model": ErrorResponse}, 429: {"model": ErrorResponse}}


@dataclass(frozen=True)
class PolicyServerConfig:
    checkpoint: Path
    max_sessions: int = 64
    idle_timeout_s: float = 600.0
    threads: int = 1

    @classmethod
    def from_env(cls) -> "PolicyServerConfig":
        return cls(
            checkpoint=Path(os.environ.get("PHOENIX_POLICY_CHECKPOINT", "runs/policy/cpu")),
            max_sessions=int(os.environ.get("PHOENIX_POLICY_MAX_SESSIONS", cls.max_sessions)),
            idle_timeout_s=float(os.environ.get("PHOENIX_POLICY_IDLE_TIMEOUT_S", cls.idle_timeout_s)),
            threads=int(os.environ.get("PHOENIX_POLICY_THREADS", cls.threads)),
        )


class InputError(Exception):
    """Bad input found after schema validation (needs the checkpoint's sizes); names the field."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


class Sessions:
    """Per-session histories with an upper bound and idle expiry (checked on every access)."""

    def __init__(self, max_sessions: int, idle_timeout_s: float, history: int) -> None:
        self.max, self.timeout, self.length = max_sessions, idle_timeout_s, history
        self._items: dict[str, tuple[History, float]] = {}
        self._lock = threading.Lock()

    def _reap(self, now: float) -> None:
        for key in [k for k, (_, seen) in self._items.items() if now - seen > self.timeout]:
            del self._items[key]

    def create(self) -> str:
        now = time.monotonic()
        with self._lock:
            self._reap(now)
            if len(self._items) >= self.max:
                raise InputError(429, f"sessions: all {self.max} sessions are in use; DELETE one or wait for idle ones to expire")
            key = uuid.uuid4().hex[:16]
            self._items[key] = (History(self.length), now)
            return key

    def get(self, key: str) -> History:
        now = time.monotonic()
        with self._lock:
            self._reap(now)
            if key not in self._items:
                raise InputError(404, f"session_id: no session {key!r} (never created, deleted, or expired after {self.timeout:.0f} s idle)")
            history, _ = self._items[key]
            self._items[key] = (history, now)
            return history

    def delete(self, key: str) -> None:
        with self._lock:
            if self._items.pop(key, None) is None:
                raise InputError(404, f"session_id: no session {key!r}")

    def __len__(self) -> int:
        return len(self._items)


def decode_frame(obs: PolicyObservation, field: str, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A wire observation -> (uint8 (S, S, 3) image, (9,) proprio); errors name `field`."""
    try:
        raw = base64.b64decode(obs.image.partition(",")[2] if obs.image.startswith("data:") else obs.image, validate=True)
        with Image.open(io.BytesIO(raw)) as header:  # only the header is read here
            mode = header.mode
    except (binascii.Error, ValueError, OSError):
        mode = None  # decode_image below gives the precise message
    try:
        if mode is not None and mode != "RGB":
            raise ImageDecodeError(f"image must have 3 channels (RGB), got mode {mode}")
        image = decode_image(obs.image, expected_size=(size, size))
    except ImageDecodeError as exc:
        raise InputError(422, f"{field}.image: {exc}") from None
    return image, np.asarray(obs.proprio, dtype=np.float32)


def create_app(config: PolicyServerConfig | None = None) -> FastAPI:
    import torch

    config = config or PolicyServerConfig.from_env()
    torch.set_num_threads(max(1, config.threads))
    runner = PolicyRunner.from_checkpoint(config.checkpoint)
    cfg, meta = runner.config, runner.meta
    warm = runner.new_history()
    warm.push(np.zeros((cfg.image_size, cfg.image_size, 3), np.uint8), np.zeros(cfg.proprio_dim, np.float32))
    runner.act(warm, 0)  # first-call allocations happen now, not in a client's request
    sessions = Sessions(config.max_sessions, config.idle_timeout_s, cfg.history)

    app = FastAPI(title="Phoenix motion-conditioned diffusion policy", version=__version__)
    app.state.runner = runner
    install_common(app, max_body_bytes=MAX_BODY_BYTES)

    @app.exception_handler(InputError)
    async def input_error(_: Request, exc: InputError) -> JSONResponse:
        return JSONResponse(status_code=exc.status, content={"detail": str(exc)})

    install_health_and_info(
        app,
        "policy",
        lambda: {
            "preset": cfg.preset,
            "history": cfg.history,
            "chunk": cfg.chunk,
            "action_dim": cfg.action_dim,
            "image_size": cfg.image_size,
            "camera": cfg.image_key.removesuffix("_image"),
            "condition_mode": cfg.condition_mode,
            "sampler": cfg.sampler,
            "inference_steps": cfg.inference_steps,
            "checkpoint_id": meta.checkpoint_id,
            "train_step": meta.step,
            "tasks": meta.tasks,
            "sessions": len(sessions),
            "max_sessions": config.max_sessions,
        },
    )

    @app.post("/v1/sessions", response_model=PolicySession, responses=_ERRORS)
    def create_session() -> PolicySession:
        start = time.perf_counter()
        key = sessions.create()
        return PolicySession(session_id=key, history=cfg.history, server_ms=elapsed_ms(start))

    @app.post("/v1/sessions/{session_id}/reset", response_model=PolicySession, responses=_ERRORS)
    def reset_session(session_id: str) -> PolicySession:
        """Clear the history: call at every episode start."""
        start = time.perf_counter()
        sessions.get(session_id).reset()
        return PolicySession(session_id=session_id, history=cfg.history, server_ms=elapsed_ms(start))

    @app.delete("/v1/sessions/{session_id}", responses=_ERRORS)
    def delete_session(session_id: str) -> dict:
        sessions.delete(session_id)
        return {"deleted": session_id}

    @app.post("/v1/act", response_model=ActResponse, responses=_ERRORS)
    def act(req: ActRequest) -> ActResponse:
        start = time.perf_counter()
        if req.steps is not None and req.steps > cfg.train_timesteps:
            raise InputError(422, f"steps: at most {cfg.train_timesteps} (the training schedule's length), got {req.steps}")
        # The instruction first: a bad one must not leave a frame in a session's history.
        if req.instruction_index is not None:
            index, match, similarity = req.instruction_index, "index", 1.0
        else:
            snapped = snap_instruction(req.instruction or "")
            index, match, similarity = snapped.index, snapped.method, snapped.similarity
        if req.session_id is not None:
            assert req.observation is not None  # the schema guarantees it
            frame = decode_frame(req.observation, "observation", cfg.image_size)
            history = sessions.get(req.session_id)
            history.push(*frame)
        else:
            assert req.observations is not None
            if len(req.observations) > cfg.history:
                raise InputError(422, f"observations: at most {cfg.history} frames (the policy's history H), got {len(req.observations)}")
            history = History(cfg.history)
            for i, obs in enumerate(req.observations):
                history.push(*decode_frame(obs, f"observations.{i}", cfg.image_size))
        actions = runner.act(history, index, sampler=req.sampler, steps=req.steps, seed=req.seed)
        return ActResponse(
            actions=actions.tolist(),
            instruction=VOCABULARY[index],
            instruction_index=index,
            match=match,
            similarity=similarity,
            session_id=req.session_id,
            frames=len(history),
            sampler=req.sampler or cfg.sampler,
            steps=req.steps or cfg.inference_steps,
            checkpoint_id=meta.checkpoint_id,
            server_ms=elapsed_ms(start),
        )

    return app

