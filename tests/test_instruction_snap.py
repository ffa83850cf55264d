from phoenix.instruction_snap import snap_instruction
from phoenix.vocabulary import VOCABULARY, index_of

import pytest


def test_exact_and_parsed_text_skip_the_embedding():
    exact = snap_instruction(VOCABULARY[5])
    assert exact.index == 5 and exact.method == "exact" and exact.in_vocabulary
    parsed = snap_instruction("go left, gripper open")
    assert parsed.index == index_of("I need to move arm left with gripper open.") and parsed.method == "parsed"
    assert not parsed.in_vocabulary


def test_unparseable_text_goes_to_the_nearest_entry_by_embedding():
    result = snap_instruction("I need to move my arm upwards while the gripper remains closed")
    assert result.method == "parsed" or result.index == index_of("I need to move arm upward with gripper closed.")
    vague = snap_instruction("raise it higher")
    assert vague.method == "embedding" and 0.0 < vague.similarity < 1.0
    assert vague.instruction == VOCABULARY[vague.index]


def test_empty_text_is_an_error():
    with pytest.raises(ValueError, match="empty"):
        snap_instruction("  ")
