"""The terminal corrector: a person's answers become a full correction (verdict, failure type,
reflection, goal, instruction), with defaults for empty answers and re-asking on bad input."""

from __future__ import annotations

import numpy as np

from orchestrator.human import TerminalCorrector
from orchestrator.rollout import Frame
from phoenix.vocabulary import VOCABULARY


def scripted(answers: list[str]):
    queue = list(answers)
    asked: list[str] = []

    def ask(prompt: str) -> str:
        asked.append(prompt)
        return queue.pop(0)

    return ask, asked


def frame() -> Frame:
    return Frame(images={"agentview": np.zeros((8, 8, 3), np.uint8)}, proprio=np.zeros(9, np.float32), step=12)


def test_a_no_keeps_the_proposal_and_saves_the_frame(tmp_path):
    ask, _ = scripted([""])
    said: list[str] = []
    corrector = TerminalCorrector(tmp_path, ask=ask, say=said.append)
    result = corrector.check(None, frame(), 5)
    assert not result.failure and result.instruction == 5
    assert (tmp_path / "tick_00000_step_0012.png").is_file() and VOCABULARY[5] in said[1]


def test_a_yes_asks_for_the_whole_correction_and_re_asks_bad_answers(tmp_path):
    ask, asked = scripted(["y", "sideways", "not_above_object", "", "", "99", "move arm left with the gripper open"])
    corrector = TerminalCorrector(tmp_path, ask=ask, say=lambda _: None, goal_hint=lambda env: "grasp the red cube")
    result = corrector.check(None, frame(), 5)
    assert result.failure and result.failure_type == "not_above_object"
    assert result.goal == "grasp the red cube" and result.reflection == "The gripper is not above the red cube."
    assert result.instruction == VOCABULARY.index("I need to move arm left with gripper open.")
    assert sum("failure type" in p for p in asked) == 2 and sum("instruction" in p for p in asked) == 2
