"""The chat format and token layout shared by training, greedy decoding and scoring.

LLaVA-1.5's single-turn format: `USER: <image>\n{question} ASSISTANT: {answer}</s>`. The
`<image>` token is expanded at the id level into one placeholder per vision feature, so the
count always matches the vision tower (no processor needed). Answer ids are taken as the
suffix of the tokenised `prompt + " " + answer`, so training and scoring split text the same
way whatever the tokenizer does at the boundary (answers that cannot merge into the prompt
are tokenised once alone, which gives the same ids: `PromptCodec.answers_ids`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

IMAGE_PLACEHOLDER = "<image>"
DEFAULT_PROMPT_FORMAT = "USER: {prompt} ASSISTANT:"


def user_prompt(question: str) -> str:
    """The human turn of a LLaVA conversation: the image first, then the question."""
    question = question.replace(IMAGE_PLACEHOLDER, "").strip()
    return f"{IMAGE_PLACEHOLDER}\n{question}"


def continued_turn(first_human: str, first_answer: str, question: str, prompt_format: str = DEFAULT_PROMPT_FORMAT) -> str:
    """The human turn of a conversation's second question: the first exchange, then `question`,
    so that `prompt_format` around it reads `USER: <image>\n{q1} ASSISTANT: {a1} USER: {q2} ASSISTANT:`
    (LLaVA's multi-turn layout; one image, in the first turn)."""
    opening, closing = prompt_format.split("{prompt}")
    return f"{first_human}{closing} {first_answer.strip()} {opening}{question.replace(IMAGE_PLACEHOLDER, '').strip()}"


@dataclass(frozen=True)
class PromptCodec:
    tokenizer: object  # a transformers tokenizer
    image_token_id: int
    image_tokens: int  # placeholders per image
    prompt_format: str = DEFAULT_PROMPT_FORMAT

    def prompt_text(self, human_turn: str) -> str:
        return self.prompt_format.format(prompt=human_turn)

    def _ids(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    def prompt_ids(self, human_turn: str) -> list[int]:
        """BOS + prompt with the single `<image>` expanded to `image_tokens` placeholders."""
        ids = self._ids(self.prompt_text(human_turn))
        if ids.count(self.image_token_id) != 1:
            raise ValueError(f"the prompt must hold exactly one {IMAGE_PLACEHOLDER}, found {ids.count(self.image_token_id)}")
        at = ids.index(self.image_token_id)
        ids = ids[:at] + [self.image_token_id] * self.image_tokens + ids[at + 1 :]
        bos = self.tokenizer.bos_token_id
        return ([bos] if bos is not None else []) + ids

    def answer_ids(self, human_turn: str, answer: str) -> list[int]:
        """Token ids of the answer as it follows the prompt, ending with EOS."""
        return self.answers_ids(human_turn, [answer])[0]

    def answers_ids(self, human_turn: str, answers: list[str] | tuple[str, ...]) -> list[list[int]]:
        """`answer_ids` of several answers to one prompt. A scored choice asks this whenever the
        question changes (every tick, for an MCM shown the instructions that ran), so where the
        tokenizer's pre-tokens cannot cross the prompt's end the answers' ids are those of the
        answers alone, tokenised once (`_alone`); else the answers are tokenised after the prompt."""
        prompt_text = self.prompt_text(human_turn)
        answers = tuple(answers)
        alone = _alone(self, answers) if self._splits_at_end(prompt_text, answers) else None
        return [list(ids) for ids in alone] if alone is not None else self._answers_after(prompt_text, answers)

    def _answers_after(self, prompt_text: str, answers: tuple[str, ...]) -> list[list[int]]:
        """The answers' ids as the suffix of `prompt + " " + answer`, tokenised in one batched call."""
        prompt = self._ids(prompt_text)
        fulls = self.tokenizer([f"{prompt_text} {a}" for a in answers], add_special_tokens=False)["input_ids"]
        out = []
        for answer, full in zip(answers, fulls):
            ids = list(full[len(prompt):]) if list(full[: len(prompt)]) == prompt else self._ids(" " + answer)
            out.append(ids + [self.tokenizer.eos_token_id])
        return out

    def _splits_at_end(self, prompt_text: str, answers: tuple[str, ...]) -> bool:
        """Whether BPE merges cannot join the prompt's last character to an answer's first: the
        tokenizer has no normalizer (offsets are the text's own) and its pre-tokenizer puts no
        piece across the prompt's end, checked once per distinct first character of the answers
        (a pre-tokenizer's regex may look one character ahead)."""
        backend = getattr(self.tokenizer, "backend_tokenizer", None)
        if backend is None or backend.normalizer is not None or backend.pre_tokenizer is None:
            return False
        end = len(prompt_text)
        if not answers or prompt_text[-1:].isspace() or any(not a or a[0].isspace() for a in answers):
            return False
        for first in sorted({a[0] for a in answers}):
            pieces = backend.pre_tokenizer.pre_tokenize_str(f"{prompt_text} {first}")
            if any(start < end < stop for _, (start, stop) in pieces):
                return False
        return True

    def decode(self, ids: list[int]) -> str:
        return self.tokenizer.decode(ids, skip_special_tokens=True).strip()


@lru_cache(maxsize=256)
def _alone(codec: PromptCodec, answers: tuple[str, ...]) -> tuple[tuple[int, ...], ...] | None:
    """Each answer's ids with its leading space (EOS last), as it follows a prompt it cannot
    merge into; checked once per answer set against the slow path after a probe prompt of the
    same format, and None (the slow path for good) if they differ."""
    ids = codec.tokenizer([" " + a for a in answers], add_special_tokens=False)["input_ids"]
    alone = tuple((*row, codec.tokenizer.eos_token_id) for row in ids)
    probe = codec.prompt_text(f"{IMAGE_PLACEHOLDER}\nIs this the probe?")
    checked = codec._splits_at_end(probe, answers) and [list(a) for a in alone] == codec._answers_after(probe, answers)
    return alone if checked else None
