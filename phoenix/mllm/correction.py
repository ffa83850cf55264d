"""Motion correction out of an MLLM checkpoint (the MCM): the two-turn chain of thought.

Turn 1 asks `To {task}, {proposal} Is there anything wrong?` and is answered "No." or
"Yes. {reflection} I need to {goal}."; turn 2, on a failure only, asks the MPM question about
the goal (`Suppose you are the robot to {goal}, what would you do next?`) and is answered with a
vocabulary instruction. Turn 2 needs no history: the goal is in its question, as in the paper's
released protocol. An MCM trained with `--turn2-context` is asked turn 2 in the conversation
instead, after the first exchange, as a LLaVA conversation is trained: it sees the proposal and
the reflection it gave ("moving the wrong way") when it chooses the correction.

Decoding (`scored`, the default): turn 1 is a choice among "No." and the "Yes." answers seen
in training (the checkpoint's `extra["turn1_answers"]`). Failure is decided by sequence
probability: P("No.") against the total probability of the "Yes." answers (log-sum-exp), so
answer length does not bias the verdict; among the "Yes." answers the one with the best mean
log-probability per answer token is taken (length-normalised: answers differ by several
tokens). Turn 2 scores the 37 instructions, as the MPM does. Unless asked for the exact
probability, turn 1 first scores only "No." and the tokens every "Yes." answer opens with: their
probability bounds P(Yes) from above, and when that bound is under the threshold (most ticks)
the verdict is "No." without scoring the answers; the verdicts are the exact ones either way.
`greedy`: free generation of both
turns; turn 1 counts as a failure when it starts with "Yes", the goal is the text after its last
"I need to", turn 2 is snapped to the vocabulary.

Here (not in services/mcm) because the closed-loop evaluation runs an MCM checkpoint in
process too, and services must not import each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from phoenix.mllm.motion import MotionResult, mpm_question, predict_motion
from phoenix.mllm.prompting import continued_turn, user_prompt
from phoenix.vocabulary import VOCABULARY

NO = "No."
MCM_QUESTION = "To {task}, {proposal} Is there anything wrong?"
HISTORY_PREFIX = "Earlier: {previous} Now: "
GOAL_MARKER = "I need to "


def mcm_question(task: str, proposal: str, previous: Sequence[str] = ()) -> str:
    """Turn 1's question. `previous`: the instructions that ran at the last ticks, oldest first,
    for an MCM trained with a history (`corrections export --history K`): how long the arm has
    held still or moved is what tells a step that should be slight from one that should be a move."""
    task = " ".join(task.split()).rstrip(".")
    if not task:
        raise ValueError("task is empty")
    return _after_history(MCM_QUESTION.format(task=task, proposal=proposal), previous)


def turn2_human_turn(goal: str, previous: Sequence[str] = (), first: tuple[str, str] | None = None) -> str:
    """Turn 2's human turn: the MPM question about the goal (the paper's), after the instructions
    that ran for an MCM trained with them in turn 2 too (`train mcm --turn2-history`). `first`:
    turn 1's human turn and answer, for an MCM trained to answer turn 2 in the conversation
    (`train mcm --turn2-context`): it then sees the proposal and its own reflection."""
    question = _after_history(mpm_question(goal), previous)
    return continued_turn(*first, question) if first is not None else user_prompt(question)


def _after_history(question: str, previous: Sequence[str]) -> str:
    return HISTORY_PREFIX.format(previous=" ".join(previous)) + question if previous else question


def _extra(mllm) -> dict:
    """A checkpoint's `extra` metadata ({} for a model without metadata)."""
    return mllm.meta.extra if getattr(mllm, "meta", None) else {}


def turn2_history(mllm) -> bool:
    """Whether an MCM checkpoint's turn 2 carries the history its turn 1 does."""
    return bool(_extra(mllm).get("turn2_history", False))


def turn2_context(mllm) -> bool:
    """Whether an MCM checkpoint answers turn 2 after the first exchange (`train mcm --turn2-context`)."""
    return bool(_extra(mllm).get("turn2_context", False))


def history_length(mllm) -> int:
    """How many earlier instructions an MCM checkpoint's question carries (0: none, the paper's)."""
    return int(_extra(mllm).get("history", 0))


DEFAULT_FAILURE_THRESHOLD = 0.5  # the more probable of "No." and the "Yes." answers


def failure_threshold(mllm) -> float:
    """The P(Yes) at which an MCM checkpoint flags a failure: the one `phoenix eval mcm --calibrate`
    chose on a held-out split (`extra["failure_threshold"]`), else 0.5. Failures are rare under a
    frozen rule (6% of ticks), so P(Yes) seldom reaches 0.5 even where the model ranks them well."""
    return float(_extra(mllm).get("failure_threshold", DEFAULT_FAILURE_THRESHOLD))


