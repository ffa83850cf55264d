"""The relay to an external OpenAI-compatible MLLM server (vLLM, SGLang, Ollama, another Phoenix
server): the `openai` backend of the MPM and the MCM servers.

It sends a question about one frame with the vocabulary offered as a constrained choice where
the server takes one, snaps the reply to the vocabulary, and refuses replies too far from any
instruction (`UnusableReply`, a 502 naming the upstream and what it said). Plain chat turns
pass through, so the relay also serves our own OpenAI-compatible routes.
"""

from __future__ import annotations

import numpy as np

from phoenix.imaging import encode_png
from phoenix.instruction_snap import EmbedderPreload
from phoenix.mllm.motion import MotionResult
from phoenix.mllm.openai_client import ChoiceField, OpenAICompatibleClient, UpstreamError, image_data_uri
from phoenix.openai_routes import ChatResult
from phoenix.vocabulary import VOCABULARY


class UnusableReply(UpstreamError):
    """The upstream answered, but with text that is not a motion instruction."""


class OpenAIRelay:
    def __init__(self, base_url: str, model: str, api_key: str | None = None, timeout_s: float = 5.0,
                 choice_field: ChoiceField = "structured_outputs", min_similarity: float = 0.5,
                 max_tokens: int = 48) -> None:
        self.client = OpenAICompatibleClient(base_url, model, api_key, timeout_s, choice_field)
        self.model = model
        self.min_similarity = min_similarity
        self.max_tokens = max_tokens
        self.embedder = EmbedderPreload()

    def warm_up(self) -> None:  # the upstream may not be up yet: only the local snapping
        self.embedder.start()

    def ask_instruction(self, image: np.ndarray, question: str, history: tuple[tuple[str, str], ...] = ()) -> MotionResult:
        """The upstream's answer to `question` about `image`, snapped to the vocabulary."""
        reply = self.client.chat(image_data_uri(encode_png(image)), question, self.max_tokens, 0.0, list(VOCABULARY), history)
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
             choices: list[str] | None, history: tuple[tuple[str, str], ...] = ()) -> ChatResult:
        reply = self.client.chat(image_data_uri(encode_png(image)), text, max_tokens, temperature, choices, history)
        finish = reply.finish_reason if reply.finish_reason in ("stop", "length") else "stop"
        return ChatResult(reply.text, finish, reply.prompt_tokens or 0, reply.completion_tokens or 0)

    def info(self) -> dict:
        return {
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
