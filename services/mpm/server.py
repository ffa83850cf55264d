"""FastAPI server of the motion prediction module (`phoenix serve mpm`).

- `POST /v1/motion`: image + task -> one of the 37 instructions.
- `POST /v1/chat/completions`, `GET /v1/models`: OpenAI-compatible, so any OpenAI client (or
  another Phoenix server's `openai` backend) can use this MPM.
- `POST /v1/admin/reload`: serve another checkpoint without a restart (lifelong learning's new
  MPM). Only where the server has a bearer token (which the route then needs like every other)
  or was started with `--allow-reload`; 403 otherwise. The new checkpoint is loaded and warmed
  up beside the old one, then swapped in between requests: a request in flight finishes on the
  checkpoint it started on, every later one gets the new.
- `GET /v1/info` (the checkpoint served, its id, the reloads so far), `GET /healthz`.

Bad input answers 422 naming the field; an upstream failure of the `openai` backend answers
502 (bad or unusable reply) or 504 (timeout) with a message naming the upstream.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from fastapi import FastAPI

from phoenix.mllm.server_config import MLLMServerConfig, mllm_app
from phoenix.openai_routes import attach_openai_routes, decode_field
from phoenix.schemas.common import ErrorResponse
from phoenix.schemas.mpm import MotionRequest, MotionResponse, ReloadRequest, ReloadResponse
from phoenix.serving import ServiceError
from phoenix.timing import elapsed_ms

MAX_BODY_BYTES = 8 * 1024 * 1024
_ERRORS = {422: {"model": ErrorResponse}, 502: {"model": ErrorResponse}, 504: {"model": ErrorResponse}}
_RELOAD_ERRORS = {403: {"model": ErrorResponse}, 409: {"model": ErrorResponse}, 422: {"model": ErrorResponse}}


@dataclass(frozen=True)
class MPMServerConfig(MLLMServerConfig):
    allow_reload: bool = False  # POST /v1/admin/reload without a token (loopback, trusted users)

    ENV_PREFIX = "PHOENIX_MPM"

    @classmethod
    def from_env(cls):
        """The shared MLLM variables, and PHOENIX_MPM_ALLOW_RELOAD=1 for the reload route."""
        allow = os.environ.get(f"{cls.ENV_PREFIX}_ALLOW_RELOAD", "").strip().lower() in ("1", "true", "yes")
        return replace(super().from_env(), allow_reload=allow)

    @property
    def reload_allowed(self) -> bool:
        return bool(self.auth_token) or self.allow_reload


def make_backend(config: MPMServerConfig, checkpoint: Path | None = None):
    from services.mpm.backends import LocalBackend, OpenAIBackend

    if checkpoint is not None:
        config = replace(config, checkpoint=checkpoint)
    arguments = config.backend_arguments()
    return (LocalBackend if config.backend == "local" else OpenAIBackend)(*arguments)


def checkpoint_id(backend) -> str | None:
    meta = getattr(getattr(backend, "mllm", None), "meta", None)
    return meta.checkpoint_id if meta else None


class ReloadableBackend:
    """The backend behind one reference that a reload swaps. Each call reads the reference once,
    so it runs wholly on one checkpoint; swapping a reference is atomic, so no lock is held
    while serving and requests never wait for a reload's loading."""

    def __init__(self, backend, load: Callable[[Path], object]) -> None:
        self.current = backend
        self._load = load
        self._reloading = threading.Lock()
        self.reloads = 0
        self.reloaded_at: float | None = None

    @property
    def name(self) -> str:
        return self.current.name

    @property
    def model(self) -> str:
        return self.current.model

    def warm_up(self) -> None:
        self.current.warm_up()

    def predict(self, *args, **kwargs):
        return self.current.predict(*args, **kwargs)

    def chat(self, *args, **kwargs):
        return self.current.chat(*args, **kwargs)

    def info(self) -> dict:
        backend = self.current
        return {**backend.info(), "checkpoint_id": checkpoint_id(backend), "reloads": self.reloads,
                "reloaded_at": self.reloaded_at}

    def close(self) -> None:
        self.current.close()

    def reload(self, checkpoint: Path, warm_up: bool) -> tuple[object, object, float]:
        """Load `checkpoint`, warm it up, swap it in; (old backend, new backend, load ms)."""
        if self.current.name != "local":
            raise ServiceError(409, None, f"this server relays to an upstream ({self.current.name} backend); "
                                          "only a server of our own checkpoint (--backend local) reloads")
        if not self._reloading.acquire(blocking=False):
            raise ServiceError(409, None, "another reload is in progress; try again when it has answered")
        try:
            start = time.perf_counter()
            new = self._load(checkpoint)
            if warm_up:
                new.warm_up()
            load_ms = elapsed_ms(start)
            old, self.current = self.current, new
            self.reloads += 1
            self.reloaded_at = time.time()
        finally:
            self._reloading.release()
        old.close()  # calls still running on it hold their own reference; close frees nothing they need
        return old, new, load_ms