def turn1_answer(failure: bool, reflection: str | None = None, goal: str | None = None) -> str:
    if not failure:
        return NO
    goal_text = " ".join((goal or "").split()).rstrip(".")
    return f"Yes. {(reflection or '').strip()} {GOAL_MARKER}{goal_text}."


def parse_turn1(text: str) -> tuple[bool, str | None, str | None]:
    """(failure, reflection, goal) from a turn-1 answer; the goal after the last "I need to"."""
    text = text.strip()
    if not text.lower().startswith("yes"):
        return False, None, None
    body = text[3:].lstrip(" .,:")
    head, marker, goal = body.rpartition(GOAL_MARKER)
    if not marker:
        return True, body or None, None
    return True, head.strip() or None, goal.strip().rstrip(".") or None


@dataclass(frozen=True)
class CorrectionResult:
    failure: bool
    reflection: str | None
    goal: str | None
    turn1_text: str
    instruction: int  # the decided instruction: the correction on a failure, else the proposal
    turn2: MotionResult | None  # the second turn (failures only)
    failure_probability: float | None  # scored: the model's P(some "Yes." answer), renormalised with "No."
    decoding: str
    failure_threshold: float | None = None  # scored: the P(Yes) the verdict was taken at
    # scored: the upper bound on P(Yes) from the "Yes." answers' shared opening; when it was under
    # the threshold the answers were not scored and `failure_probability` is None
    failure_bound: float | None = None


def _logsumexp(values: np.ndarray) -> float:
    top = float(np.max(values))
    return top + float(np.log(np.exp(values - top).sum()))


def correct(mllm, image: np.ndarray, task: str, proposal: int, decoding: str = "scored",
            max_new_tokens: int = 48, snap=None, threshold: float | None = None, scorer=None,
            previous: Sequence[int] = (), exact: bool = False) -> CorrectionResult:
    """The MCM's verdict on `proposal` for `image` and the task, and its corrected instruction.
    Scored decoding flags a failure when P(some "Yes." answer) >= `threshold` (None: the
    checkpoint's, `failure_threshold`; lower trades false alarms for recall). `scorer`
    replaces `score_candidates` in both turns (a server's `ScoringBatcher`). `previous`: the
    instructions that ran before, oldest first; the question keeps the checkpoint's own history
    length of them (the last ones), none for a checkpoint trained without. `exact`: score the
    "Yes." answers on every call, for P(Yes) itself (evaluation, calibration), not only the verdict."""
    from phoenix.mllm.decoding import generate, score_candidates

    keep = history_length(mllm)
    shown = [VOCABULARY[i] for i in list(previous)[-keep:]] if keep else []
    turn = user_prompt(mcm_question(task, VOCABULARY[proposal], shown))
    failure_probability = applied = bound = None
    if decoding == "scored":
        yes = [a for a in _extra(mllm).get("turn1_answers", []) if a != NO]
        if not yes:
            raise ValueError("this checkpoint has no turn-1 answers to score (extra.turn1_answers); use greedy decoding")
        applied = failure_threshold(mllm) if threshold is None else threshold
        scores = (scorer or score_candidates)(mllm, image, turn, [NO, *yes], skip_below=None if exact else applied)
        bound = scores.rest_bound
        failure = False
        if not scores.skipped:
            p_no, p_yes = float(scores.logprobs[0]), _logsumexp(scores.logprobs[1:])
            failure_probability = float(1.0 / (1.0 + np.exp(p_no - p_yes)))
            failure = failure_probability >= applied
        text = NO
        if failure:
            lengths = scores.token_counts[1:].astype(np.float64)
            text = yes[int(np.argmax(scores.logprobs[1:] / lengths))]
    elif decoding == "greedy":
        text = generate(mllm, image, turn, max_new_tokens=max_new_tokens).text
    else:
        raise ValueError(f"decoding must be scored or greedy, got {decoding!r}")
    failure, reflection, goal = parse_turn1(text)
    if not failure:
        return CorrectionResult(False, None, None, text, proposal, None, failure_probability, decoding, applied, bound)
    turn2 = turn2_human_turn(goal or task, shown if turn2_history(mllm) else (),
                             (turn, text) if turn2_context(mllm) else None)
    second = predict_motion(mllm, image, goal or task, decoding, max_new_tokens, snap=snap, scorer=scorer,
                            human_turn=turn2)
    return CorrectionResult(True, reflection, goal, text, second.index, second, failure_probability, decoding, applied,
                            bound)
