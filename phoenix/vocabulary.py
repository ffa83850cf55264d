"""The 37 motion instructions, their fixed index order and a stable hash.

Index order (documented, never reorder: checkpoints and datasets store indices):
  0          the slight-adjustment instruction
  1  .. 18   gripper open:   6 single directions, then 12 direction pairs
  19 .. 36   gripper closed: the same 18 in the same order
Single directions are in alphabetical order; pairs are the alphabetically ordered pairs of
directions on different axes, each pair's words in alphabetical order.
"""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from itertools import combinations

# Axis and sign of each direction word in the robot base frame (x forward, y right, z up).
DIRECTION_AXES: dict[str, tuple[int, int]] = {
    "backward": (0, -1),
    "downward": (2, -1),
    "forward": (0, +1),
    "left": (1, -1),
    "right": (1, +1),
    "upward": (2, +1),
}
DIRECTIONS: tuple[str, ...] = tuple(sorted(DIRECTION_AXES))
GRIPPER_STATES: tuple[str, ...] = ("open", "closed")
SLIGHT_ADJUSTMENT = "I need to make slight adjustments to the position of the end effector."
SLIGHT_ADJUSTMENT_INDEX = 0


def _direction_pairs() -> list[tuple[str, str]]:
    return [
        (a, b)
        for a, b in combinations(DIRECTIONS, 2)
        if DIRECTION_AXES[a][0] != DIRECTION_AXES[b][0]
    ]


DIRECTION_PAIRS: tuple[tuple[str, str], ...] = tuple(_direction_pairs())


def format_instruction(directions: tuple[str, ...], gripper: str) -> str:
    """The vocabulary sentence for one or two directions and a gripper state."""
    if gripper not in GRIPPER_STATES:
        raise ValueError(f"gripper must be one of {GRIPPER_STATES}, got {gripper!r}")
    words = sorted(directions)
    if len(words) == 1:
        return f"I need to move arm {words[0]} with gripper {gripper}."
    if len(words) == 2:
        return f"I need to move arm {words[0]} and {words[1]} with gripper {gripper}."
    raise ValueError(f"an instruction has one or two directions, got {directions!r}")


def _build() -> tuple[str, ...]:
    entries = [SLIGHT_ADJUSTMENT]
    for gripper in GRIPPER_STATES:
        entries += [format_instruction((d,), gripper) for d in DIRECTIONS]
        entries += [format_instruction(pair, gripper) for pair in DIRECTION_PAIRS]
    return tuple(entries)


VOCABULARY: tuple[str, ...] = _build()
VOCABULARY_SIZE = len(VOCABULARY)
assert VOCABULARY_SIZE == 37, VOCABULARY_SIZE

_INDEX = {text: i for i, text in enumerate(VOCABULARY)}


@lru_cache(maxsize=1)
def vocabulary_hash() -> str:
    """A short, stable hash of the ordered vocabulary; every service reports it in /v1/info."""
    blob = json.dumps(list(VOCABULARY), separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def index_of(text: str) -> int:
    """Index of an exact vocabulary sentence; KeyError names the text otherwise."""
    try:
        return _INDEX[text]
    except KeyError:
        raise KeyError(f"not a vocabulary instruction: {text!r}") from None


def instruction_index(directions: tuple[str, ...], gripper: str) -> int:
    """Index for a direction set (empty = slight adjustment) and gripper state."""
    if not directions:
        return SLIGHT_ADJUSTMENT_INDEX
    return _INDEX[format_instruction(tuple(directions), gripper)]


def decompose(index: int) -> tuple[tuple[str, ...], str | None]:
    """(directions, gripper) of an index; the slight adjustment has no directions and no gripper."""
    if not 0 <= index < VOCABULARY_SIZE:
        raise IndexError(f"motion index {index} outside 0..{VOCABULARY_SIZE - 1}")
    if index == SLIGHT_ADJUSTMENT_INDEX:
        return (), None
    per_gripper = len(DIRECTIONS) + len(DIRECTION_PAIRS)
    gripper = GRIPPER_STATES[(index - 1) // per_gripper]
    k = (index - 1) % per_gripper
    directions = (DIRECTIONS[k],) if k < len(DIRECTIONS) else DIRECTION_PAIRS[k - len(DIRECTIONS)]
    return tuple(directions), gripper


def direction_vector(index: int) -> tuple[float, float, float]:
    """Unit-free xyz sign vector of an instruction (zeros for the slight adjustment)."""
    vec = [0.0, 0.0, 0.0]
    for word in decompose(index)[0]:
        axis, sign = DIRECTION_AXES[word]
        vec[axis] = float(sign)
    return tuple(vec)  # type: ignore[return-value]
