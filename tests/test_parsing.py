import pytest

from phoenix.parsing import parse_instruction
from phoenix.vocabulary import SLIGHT_ADJUSTMENT_INDEX, VOCABULARY, index_of


def test_every_vocabulary_sentence_parses_to_itself():
    for i, text in enumerate(VOCABULARY):
        assert parse_instruction(text).index == i


@pytest.mark.parametrize(
    "text, expected",
    [
        ("move the arm left and forward, gripper open", "I need to move arm forward and left with gripper open."),
        ("Move arm UP with the gripper closed", "I need to move arm upward with gripper closed."),
        ("go backwards and down, keep the gripper shut", "I need to move arm backward and downward with gripper closed."),
        ("I need to move arm right with gripper open", "I need to move arm right with gripper open."),
    ],
)
def test_free_text_maps_to_its_entry(text, expected):
    result = parse_instruction(text)
    assert result.ok, result.reason
    assert result.index == index_of(expected)


def test_slight_adjustment_phrasings():
    assert parse_instruction("make a slight adjustment to the gripper position").index == SLIGHT_ADJUSTMENT_INDEX


@pytest.mark.parametrize(
    "text, reason",
    [
        ("", "empty"),
        ("   ", "empty"),
        ("grasp the red cube", "no direction"),
        ("move left with gripper", "no gripper state"),
        ("move left and right with gripper open", "opposite directions"),
        ("move left, up and forward with gripper open", "more than two"),
        ("move left with gripper open and closed", "both open and closed"),
    ],
)
def test_unparseable_text_says_why(text, reason):
    result = parse_instruction(text)
    assert not result.ok
    assert reason in result.reason
