"""The configuration every MLLM server shares (the MPM's and the MCM's): which backend, our
checkpoint or an OpenAI-compatible upstream, and how to talk to it. Each server subclasses it
with its own environment prefix (`PHOENIX_MPM_...`, `PHOENIX_MCM_...`)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from phoenix.batching import BatchSettings
from phoenix.serving import token_from_env

# Two scoring batches at once: on 2 cores, 8 concurrent MCM sessions got 2.2-2.4x one session's
# calls with two workers against 1.6-1.7x with one (docs/benchmarks.md, session 26), the MPM's
# 1.9-2.2x against 1.6x, and one session the same either way.
MLLM_BATCH = BatchSettings(workers=2)


@dataclass(frozen=True)
class MLLMServerConfig:
    backend: str = "local"  # local | openai
    checkpoint: Path | None = None
    decoding: str = "scored"
    threads: int = 1
    served_model_name: str | None = None  # the `model` name clients use on /v1/chat/completions
    base_url: str | None = None
    remote_model: str | None = None
    api_key: str | None = None
    timeout_s: float = 5.0
    choice_field: str = "structured_outputs"
    min_similarity: float = 0.5
    warm_up: bool = True
    auth_token: str | None = None  # this server's own bearer token (api_key is the upstream's)
    batch: BatchSettings = MLLM_BATCH  # concurrent scored requests share forward passes (local backend)

    ENV_PREFIX: ClassVar[str] = "PHOENIX_MLLM"

    @classmethod
    def from_env(cls):
        """{PREFIX}_BACKEND, _CHECKPOINT, _DECODING, _THREADS, _SERVED_MODEL_NAME, _BASE_URL, _MODEL,
        _TIMEOUT_S, _CHOICE_FIELD, _MIN_SIMILARITY, _MAX_BATCH, _BATCH_WINDOW_MS, _BATCH_WORKERS; the upstream's key is read from the variable
        that {PREFIX}_API_KEY_ENV names, never stored in the environment of the config itself."""
        def env(name: str, default=None):
            value = os.environ.get(f"{cls.ENV_PREFIX}_{name}")
            return value if value not in (None, "") else default

        checkpoint, key_var = env("CHECKPOINT"), env("API_KEY_ENV")
        return cls(
            backend=env("BACKEND", cls.backend), checkpoint=Path(checkpoint) if checkpoint else None,
            decoding=env("DECODING", cls.decoding), threads=int(env("THREADS", cls.threads)),
            served_model_name=env("SERVED_MODEL_NAME"), base_url=env("BASE_URL"), remote_model=env("MODEL"),
            api_key=os.environ.get(key_var) if key_var else None, timeout_s=float(env("TIMEOUT_S", cls.timeout_s)),
            choice_field=env("CHOICE_FIELD", cls.choice_field),
            min_similarity=float(env("MIN_SIMILARITY", cls.min_similarity)),
            auth_token=token_from_env(os.environ.get("PHOENIX_AUTH_TOKEN_ENV")),
            batch=BatchSettings.from_env(cls.ENV_PREFIX, MLLM_BATCH),
        )

    def backend_arguments(self) -> tuple:
        """The positional arguments of the chosen backend class; ValueError when some are missing."""
        if self.backend == "local":
            if self.checkpoint is None:
                raise ValueError("the local backend needs --checkpoint DIR")
            return (self.checkpoint, self.decoding, self.threads, self.batch)
        if self.backend == "openai":
            if not self.base_url or not self.remote_model:
                raise ValueError("the openai backend needs --base-url URL and --model NAME")
            return (self.base_url, self.remote_model, self.api_key, self.timeout_s, self.choice_field, self.min_similarity)
        raise ValueError(f"unknown backend {self.backend!r}; choose local or openai")


def mllm_app(title: str, service: str, config: MLLMServerConfig, backend, max_body_bytes: int):
    """The FastAPI app both MLLM servers start from: the backend warmed up before `/healthz`
    says ready (first-call costs, the snapping embedder), closed at shutdown, the shared error
    handling, health and info. Returns (app, the model name served on the OpenAI routes)."""
    import contextlib

    from fastapi import FastAPI

    from phoenix import __version__
    from phoenix.serving import install_auth, install_common, install_health_and_info

    if config.warm_up:
        backend.warm_up()
    served_name = config.served_model_name or backend.model

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI):
        yield
        backend.close()

    app = FastAPI(title=title, version=__version__, lifespan=lifespan)
    app.state.backend = backend
    install_common(app, max_body_bytes=max_body_bytes)
    install_auth(app, config.auth_token)
    install_health_and_info(app, service, lambda: {**backend.info(), "served_model_name": served_name})
    return app, served_name
