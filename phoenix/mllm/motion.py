"""Motion instructions out of an MLLM checkpoint: the MPM question and one prediction.

Here (not in services/mpm) because more than the MPM server needs it: the MCM asks the same
question about its correction goal, and a closed-loop evaluation may run an MPM checkpoint
in-process; services must not import each other.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from phoenix.mllm.prompting import user_prompt
from phoenix.schemas.common import MatchedInstruction
from phoenix.vocabulary import VOCABULARY

MPM_QUESTION = "Suppose you are the robot to {task}, what would you do next?"


def mpm_question(task: str) -> str:
    task = " ".join(task.split()).rstrip(".")
    if not task:
        raise ValueError("task is empty")
    return MPM_QUESTION.format(task=task)


def mpm_human_turn(task: str) -> str:
    """`<image>\\nSuppose you are the robot to {task}, what would you do next?`"""
    return user_prompt(mpm_question(task))


def task_from_question(question: str) -> str:
    """The task text back out of an MPM question (the human turn's image line removed)."""
    question = question.split("\n", 1)[-1] if question.startswith("<image>") else question
    head, tail = MPM_QUESTION.split("{task}")
    if question.startswith(head) and question.endswith(tail) and len(question) > len(head) + len(tail):
        return question[len(head) : len(question) - len(tail)]
    raise ValueError(f"not an MPM question: {question!r}")


@dataclass(frozen=True)
class MotionResult:
    index: int
    instruction: str
    score: float | None
    raw_text: str
    in_vocabulary: bool
    snap: str  # none | exact | parsed | embedding
    similarity: float | None
    decoding: str  # scored | greedy | remote-constrained | remote-free
    upstream_ms: float | None = None

    def matched(self) -> MatchedInstruction:
        """The wire form: which entry, and how the raw text reached it (`scored` when the model
        chose among the entries directly)."""
        match = "scored" if self.snap == "none" else self.snap
        return MatchedInstruction(index=self.index, text=self.instruction, match=match, similarity=self.similarity)


def predict_motion(
    mllm,
    image: np.ndarray,
    task: str,
    decoding: str = "scored",
    max_new_tokens: int = 32,
    snap: Callable | None = None,
    scorer: Callable | None = None,
    human_turn: str | None = None,
) -> MotionResult:
    """scored: the 37 instructions scored in one batched pass, the best taken (probability
    renormalised over the vocabulary); greedy: generated text snapped to the vocabulary (its
    score is the model's probability of that text). An empty generation falls back to scored.
    `scorer` replaces `score_candidates` (a server's `ScoringBatcher`). `human_turn`: the question
    asked, when not the MPM's own about `task` (an MCM's turn 2 with a history)."""
    from phoenix.mllm.decoding import generate, score_candidates

    turn = human_turn or mpm_human_turn(task)
    if decoding == "scored":
        scores = (scorer or score_candidates)(mllm, image, turn, VOCABULARY)
        best = scores.best
        return MotionResult(best, VOCABULARY[best], scores.best_probability, VOCABULARY[best], True, "none", None, "scored")
    if decoding != "greedy":
        raise ValueError(f"decoding must be scored or greedy, got {decoding!r}")
    out = generate(mllm, image, turn, max_new_tokens=max_new_tokens)
    if not out.text:
        return predict_motion(mllm, image, task, "scored", human_turn=human_turn)
    if snap is None:
        from phoenix.instruction_snap import snap_instruction as snap
    result = snap(out.text)
    return MotionResult(
        result.index, result.instruction, float(np.exp(out.logprob)), out.text, result.in_vocabulary, result.method,
        result.similarity if result.method == "embedding" else None, "greedy",
    )
