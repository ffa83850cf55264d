import numpy as np
import pytest

from phoenix.annotation import annotate_actions, tick_indices, window_sums
from phoenix.vocabulary import SLIGHT_ADJUSTMENT_INDEX, index_of


def window(xyz_per_step, gripper=-1.0, steps=4):
    """`steps` identical actions with the given xyz delta and gripper command."""
    action = np.zeros(7)
    action[:3] = xyz_per_step
    action[6] = gripper
    return np.tile(action, (steps, 1))


def first(actions, threshold=0.3):
    return int(annotate_actions(actions, threshold)[0])


def test_one_axis_above_threshold():
    assert first(window([0.1, 0, 0])) == index_of("I need to move arm forward with gripper open.")
    assert first(window([0, -0.1, 0])) == index_of("I need to move arm left with gripper open.")
    assert first(window([0, 0, 0.1], gripper=1.0)) == index_of("I need to move arm upward with gripper closed.")


def test_two_axes_above_threshold():
    got = first(window([-0.2, 0.15, 0]))
    assert got == index_of("I need to move arm backward and right with gripper open.")


def test_three_axes_keep_the_two_largest():
    got = first(window([0.1, -0.3, 0.2]))  # sums 0.4, -1.2, 0.8: forward is the smallest
    assert got == index_of("I need to move arm left and upward with gripper open.")


def test_none_above_threshold_is_slight_adjustment():
    assert first(window([0.05, -0.05, 0.07])) == SLIGHT_ADJUSTMENT_INDEX
    # exactly at the threshold is not above it
    assert first(window([0.075, 0, 0])) == SLIGHT_ADJUSTMENT_INDEX


def test_threshold_is_a_parameter():
    actions = window([0.09, 0, 0])  # sum 0.36
    assert first(actions, threshold=0.3) == index_of("I need to move arm forward with gripper open.")
    assert first(actions, threshold=0.4) == SLIGHT_ADJUSTMENT_INDEX


def test_gripper_comes_from_the_windows_first_action():
    actions = window([0, 0, -0.2], gripper=1.0)
    actions[1:, 6] = -1.0  # later actions open; the first one decides
    assert first(actions) == index_of("I need to move arm downward with gripper closed.")
    actions = window([0, 0, -0.2], gripper=-0.5)
    actions[1:, 6] = 1.0
    assert first(actions) == index_of("I need to move arm downward with gripper open.")
    assert first(window([0, 0, -0.2], gripper=0.0)) == index_of("I need to move arm downward with gripper closed.")


def test_window_at_the_end_of_a_demo_is_truncated():
    actions = np.concatenate([window([0, 0, 0], steps=6), window([0, 0.2, 0], steps=2)])
    labels = annotate_actions(actions)
    assert len(labels) == 8
    # step 6 sees two steps of +0.2 (sum 0.4); the last step sees one (0.2: below threshold)
    assert labels[6] == index_of("I need to move arm right with gripper open.")
    assert labels[7] == SLIGHT_ADJUSTMENT_INDEX
    np.testing.assert_allclose(window_sums(actions)[5], [0, 0.4, 0])


def test_each_step_labels_the_window_starting_there_and_ticks_every_four():
    actions = np.concatenate([window([0.2, 0, 0]), window([0, 0, 0.2])])
    labels = annotate_actions(actions)
    assert labels[0] == index_of("I need to move arm forward with gripper open.")
    assert labels[4] == index_of("I need to move arm upward with gripper open.")
    assert labels[2] == index_of("I need to move arm forward and upward with gripper open.")
    assert tick_indices(labels).tolist() == [labels[0], labels[4]]


def test_matches_a_plain_loop_on_random_actions():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(500, 7)) * [0.3, 0.3, 0.3, 1, 1, 1, 1]
    fast = annotate_actions(actions)
    for t in range(len(actions)):
        s = actions[t : t + 4, :3].sum(axis=0)
        dom = [a for a in np.argsort(-np.abs(s)) if abs(s[a]) > 0.3][:2]
        words = {(0, 1): "forward", (0, -1): "backward", (1, 1): "right", (1, -1): "left", (2, 1): "upward", (2, -1): "downward"}
        if not dom:
            assert fast[t] == SLIGHT_ADJUSTMENT_INDEX
            continue
        dirs = sorted(words[(a, int(np.sign(s[a])))] for a in dom)
        grip = "open" if actions[t, 6] < 0 else "closed"
        text = f"I need to move arm {' and '.join(dirs)} with gripper {grip}."
        assert fast[t] == index_of(text), t


@pytest.mark.parametrize("bad", [np.zeros((4, 6)), np.zeros(7), np.zeros((2, 3, 7))])
def test_bad_shapes_are_refused(bad):
    with pytest.raises(ValueError, match="shape"):
        annotate_actions(bad)


def test_empty_demo_gives_no_labels():
    assert annotate_actions(np.zeros((0, 7))).shape == (0,)