def _checked_checkpoint(text: str) -> Path:
    """The model directory of a reload request; 422 naming `body.checkpoint` when it is no MPM."""
    from phoenix.mllm.checkpoint import CheckpointError, MLLMMeta, resolve_model_dir

    try:
        directory = resolve_model_dir(Path(text))
        meta = MLLMMeta.load(directory)
    except CheckpointError as exc:
        raise ServiceError(422, "body.checkpoint", str(exc)) from None
    if meta is not None and meta.purpose != "mpm":
        raise ServiceError(422, "body.checkpoint", f"{directory} is an {meta.purpose} checkpoint, not an MPM")
    return directory


def create_app(config: MPMServerConfig | None = None, backend=None) -> FastAPI:
    config = config or MPMServerConfig.from_env()
    backend = ReloadableBackend(backend or make_backend(config), lambda path: make_backend(config, path))
    app, served_name = mllm_app("Phoenix motion prediction module", "mpm", config, backend, MAX_BODY_BYTES)

    @app.post("/v1/motion", response_model=MotionResponse, responses=_ERRORS)
    def motion(req: MotionRequest) -> MotionResponse:
        start = time.perf_counter()
        image = decode_field("body.image", req.image)
        serving = backend.current  # one checkpoint for the whole answer, even across a reload
        result = serving.predict(image, req.task, req.decoding)
        return MotionResponse(
            instruction=result.matched(),
            score=result.score,
            raw_text=result.raw_text,
            in_vocabulary=result.in_vocabulary,
            decoding=result.decoding,
            backend=serving.name,
            model=serving.model,
            server_ms=elapsed_ms(start),
            upstream_ms=result.upstream_ms,
        )

    @app.post("/v1/admin/reload", response_model=ReloadResponse, responses=_RELOAD_ERRORS)
    def reload(req: ReloadRequest) -> ReloadResponse:
        start = time.perf_counter()
        if not config.reload_allowed:
            raise ServiceError(403, None, "reloading is off on this server: start it with --auth-token-env VAR "
                                          "(the route then needs that bearer token) or with --allow-reload")
        directory = _checked_checkpoint(req.checkpoint)
        from phoenix.mllm.checkpoint import CheckpointError

        try:
            old, new, load_ms = backend.reload(directory, config.warm_up)
        except CheckpointError as exc:
            raise ServiceError(422, "body.checkpoint", str(exc)) from None
        meta = new.mllm.meta
        return ReloadResponse(checkpoint=str(directory), checkpoint_id=checkpoint_id(new),
                              previous_checkpoint_id=checkpoint_id(old), trained_steps=meta.trained_steps if meta else None,
                              reloads=backend.reloads, load_ms=load_ms, server_ms=elapsed_ms(start))

    attach_openai_routes(app, backend, served_name, _ERRORS)
    return app
