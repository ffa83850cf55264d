"""Where the MPM's answer comes from: our own checkpoint (`local`) or any OpenAI-compatible
MLLM server (`openai`). Both return a `MotionResult`; the server does the wire work."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from phoenix.batching import BatchSettings
from phoenix.instruction_snap import EmbedderPreload
from phoenix.mllm.motion import MotionResult, mpm_question, predict_motion
from phoenix.mllm.openai_client import ChoiceField
from phoenix.mllm.relay import OpenAIRelay
from phoenix.mllm.scoring_batcher import ModelLock, ScoringBatcher
from phoenix.mllm.chat import chat_answer
from phoenix.openai_routes import ChatBackend, ChatResult
from phoenix.vocabulary import vocabulary_hash


class MotionBackend(ChatBackend, Protocol):
    """What the MPM server needs of a backend: the motion question, plain chat, info."""

    name: str

    def warm_up(self) -> None: ...

    def predict(self, image: np.ndarray, task: str, decoding: str | None = None) -> MotionResult: ...

    def info(self) -> dict: ...

    def close(self) -> None: ...


class LocalBackend:
    """Our checkpoint, in this process. Calls are serialised: on 2 cores, parallel forward
    passes only fight over the same cores."""

    name = "local"

    def __init__(self, checkpoint: Path, default_decoding: str = "scored", threads: int = 1,
                 batch: BatchSettings | None = None, max_new_tokens: int = 32):
        import torch

        from phoenix.mllm.checkpoint import load_mllm

        torch.set_num_threads(threads)
        self.mllm = load_mllm(checkpoint, expected_vocabulary_hash=vocabulary_hash())
        self.mllm.model.eval()
        self.checkpoint = Path(checkpoint)
        self.default_decoding = default_decoding
        self.max_new_tokens = max_new_tokens
        self.threads = threads
        self._lock = ModelLock()
        meta = self.mllm.meta
        self.model = f"phoenix-mpm-{meta.preset}" if meta else "phoenix-mpm"
        self.preset = meta.preset if meta else "unknown"
        self.embedder = EmbedderPreload()
        # A server batches concurrent scored requests; in-process callers score directly.
        self.scorer = ScoringBatcher(self.mllm, batch, self._lock) if batch is not None else None

    def warm_up(self) -> None:
        self.embedder.start()
        image = np.zeros((self.mllm.transform.size,) * 2 + (3,), np.uint8)
        self.predict(image, "warm up", "scored")
        self.predict(image, "warm up", "greedy")

    def predict(self, image: np.ndarray, task: str, decoding: str | None = None) -> MotionResult:
        decoding = decoding or self.default_decoding
        if decoding == "scored" and self.scorer is not None:  # the batcher takes the lock for its batch
            return predict_motion(self.mllm, image, task, decoding, self.max_new_tokens, snap=self.embedder.snap,
                                  scorer=self.scorer)
        with self._lock.exclusive():
            return predict_motion(self.mllm, image, task, decoding, self.max_new_tokens, snap=self.embedder.snap)

    def chat(self, image: np.ndarray, text: str, max_tokens: int, temperature: float, seed: int | None,
             choices: list[str] | None, history: tuple[tuple[str, str], ...] = ()) -> ChatResult:
        """The MPM answers one question about one frame: earlier turns are not part of its prompt."""
        with self._lock.exclusive():
            return chat_answer(self.mllm, image, text, max_tokens, temperature, seed, choices)

    def info(self) -> dict:
        meta = self.mllm.meta
        return {
            "backend": self.name,
            "model": self.model,
            "preset": self.preset,
            "checkpoint": str(self.checkpoint),
            "trained_steps": meta.trained_steps if meta else None,
            "checkpoint_vocabulary_hash": meta.vocabulary_hash if meta else None,
            "image_size": self.mllm.transform.size,
            "camera": self.mllm.camera,  # the view it learned from: the one to send it
            "default_decoding": self.default_decoding,
            "threads": self.threads,
            "embedder_ready": self.embedder.ready,
            "embedder_error": self.embedder.error,
            "batching": self.scorer.info() if self.scorer is not None else None,
        }

    def close(self) -> None:
        if self.scorer is not None:
            self.scorer.close()


class OpenAIBackend:
    """Any OpenAI-compatible MLLM server, through the shared relay: the MPM question, the image
    as a data URI, the vocabulary as a constrained choice where the server takes one."""

    name = "openai"

    def __init__(self, base_url: str, model: str, api_key: str | None = None, timeout_s: float = 5.0,
                 choice_field: ChoiceField = "structured_outputs", min_similarity: float = 0.5,
                 max_tokens: int = 48):
        self.relay = OpenAIRelay(base_url, model, api_key, timeout_s, choice_field, min_similarity, max_tokens)
        self.model = model
        self.preset = "remote"
        self.default_decoding = "remote"

    def warm_up(self) -> None:
        self.relay.warm_up()

    def predict(self, image: np.ndarray, task: str, decoding: str | None = None) -> MotionResult:
        # `decoding` is the local backend's choice; remotely the vocabulary is always offered
        # as a constrained choice, and free text is snapped when the server ignores it.
        return self.relay.ask_instruction(image, mpm_question(task))

    def chat(self, image: np.ndarray, text: str, max_tokens: int, temperature: float, seed: int | None,
             choices: list[str] | None, history: tuple[tuple[str, str], ...] = ()) -> ChatResult:
        return self.relay.chat(image, text, max_tokens, temperature, seed, choices, history)

    def info(self) -> dict:
        return {"backend": self.name, "model": self.model, "preset": self.preset, **self.relay.info()}

    def close(self) -> None:
        self.relay.close()
