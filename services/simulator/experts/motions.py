"""Motion primitives shared by the experts; each returns a (Phase, Command) plan.

They read the state afresh on every call, so they compose into experts with no memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.simulator.environment import PrivilegedState
from services.simulator.experts.base import (
    CLOSE,
    OPEN,
    Command,
    Phase,
    Plan,
    gripper_open,
    gripper_width,
    gripper_yaw,
    yaw_error,
)

FINGERTIP_CLEARANCE = 0.012  # the fingertips reach ~8 mm below the grip site: keep off the table
HOVER = 0.08  # height above the grasp point from which the final descent starts
DONE = Phase("done", "task complete")


@dataclass(frozen=True)
class GraspTolerance:
    """When `grasp_at` closes, and how its descent funnel narrows with the alignment errors."""

    xy: float = 0.012  # close only within this xy distance (m) of the grasp point ...
    yaw: float = 0.15  # ... and this yaw error (rad)
    funnel_free: float = 0.007  # xy error (m) the descent funnel ignores
    funnel_slope: float = 6.0  # allowed height above the grasp point per metre of xy error
    funnel_yaw: float = 0.15  # allowed height per radian of yaw error


PRECISE = GraspTolerance()
# A cube (4-4.4 cm) fits between the open fingers (8 cm) at any yaw: its diagonal is under 6 cm
# and closing squares it up. The expert still turns to the faces while it descends, but does
# not wait for the turn. That matters when the expert is the oracle of a learned policy: at
# 84 pixels a cube's yaw is barely visible, and an oracle that withholds "down" and "close"
# until the yaw matches keeps such a policy hovering over the cube for the whole episode.
CUBE = GraspTolerance(yaw=math.pi / 4 + 0.01, funnel_free=0.010, funnel_yaw=0.0)


def via(state: PrivilegedState, target: np.ndarray, safe_z: float) -> np.ndarray:
    """Waypoint toward `target` that rises to `safe_z` before travelling sideways.

    While the gripper is well below `safe_z` and far from the target in xy, the xy motion is
    scaled down, so it lifts clear of the objects instead of sweeping through them.
    """
    eef = state.eef_pos
    if float(np.linalg.norm(target[:2] - eef[:2])) < 0.02:
        return target
    below = safe_z - eef[2]
    share = float(np.clip(1.0 - (below - 0.01) / 0.04, 0.0, 1.0))
    xy = eef[:2] + share * (target[:2] - eef[:2])
    return np.array([xy[0], xy[1], max(safe_z, target[2])])


def grasp_at(
    state: PrivilegedState,
    point: np.ndarray,
    target_yaw: float,
    width: float,
    subgoal: str,
    safe_z: float,
    tolerance: GraspTolerance = PRECISE,
) -> Plan:
    """Approach above `point`, align the yaw, descend, close; recover from a missed grasp.

    `width`: the finger separation once the object is held, to tell a grasp that closed on
    nothing; `safe_z`: the gripper's height for travelling over the scene; `tolerance`: how
    well aligned the hand must be to descend and to close.
    """
    grasp_pos = np.array(point, dtype=np.float64)
    grasp_pos[2] = max(grasp_pos[2], state.table_height + FINGERTIP_CLEARANCE)
    yaw = gripper_yaw(state.eef_quat)
    xy_err = float(np.linalg.norm(grasp_pos[:2] - state.eef_pos[:2]))
    yaw_err = abs(yaw_error(target_yaw, yaw))
    dz = state.eef_pos[2] - grasp_pos[2]

    if xy_err < tolerance.xy and dz < 0.012 and yaw_err < tolerance.yaw:
        if gripper_width(state) < width - 0.012:  # closed past the object: it is not in the hand
            up = state.eef_pos + np.array([0.0, 0.0, HOVER])
            return Phase("regrasp", subgoal), Command(up, target_yaw, OPEN)
        return Phase("grasp", subgoal), Command(grasp_pos, target_yaw, CLOSE)

    high = dz > 0.04
    if not gripper_open(state) and not (high and xy_err > 0.03):
        # Closed (or closing) near the object: open while rising clear of it before descending.
        up = state.eef_pos.copy()
        up[2] = max(up[2], grasp_pos[2] + 0.05)
        name = "regrasp" if xy_err < 0.05 else "approach"
        return Phase(name, subgoal), Command(up, target_yaw, OPEN, max_speed=0.5)

    if xy_err > 0.03:  # far: travel to the hover point (opening on the way if need be)
        hover = grasp_pos + np.array([0.0, 0.0, HOVER])
        waypoint = via(state, hover, max(safe_z, hover[2]))
        return Phase("approach", subgoal), Command(waypoint, target_yaw, OPEN)
    # Funnel: the allowed height above the grasp point shrinks with the xy and yaw errors, so
    # the descent and the final alignment overlap without risking the fingertips.
    funnel = tolerance.funnel_slope * max(0.0, xy_err - tolerance.funnel_free)
    height = min(HOVER, funnel + tolerance.funnel_yaw * yaw_err)
    return Phase("descend", subgoal), Command(grasp_pos + np.array([0.0, 0.0, height]), target_yaw, OPEN)


def let_go(state: PrivilegedState, up_to: float, text: str, retreat_text: str) -> Plan:
    """After placing: finish opening where the hand is, then rise to `up_to`."""
    yaw = gripper_yaw(state.eef_quat)
    if not gripper_open(state):
        return Phase("release", text), Command(state.eef_pos.copy(), yaw, OPEN)
    target = state.eef_pos.copy()
    target[2] = max(target[2], up_to)
    return Phase("retreat", retreat_text), Command(target, yaw, OPEN, max_speed=0.5)


def hold(state: PrivilegedState, gripper: float) -> Command:
    """Stay where the hand is."""
    return Command(state.eef_pos.copy(), gripper_yaw(state.eef_quat), gripper)


def finished(state: PrivilegedState, up_to: float) -> Plan:
    """The task is done: gripper open, drift gently up to `up_to` and stay there."""
    target = state.eef_pos.copy()
    target[2] = max(target[2], up_to)
    return DONE, Command(target, gripper_yaw(state.eef_quat), OPEN, max_speed=0.3)


__all__ = [
    "CLOSE",
    "CUBE",
    "DONE",
    "FINGERTIP_CLEARANCE",
    "HOVER",
    "OPEN",
    "PRECISE",
    "GraspTolerance",
    "finished",
    "grasp_at",
    "hold",
    "let_go",
    "via",
]
