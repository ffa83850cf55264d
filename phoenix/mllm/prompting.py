"""The chat format and token layout shared by training, greedy decoding and scoring.

LLaVA-1.5's single-turn format: `USER: <image>\n{question} ASSISTANT: {answer}</s>`. The
`<image>` token is expanded at the id level into one placeholder per vision feature, so the
count always matches the vision tower (no processor needed). Answer ids are taken as the
suffix of the tokenised `prompt + " " + answer`, so training and scoring split text the same
way whatever the tokenizer does at the boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

IMAGE_PLACEHOLDER = "<image>"
DEFAULT_PROMPT_FORMAT = "USER: {prompt} ASSISTANT:"


def user_prompt(question: str) -> str:
    """The human turn of a LLaVA conversation: the image first, then the question."""
    question = question.replace(IMAGE_PLACEHOLDER, "").strip()
    return f"{IMAGE_PLACEHOLDER}\n{question}"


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
        """`answer_ids` of several answers to one prompt, tokenised in one batched call (a scored
        choice tokenises its candidates whenever the question changes: every tick, with a history)."""
        prompt_text = self.prompt_text(human_turn)
        prompt = self._ids(prompt_text)
        fulls = self.tokenizer([f"{prompt_text} {a}" for a in answers], add_special_tokens=False)["input_ids"]
        out = []
        for answer, full in zip(answers, fulls):
            ids = list(full[len(prompt):]) if list(full[: len(prompt)]) == prompt else self._ids(" " + answer)
            out.append(ids + [self.tokenizer.eos_token_id])
        return out

    def decode(self, ids: list[int]) -> str:
        return self.tokenizer.decode(ids, skip_special_tokens=True).strip()
