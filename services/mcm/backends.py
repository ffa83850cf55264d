"""Where the MCM's answers come from: our checkpoint (`local`) or any OpenAI-compatible MLLM
server (`openai`), asked the same two turns. Both return a `CorrectionResult`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from phoenix.batching import BatchSettings
from phoenix.instruction_snap import EmbedderPreload
from phoenix.mllm.correction import (
    CorrectionResult, correct, failure_threshold, history_length, mcm_question, parse_turn1, turn2_context,
)
from phoenix.mllm.motion import mpm_question
from phoenix.mllm.openai_client import ChoiceField
from phoenix.mllm.relay import OpenAIRelay, UnusableReply
from phoenix.mllm.scoring_batcher import ModelLock, ScoringBatcher
from phoenix.mllm.chat import chat_answer
from phoenix.openai_routes import ChatResult
from phoenix.vocabulary import VOCABULARY, vocabulary_hash


class LocalBackend:
    """An MCM checkpoint in this process; calls are serialised (2 cores: parallel passes contend)."""

    name = "local"

    def __init__(self, checkpoint: Path, default_decoding: str = "scored", threads: int = 1,
                 batch: BatchSettings | None = None) -> None:
        import torch

        from phoenix.mllm.checkpoint import load_mllm

        torch.set_num_threads(threads)
        self.mllm = load_mllm(checkpoint, expected_vocabulary_hash=vocabulary_hash())
        self.mllm.model.eval()
        meta = self.mllm.meta
        if meta is not None and meta.purpose != "mcm":
            from phoenix.mllm.checkpoint import CheckpointError

            raise CheckpointError(f"{checkpoint}: a {meta.purpose!r} checkpoint, not an MCM (train one with `phoenix train mcm`)")
        self.checkpoint, self.default_decoding, self.threads = Path(checkpoint), default_decoding, threads
        self.model = f"phoenix-mcm-{meta.preset}" if meta else "phoenix-mcm"
        self.checkpoint_id = meta.checkpoint_id if meta else None
        self.embedder = EmbedderPreload()
        self._lock = ModelLock()
        # A server batches concurrent scored requests (both turns); in-process callers score directly.
        self.scorer = ScoringBatcher(self.mllm, batch, self._lock) if batch is not None else None

    def warm_up(self) -> None:
        self.embedder.start()
        image = np.zeros((self.mllm.transform.size,) * 2 + (3,), np.uint8)
        for decoding in ("scored", "greedy"):
            self.correct(image, "warm up", 1, decoding)

    def correct(self, image: np.ndarray, task: str, proposal: int, decoding: str | None = None,
                threshold: float | None = None, previous: Sequence[int] = (), exact: bool = False) -> CorrectionResult:
        """`threshold` None: the checkpoint's (`failure_threshold`). `previous`: the instructions
        that ran before, oldest first; the question keeps as many
        of the last ones as the checkpoint was trained with (`history`), none for most.
        `exact`: P(Yes) on every call, not only where its bound reaches the threshold."""
        decoding = decoding or self.default_decoding
        if decoding == "scored" and self.scorer is not None:  # the batcher takes the lock for its batch
            return correct(self.mllm, image, task, proposal, decoding, snap=self.embedder.snap, threshold=threshold,
                           scorer=self.scorer, previous=previous, exact=exact)
        with self._lock.exclusive():
            return correct(self.mllm, image, task, proposal, decoding, snap=self.embedder.snap, threshold=threshold,
                           previous=previous, exact=exact)

    def chat(self, image: np.ndarray, text: str, max_tokens: int, temperature: float, seed: int | None,
             choices: list[str] | None, history: tuple[tuple[str, str], ...] = ()) -> ChatResult:
        """Either turn, by its question: the second turn's question carries the goal, so earlier
        turns are not part of the prompt (as the paper's protocol asks it), unless the checkpoint
        was trained to answer turn 2 in the conversation: then the exchange before is."""
        first = None
        if turn2_context(self.mllm) and len(history) >= 2 and [r for r, _ in history[-2:]] == ["user", "assistant"]:
            first = (history[-2][1], history[-1][1])
        with self._lock.exclusive():
            return chat_answer(self.mllm, image, text, max_tokens, temperature, seed, choices, first)

    def info(self) -> dict:
        meta = self.mllm.meta
        extra = meta.extra if meta else {}
        return {
            "backend": self.name, "model": self.model, "preset": meta.preset if meta else "unknown",
            "checkpoint": str(self.checkpoint), "checkpoint_id": self.checkpoint_id,
            "trained_steps": meta.trained_steps if meta else None, "default_decoding": self.default_decoding,
            "trained_against_mpm": extra.get("mpm", []), "tasks": extra.get("tasks", []),
            "turn1_answers": len(extra.get("turn1_answers", [])), "image_size": self.mllm.transform.size,
            "camera": self.mllm.camera, "history": history_length(self.mllm),
            "turn2_context": turn2_context(self.mllm), "threads": self.threads,
            "failure_threshold": failure_threshold(self.mllm), "failure_threshold_chosen_on": extra.get("failure_threshold_chosen_on"),
            "embedder_ready": self.embedder.ready,
            "batching": self.scorer.info() if self.scorer is not None else None,
        }

    def close(self) -> None:
        if self.scorer is not None:
            self.scorer.close()


class OpenAIBackend:
    """Any OpenAI-compatible MLLM server asked the two turns: turn 1 as free text (parsed like
    ours), turn 2 with the vocabulary offered as a constrained choice, its reply snapped."""

    name = "openai"

    def __init__(self, base_url: str, model: str, api_key: str | None = None, timeout_s: float = 5.0,
                 choice_field: ChoiceField = "structured_outputs", min_similarity: float = 0.5) -> None:
        self.relay = OpenAIRelay(base_url, model, api_key, timeout_s, choice_field, min_similarity)
        self.model, self.checkpoint_id, self.default_decoding = model, None, "remote"

    def warm_up(self) -> None:
        self.relay.warm_up()

    def correct(self, image: np.ndarray, task: str, proposal: int, decoding: str | None = None,
                threshold: float | None = None, previous: Sequence[int] = (), exact: bool = False) -> CorrectionResult:
        """The paper's two turns; `threshold` and `exact` (scored decoding) and `previous` (a
        history-trained checkpoint's) do not apply to a relay: a stock server is asked the paper's question."""
        question = mcm_question(task, VOCABULARY[proposal])
        first = self.relay.chat(image, question, 96, 0.0, None, None)
        failure, reflection, goal = parse_turn1(first.text)
        if not failure:
            return CorrectionResult(False, None, None, first.text, proposal, None, None, "remote")
        if not goal:
            raise UnusableReply(502, f"upstream {self.relay.client.url} said 'Yes' without a goal after 'I need to': {first.text[:120]!r}")
        second = self.relay.ask_instruction(image, mpm_question(goal), history=(("user", question), ("assistant", first.text)))
        return CorrectionResult(True, reflection, goal, first.text, second.index, second, None, "remote")

    def chat(self, image: np.ndarray, text: str, max_tokens: int, temperature: float, seed: int | None,
             choices: list[str] | None, history: tuple[tuple[str, str], ...] = ()) -> ChatResult:
        return self.relay.chat(image, text, max_tokens, temperature, seed, choices, history)

    def info(self) -> dict:
        return {"backend": self.name, "model": self.model, "preset": "remote", **self.relay.info()}

    def close(self) -> None:
        self.relay.close()
