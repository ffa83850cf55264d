"""Slow: a trained policy follows each of the 6 single-direction instructions (the codebook
steers it). Needs a checkpoint trained on real demonstrations:

    PHOENIX_POLICY_CHECKPOINT=runs/policy/lift_probes pytest -m slow tests/test_policy_following.py

(a policy trained on demos collected with `--probe`; without probes the policy ignores most
directions from these states: it goes where the expert would).

Measured in the simulator from fixed reset states: every instruction starts from the same ones.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

CHECKPOINT = Path(os.environ.get("PHOENIX_POLICY_CHECKPOINT", "runs/policy/cpu"))
TASK = os.environ.get("PHOENIX_POLICY_FOLLOW_TASK", "Lift")
# Open by default: the reset states have an open, empty gripper, and that is where demos
# collected with `--probe` teach every direction. "closed" from a reset state means "close the
# empty gripper and move", a state no demo visits (closed-gripper moves are trained while
# carrying), so it is not a fair test of the codebook.
GRIPPER = os.environ.get("PHOENIX_POLICY_FOLLOW_GRIPPER", "open")


@pytest.fixture(scope="module")
def moves():
    if not (CHECKPOINT / "config.json").is_file():
        pytest.skip(f"no trained checkpoint at {CHECKPOINT} (set PHOENIX_POLICY_CHECKPOINT)")
    import torch

    from orchestrator.following import instruction_following
    from services.policy.inference import PolicyRunner

    torch.set_num_threads(2)
    runner = PolicyRunner.from_checkpoint(CHECKPOINT)
    return instruction_following(runner, TASK, seeds=[200_000, 200_001, 200_002], gripper=GRIPPER, chunks=2)


@pytest.mark.parametrize("direction", ["backward", "downward", "forward", "left", "right", "upward"])
def test_mean_displacement_points_the_commanded_way(moves, direction):
    from orchestrator.following import follows

    d = moves[direction]
    assert follows(direction, d), f"move arm {direction} with gripper {GRIPPER}: mean eef displacement {d * 1000} mm"
    assert abs(d).max() > 0.005  # it moves at least 5 mm in 8 steps, not just jitter
