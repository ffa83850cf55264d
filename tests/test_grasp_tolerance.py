"""The descent funnel of `grasp_at` and the cube tolerance: with the hand 5 mm off a cube's
centre, 6 cm above it and 40 degrees off its faces, the precise tolerance holds the hand up
until the yaw matches, the cube tolerance lets it go down (a cube fits the open fingers at any
yaw). A learned policy that cannot see the yaw then still gets "down" and "close" from the
expert acting as its oracle."""

from __future__ import annotations

import math

import numpy as np
from robosuite.utils.transform_utils import mat2quat

from services.simulator.environment import ObjectPose, PrivilegedState
from services.simulator.experts.base import down_rotation
from services.simulator.experts.motions import CUBE, PRECISE, grasp_at

TABLE = 0.8
CUBE_POS = np.array([0.0, 0.0, TABLE + 0.021])


def _state(hand_xy_offset: float, height: float, yaw: float, fingers: float = 0.04) -> PrivilegedState:
    quat = mat2quat(down_rotation(yaw))  # xyzw
    return PrivilegedState(
        task="Lift",
        step=0,
        eef_pos=CUBE_POS + np.array([hand_xy_offset, 0.0, height]),
        eef_quat=quat,
        gripper_qpos=np.array([fingers, -fingers]),
        objects={"cube": ObjectPose(CUBE_POS.copy(), np.array([0.0, 0.0, 0.0, 1.0]), False)},
        table_height=TABLE,
    )


def _plan(state: PrivilegedState, tolerance):
    return grasp_at(state, CUBE_POS, 0.0, 0.042, "grasp the red cube", TABLE + 0.1, tolerance)


def test_precise_tolerance_holds_the_hand_up_until_the_yaw_matches():
    phase, command = _plan(_state(0.005, 0.06, math.radians(40)), PRECISE)
    assert phase.name == "descend" and command.pos[2] - CUBE_POS[2] > 0.07  # waits at hover height


def test_cube_tolerance_descends_and_closes_at_any_yaw():
    phase, command = _plan(_state(0.005, 0.06, math.radians(40)), CUBE)
    assert phase.name == "descend" and command.pos[2] - CUBE_POS[2] < 0.01  # straight down
    phase, command = _plan(_state(0.005, 0.005, math.radians(40)), CUBE)
    assert phase.name == "grasp" and command.gripper > 0  # close


def test_both_still_refuse_to_descend_far_off_centre():
    for tolerance in (PRECISE, CUBE):
        phase, command = _plan(_state(0.05, 0.06, 0.0), tolerance)
        assert phase.name == "approach"
