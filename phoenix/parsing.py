"""Map free text to a vocabulary entry by its words, or say why it cannot.

"move the arm left and forward, gripper open" -> the index of
"I need to move arm forward and left with gripper open.". Later layers (embedding similarity)
handle text this parser refuses.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from phoenix.vocabulary import (
    DIRECTION_AXES,
    SLIGHT_ADJUSTMENT_INDEX,
    VOCABULARY,
    index_of,
    instruction_index,
)

_DIRECTION_WORDS: dict[str, str] = {
    "backward": "backward", "backwards": "backward", "back": "backward",
    "downward": "downward", "downwards": "downward", "down": "downward",
    "forward": "forward", "forwards": "forward",
    "left": "left", "leftward": "left", "leftwards": "left",
    "right": "right", "rightward": "right", "rightwards": "right",
    "upward": "upward", "upwards": "upward", "up": "upward",
}
_OPEN_WORDS = {"open", "opened", "opening", "release", "released"}
_CLOSED_WORDS = {"closed", "close", "closing", "shut", "grasp", "grasping", "gripping"}
_SLIGHT = re.compile(r"\b(slight|slightly|small|fine|minor)\b.*\badjust", re.IGNORECASE)


@dataclass(frozen=True)
class ParseResult:
    index: int | None
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.index is not None


def parse_instruction(text: str) -> ParseResult:
    """Parse text to a vocabulary index; `reason` explains a failure."""
    stripped = text.strip()
    if not stripped:
        return ParseResult(None, "empty instruction")
    if stripped in VOCABULARY:
        return ParseResult(index_of(stripped))
    if _SLIGHT.search(stripped):
        return ParseResult(SLIGHT_ADJUSTMENT_INDEX)

    words = re.findall(r"[a-z]+", stripped.lower())
    directions: list[str] = []
    for word in words:
        canonical = _DIRECTION_WORDS.get(word)
        if canonical and canonical not in directions:
            directions.append(canonical)
    if not directions:
        return ParseResult(None, "no direction word (forward/backward/left/right/upward/downward)")
    if len(directions) > 2:
        return ParseResult(None, f"more than two directions: {directions}")
    axes = [DIRECTION_AXES[d][0] for d in directions]
    if len(set(axes)) != len(axes):
        return ParseResult(None, f"opposite directions on one axis: {directions}")

    # Look at the words after "gripper" first, so "open the gripper... close" stays sensible.
    gripper_words = set(words[words.index("gripper"):]) if "gripper" in words else set(words)
    says_open = bool(gripper_words & _OPEN_WORDS)
    says_closed = bool(gripper_words & _CLOSED_WORDS)
    if says_open == says_closed:
        why = "both open and closed" if says_open else "no gripper state (open/closed)"
        return ParseResult(None, why)
    return ParseResult(instruction_index(tuple(directions), "open" if says_open else "closed"))
