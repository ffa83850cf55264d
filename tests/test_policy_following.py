"""Slow: a trained policy follows each of the 6 single-direction instructions (the codebook
steers it). Needs a checkpoint trained on real demonstrations:

    PHOENIX_POLICY_CHECKPOINT=runs/policy/cpu pytest -m slow tests/test_policy_following.py

Measured in the simulator from fixed reset states: every instruction starts from the same ones.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

CHECKPOINT = Path(os.environ.get("PHOENIX_POLICY_CHECKPOINT", "runs/policy/cpu"))
TASK = os.environ.get("PHOENIX_POLICY_FOLLOW_TASK", "Lift")
# Closed by default: in the scripted demos single-direction moves happen mostly while carrying
# (Lift + Stack_D0 have almost no "move arm left with gripper open"), and a codebook row the
# data never trained cannot steer anything.
GRIPPER = os.environ.get("PHOENIX_POLICY_FOLLOW_GRIPPER", "closed")


@pytest.fixture(scope="module")
def moves():
    if not (CHECKPOINT / "config.json").is_file():
        pytest.skip(f"no trained checkpoint at {CHECKPOINT} (set PHOENIX_POLICY_CHECKPOINT)")
    import torch

    from orchestrator.evaluation import instruction_following
    from services.policy.inference import PolicyRunner

    torch.set_num_threads(2)
    runner = PolicyRunner.from_checkpoint(CHECKPOINT)
    return instruction_following(runner, TASK, seeds=[200_000, 200_001, 200_002], gripper=GRIPPER, chunks=2)


@pytest.mark.parametrize("direction", ["backward", "downward", "forward", "left", "right", "upward"])
def test_mean_displacement_points_the_commanded_way(moves, direction):
    from orchestrator.evaluation import follows

    d = moves[direction]
    assert follows(direction, d), f"move arm {direction} with gripper {GRIPPER}: mean eef displacement {d * 1000} mm"
    assert abs(d).max() > 0.005  # it moves at least 5 mm in 8 steps, not just jitter
