"""The failure-type taxonomy of motion correction and its reflection sentences.

Shared by whoever writes reflections (the scripted corrector in the simulator, a person at the
console) and whoever reads them (the MCM server reports the failure type its reflection names).
Each type has one template naming the objects of the expert's subgoal, so a sentence reads
back to exactly one type (`read_failure_type`).
"""

from __future__ import annotations

import re

from phoenix.vocabulary import DIRECTION_AXES, SLIGHT_ADJUSTMENT_INDEX, decompose

# How a proposal can differ from the oracle's instruction, in priority order (`disagreement`;
# the scripted corrector's failure rule, services/simulator/correction.py, says which count).
DISAGREEMENTS = ("slight_vs_move", "gripper", "opposite", "missing_axis", "extra_axis")


def _axes(index: int) -> dict[int, int]:
    """axis -> sign of an instruction's directions."""
    return dict(DIRECTION_AXES[d] for d in decompose(index)[0])


def disagreement(proposal: int, oracle: int) -> str | None:
    """The first kind (in `DISAGREEMENTS` order) by which an instruction differs from the
    oracle's; None when they are the same. Mechanical and task-free."""
    if proposal == oracle:
        return None
    if SLIGHT_ADJUSTMENT_INDEX in (proposal, oracle):
        return "slight_vs_move"
    if decompose(proposal)[1] != decompose(oracle)[1]:
        return "gripper"
    mine, wanted = _axes(proposal), _axes(oracle)
    if any(axis in mine and mine[axis] != sign for axis, sign in wanted.items()):
        return "opposite"
    if set(wanted) - set(mine):
        return "missing_axis"
    return "extra_axis"

# failure type -> reflection template ({object}, {target}, {subgoal} from the expert's subgoal)
REFLECTIONS: dict[str, str] = {
    "not_above_object": "The gripper is not above {object}.",
    "descending_before_aligned": "The gripper is descending before it is aligned with {object}.",
    "not_descending": "The gripper is above {object} but is not going down to it.",
    "closing_too_early": "The gripper is closing before it reaches {object}.",
    "not_closing": "The gripper is around {object} but is not closing.",
    "grasp_missed": "The grasp missed {object}.",
    "released_too_early": "The gripper is opening before {object} is in place.",
    "carrying_wrong_way": "{Object} is being moved away from {target}.",
    "not_releasing": "{Object} is in place but the gripper is not opening.",
    "idle": "The gripper is only adjusting its position when it needs to {subgoal}.",
    "overshooting": "The gripper is moving on when only a slight adjustment is needed to {subgoal}.",
    "wrong_direction": "The gripper is moving the wrong way to {subgoal}.",
}
FAILURE_TYPES = tuple(REFLECTIONS)

_VERBS = ("grasp", "lift", "move", "insert", "release", "place", "put", "fit", "thread", "close", "open", "align",
          "lower", "carry", "stack", "pick up", "push", "pull", "back off from", "retreat from")
_RELATIONS = (" on top of ", " onto ", " on ", " into ", " in ", " above ", " over ", " through ", " to ", " from ",
              " behind ", " under ")


def subgoal_objects(subgoal: str) -> tuple[str, str]:
    """(object, target) named in a subgoal: 'place the red cube on the green cube' ->
    ('the red cube', 'the green cube'). Missing parts fall back to generic words."""
    text = subgoal.strip().rstrip(".")
    lowered = text.lower()
    for verb in sorted(_VERBS, key=len, reverse=True):
        if lowered.startswith(verb + " "):
            text = text[len(verb) + 1:]
            break
    text = re.sub(r"^(away )", "", text)
    for relation in _RELATIONS:
        if relation in f" {text} ":
            head, _, tail = f" {text} ".partition(relation)
            head, tail = head.strip(), tail.strip()
            if not head:  # "move away from the pod": the pod is what the subgoal is about
                return (tail or "the object"), "its target"
            return head, (tail or "its target")
    return (text or "the object"), "its target"


def reflection(failure: str, subgoal: str) -> str:
    obj, target = subgoal_objects(subgoal)
    return REFLECTIONS[failure].format(object=obj, Object=obj[:1].upper() + obj[1:], target=target,
                                       subgoal=subgoal.strip().rstrip("."))


def _pattern(template: str) -> re.Pattern:
    escaped = re.escape(template)
    for name in ("object", "Object", "target", "subgoal"):
        escaped = escaped.replace(re.escape("{" + name + "}"), ".+?")
    return re.compile(f"^{escaped}$")


_PATTERNS = {name: _pattern(t) for name, t in REFLECTIONS.items()}


def read_failure_type(sentence: str) -> str | None:
    """The failure type a reflection sentence was written from (None: not one of ours)."""
    sentence = sentence.strip()
    for name, pattern in _PATTERNS.items():
        if pattern.match(sentence):
            return name
    return None



