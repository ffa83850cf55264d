"""Where the MPM's answer comes from: our own checkpoint (`local`) or any OpenAI-compatible
MLLM server (`openai`). Both return a `MotionResult`; the server does the wire work."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phoenix.imaging import encode_png
from phoenix.instruction_snap import snap_instruction
from phoenix.mllm.openai_client import ChoiceField, OpenAICompatibleClient, UpstreamError, image_data_uri
from phoenix.vocabulary import VOCABULARY, vocabulary_hash
from phoenix.mllm.motion import MotionResult, mpm_question, predict_motion


@dataclass(frozen=True)
class ChatResult:
    text: str
    finish_reason: str  # stop | length
    prompt_tokens: int
    completion_tokens: int


class UnusableReply(UpstreamError):
    """The upstream answered, but with text that is not a motion instruction."""


class EmbedderPreload:
    """Loads the snapping embedder (MiniLM, seconds) in the background at start-up, so the
    first reply that needs it does not pay for it; snapping waits for it only if still loading."""

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self.error: str | None = None

    def start(self) -> None:
        def load() -> None:
            from phoenix.instruction_snap import default_embedder

            try:
                default_embedder()
            except Exception as exc:  # reported in /v1/info; snapping will raise it again when used
                self.error = f"{type(exc).__name__}: {exc}"

        if self._thread is None:
            self._thread = threading.Thread(target=load, name="embedder-preload", daemon=True)
            self._thread.start()

    @property
    def ready(self) -> bool:
        return self._thread is not None and not self._thread.is_alive()

    def snap(self, text: str):
        if self._thread is not None:
            self._thread.join()
        return snap_instruction(text)


class LocalBackend:
    """Our checkpoint, in this process. Calls are serialised: on 2 cores, parallel forward
    passes only fight over the same cores."""

    name = "local"

    def __init__(self, checkpoint: Path, default_decoding: str = "scored", threads: int = 1, max_new_tokens: int = 32):
        import torch

        from phoenix.mllm.checkpoint import load_mllm

        torch.set_num_threads(threads)
        self.mllm = load_mllm(checkpoint, expected_vocabulary_hash=vocabulary_hash())
        self.mllm.model.eval()
        self.checkpoint = Path(checkpoint)
        self.default_decoding = default_decoding
        self.max_new_tokens = max_new_tokens
        self.threads = threads
        self._lock = threading.Lock()
        meta = self.mllm.meta
        self.model = f"phoenix-mpm-{meta.preset}" if meta else "phoenix-mpm"
        self.preset = meta.preset if meta else "unknown"
        self.embedder = EmbedderPreload()

    def warm_up(self) -> None:
        self.embedder.start()
        image = np.zeros((self.mllm.transform.size,) * 2 + (3,), np.uint8)
        self.predict(image, "warm up", "scored")
        self.predict(image, "warm up", "greedy")

    def predict(self, image: np.ndarray, task: str, decoding: str | None = None) -> MotionResult:
        with self._lock:
            return predict_motion(self.mllm, image, task, decoding or self.default_decoding, self.max_new_tokens,
                                  snap=self.embedder.snap)

    def chat(self, image: np.ndarray, text: str, max_tokens: int, temperature: float, seed: int | None,
             choices: list[str] | None) -> ChatResult:
        from phoenix.mllm.decoding import generate, score_candidates
        from phoenix.mllm.prompting import user_prompt

        turn = user_prompt(text)
        with self._lock:
            if choices:
                scores = score_candidates(self.mllm, image, turn, choices)
                answer = self.mllm.codec.answer_ids(turn, choices[scores.best])
                return ChatResult(choices[scores.best], "stop", scores.prompt_tokens, len(answer))
            out = generate(self.mllm, image, turn, max_new_tokens=max_tokens, temperature=temperature, seed=seed)
        return ChatResult(out.text, "stop" if out.finished else "length", out.prompt_tokens, len(out.token_ids) + int(out.finished))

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
            "default_decoding": self.default_decoding,
            "threads": self.threads,
            "embedder_ready": self.embedder.ready,
            "embedder_error": self.embedder.error,
        }

    def close(self) -> None:
        pass


class OpenAIBackend:
    """Any OpenAI-compatible MLLM server: the same question, the image as a data URI, the
    vocabulary as a constrained choice where the server takes one; the reply is snapped."""

    name = "openai"

    def __init__(self, base_url: str, model: str, api_key: str | None = None, timeout_s: float = 5.0,
                 choice_field: ChoiceField = "structured_outputs", min_similarity: float = 0.5,
                 max_tokens: int = 48):
        self.client = OpenAICompatibleClient(base_url, model, api_key, timeout_s, choice_field)
        self.model = model
        self.preset = "remote"
        self.default_decoding = "remote"
        self.min_similarity = min_similarity
        self.max_tokens = max_tokens
        self.embedder = EmbedderPreload()

    def warm_up(self) -> None:  # the upstream may not be up yet: only the local snapping
        self.embedder.start()

    def predict(self, image: np.ndarray, task: str, decoding: str | None = None) -> MotionResult:
        # `decoding` is the local backend's choice; remotely the vocabulary is always offered
        # as a constrained choice, and free text is snapped when the server ignores it.
        reply = self.client.chat(image_data_uri(encode_png(image)), mpm_question(task), self.max_tokens, 0.0, list(VOCABULARY))
        snap = self.embedder.snap(reply.text)
        if snap.method == "embedding" and snap.similarity < self.min_similarity:
            raise UnusableReply(
                502,
                f"upstream {self.client.url} replied {reply.text[:120]!r}, not a motion instruction "
                f"(nearest {snap.instruction!r} at similarity {snap.similarity:.2f} < {self.min_similarity})",
            )
        return MotionResult(
            snap.index, snap.instruction, None, reply.text, snap.in_vocabulary, snap.method,
            snap.similarity if snap.method == "embedding" else None,
            "remote-constrained" if reply.constrained else "remote-free", reply.ms,
        )

    def chat(self, image: np.ndarray, text: str, max_tokens: int, temperature: float, seed: int | None,
             choices: list[str] | None) -> ChatResult:
        reply = self.client.chat(image_data_uri(encode_png(image)), text, max_tokens, temperature, choices)
        finish = reply.finish_reason if reply.finish_reason in ("stop", "length") else "stop"
        return ChatResult(reply.text, finish, reply.prompt_tokens or 0, reply.completion_tokens or 0)

    def info(self) -> dict:
        return {
            "backend": self.name,
            "model": self.model,
            "preset": self.preset,
            "base_url": self.client.base_url,
            "timeout_s": self.client.timeout_s,
            "choice_field": self.client.choice_field,
            "constrained_choice_supported": self.client.choice_supported,
            "min_similarity": self.min_similarity,
            "embedder_ready": self.embedder.ready,
            "embedder_error": self.embedder.error,
        }

    def close(self) -> None:
        self.client.close()

