"""One chat-completion answer from a local MLLM checkpoint: a scored choice when the client
offers choices (vLLM's constrained-choice fields), else greedy or sampled generation."""

from __future__ import annotations

import numpy as np

from phoenix.openai_routes import ChatResult


def chat_answer(mllm, image: np.ndarray, text: str, max_tokens: int, temperature: float, seed: int | None,
                choices: list[str] | None, first: tuple[str, str] | None = None) -> ChatResult:
    """`first`: the question and answer of the exchange before, for a checkpoint that answers in
    the conversation (phoenix.mllm.prompting.continued_turn); None: the question alone."""
    from phoenix.mllm.decoding import generate, score_candidates
    from phoenix.mllm.prompting import continued_turn, user_prompt

    turn = continued_turn(user_prompt(first[0]), first[1], text) if first is not None else user_prompt(text)
    if choices:
        scores = score_candidates(mllm, image, turn, choices)
        answer = mllm.codec.answer_ids(turn, choices[scores.best])
        return ChatResult(choices[scores.best], "stop", scores.prompt_tokens, len(answer))
    out = generate(mllm, image, turn, max_new_tokens=max_tokens, temperature=temperature, seed=seed)
    return ChatResult(out.text, "stop" if out.finished else "length", out.prompt_tokens, len(out.token_ids) + int(out.finished))
