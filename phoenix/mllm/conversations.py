"""LLaVA's conversation JSON: a list of `{"id", "image", "conversations": [human, gpt]}`.

The human turn is `<image>\n{question}`; the gpt turn is the answer. Extra keys (our motion
index, task, demo) ride along; LLaVA's own loader ignores them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from phoenix.json_files import read_json
from phoenix.mllm.prompting import IMAGE_PLACEHOLDER


class ConversationError(ValueError):
    """A conversation file that cannot be used; the message names the file and entry."""


@dataclass(frozen=True)
class Conversation:
    id: str
    image: str  # path relative to the dataset directory
    human: str  # "<image>\n{question}"
    answer: str
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "id": self.id,
            "image": self.image,
            "conversations": [{"from": "human", "value": self.human}, {"from": "gpt", "value": self.answer}],
            **self.extra,
        }


def write_conversations(path: Path, items: list[Conversation]) -> None:
    Path(path).write_text(json.dumps([c.to_json() for c in items], indent=1))


def read_conversations(path: Path) -> list[Conversation]:
    raw = read_json(path, ConversationError, f"{path}: no such file")
    if not isinstance(raw, list):
        raise ConversationError(f"{path}: expected a JSON list of conversations")
    items = []
    for i, entry in enumerate(raw):
        try:
            turns = entry["conversations"]
            human = next(t["value"] for t in turns if t["from"] == "human")
            answer = next(t["value"] for t in turns if t["from"] == "gpt")
            image = entry["image"]
            ident = str(entry["id"])
        except (KeyError, TypeError, StopIteration):
            raise ConversationError(f"{path}: entry {i} lacks id, image or a human/gpt turn") from None
        if IMAGE_PLACEHOLDER not in human:
            raise ConversationError(f"{path}: entry {i} ({ident}): the human turn has no {IMAGE_PLACEHOLDER}")
        extra = {k: v for k, v in entry.items() if k not in ("id", "image", "conversations")}
        items.append(Conversation(ident, image, human, answer, extra))
    return items
