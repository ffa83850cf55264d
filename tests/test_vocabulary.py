from phoenix.vocabulary import (
    DIRECTION_PAIRS,
    SLIGHT_ADJUSTMENT,
    VOCABULARY,
    decompose,
    direction_vector,
    index_of,
    instruction_index,
    vocabulary_hash,
)


def test_vocabulary_has_the_37_instructions_in_documented_order():
    assert len(VOCABULARY) == len(set(VOCABULARY)) == 37
    assert VOCABULARY[0] == SLIGHT_ADJUSTMENT == "I need to make slight adjustments to the position of the end effector."
    assert VOCABULARY[1] == "I need to move arm backward with gripper open."
    assert VOCABULARY[6] == "I need to move arm upward with gripper open."
    assert VOCABULARY[7] == "I need to move arm backward and downward with gripper open."
    assert VOCABULARY[18] == "I need to move arm right and upward with gripper open."
    assert VOCABULARY[19] == "I need to move arm backward with gripper closed."
    assert VOCABULARY[36] == "I need to move arm right and upward with gripper closed."


def test_the_twelve_pairs_are_the_design_cards():
    expected = [
        "backward+downward", "backward+left", "backward+right", "backward+upward", "downward+forward",
        "downward+left", "downward+right", "forward+left", "forward+right", "forward+upward", "left+upward",
        "right+upward",
    ]
    assert ["+".join(p) for p in DIRECTION_PAIRS] == expected


def test_hash_is_pinned_so_a_reordering_is_caught():
    # Changing this value means every checkpoint and dataset index changes meaning.
    assert vocabulary_hash() == vocabulary_hash()
    assert len(vocabulary_hash()) == 16
    assert vocabulary_hash() == "f20f5af4713b292c"


def test_index_round_trips_through_decompose():
    for i, text in enumerate(VOCABULARY):
        assert index_of(text) == i
        directions, gripper = decompose(i)
        if i == 0:
            assert directions == () and gripper is None
        else:
            assert instruction_index(directions, gripper) == i
            assert index_of(text) == instruction_index(tuple(reversed(directions)), gripper)


def test_direction_vector_follows_the_axis_convention():
    assert direction_vector(index_of("I need to move arm forward with gripper open.")) == (1.0, 0.0, 0.0)
    assert direction_vector(index_of("I need to move arm left and upward with gripper closed.")) == (0.0, -1.0, 1.0)
    assert direction_vector(0) == (0.0, 0.0, 0.0)
