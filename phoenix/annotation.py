"""Automatic motion-instruction annotation of low-level actions (the paper's Fig. 3).

For every step t the window is actions[t : t + window] (shorter at the end of a demo). The xyz
deltas are summed over the window; axes whose |sum| exceeds the threshold are dominant, and of
more than two only the two largest are kept. No dominant axis gives the slight-adjustment
instruction. The gripper state comes from the window's first action (< 0 open, else closed).
Rotation is ignored, as in the released code. The 5 Hz instruction ticks are steps 0, w, 2w, ...
"""

from __future__ import annotations

import numpy as np

from phoenix.vocabulary import DIRECTION_AXES, GRIPPER_STATES, VOCABULARY_SIZE, instruction_index

DEFAULT_THRESHOLD = 0.3  # the paper's value; the released code uses 0.4
DEFAULT_WINDOW = 4  # 20 Hz actions -> 5 Hz instructions


def _lookup_table() -> np.ndarray:
    """table[gripper, code_x, code_y, code_z] -> vocabulary index, code 0 none / 1 + / 2 -."""
    word = {(axis, sign): w for w, (axis, sign) in DIRECTION_AXES.items()}
    table = np.zeros((2, 3, 3, 3), dtype=np.int64)
    for g, gripper in enumerate(GRIPPER_STATES):
        for codes in np.ndindex(3, 3, 3):
            dirs = tuple(word[(axis, 1 if c == 1 else -1)] for axis, c in enumerate(codes) if c)
            table[(g, *codes)] = instruction_index(dirs, gripper) if len(dirs) <= 2 else -1
    return table


_TABLE = _lookup_table()


def window_sums(actions: np.ndarray, window: int = DEFAULT_WINDOW) -> np.ndarray:
    """(T, 3) sums of xyz deltas over each step's forward window, truncated at the end."""
    xyz = np.asarray(actions, dtype=np.float64)[:, :3]
    csum = np.concatenate([np.zeros((1, 3)), np.cumsum(xyz, axis=0)])
    t = np.arange(len(xyz))
    end = np.minimum(t + window, len(xyz))
    return csum[end] - csum[t]


def annotate_actions(
    actions: np.ndarray, threshold: float = DEFAULT_THRESHOLD, window: int = DEFAULT_WINDOW
) -> np.ndarray:
    """Per-step vocabulary indices (int64, shape (T,)) for a (T, >=7) action array."""
    actions = np.asarray(actions)
    if actions.ndim != 2 or actions.shape[1] < 7:
        raise ValueError(f"actions must have shape (T, 7+), got {actions.shape}")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    if len(actions) == 0:
        return np.zeros(0, dtype=np.int64)
    sums = window_sums(actions, window)
    magnitude = np.abs(sums)
    dominant = magnitude > threshold
    # With all three axes dominant, drop the smallest (keep the two largest).
    three = dominant.all(axis=1)
    smallest = np.argmin(magnitude, axis=1)
    dominant[three, smallest[three]] = False
    codes = np.where(dominant, np.where(sums > 0, 1, 2), 0)
    gripper = (actions[:, 6] >= 0).astype(np.int64)  # 0 open, 1 closed
    indices = _TABLE[gripper, codes[:, 0], codes[:, 1], codes[:, 2]]
    assert (indices >= 0).all() and (indices < VOCABULARY_SIZE).all()
    return indices


def tick_indices(motion_index: np.ndarray, window: int = DEFAULT_WINDOW) -> np.ndarray:
    """The instructions at the 5 Hz ticks (steps 0, w, 2w, ...)."""
    return np.asarray(motion_index)[::window]
