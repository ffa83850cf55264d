"""Motion primitives shared by the experts; each returns a (Phase, Command) plan.

They read the state afresh on every call, so they compose into experts with no memory.
"""

from __future__ import annotations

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
) -> Plan:
    """Approach above `point`, align the yaw, descend, close; recover from a missed grasp.

    `width`: the finger separation once the object is held, to tell a grasp that closed on
    nothing; `safe_z`: the gripper's height for travelling over the scene.
    """
    grasp_pos = np.array(point, dtype=np.float64)
    grasp_pos[2] = max(grasp_pos[2], state.table_height + FINGERTIP_CLEARANCE)
    yaw = gripper_yaw(state.eef_quat)
    xy_err = float(np.linalg.norm(grasp_pos[:2] - state.eef_pos[:2]))
    yaw_err = abs(yaw_error(target_yaw, yaw))
    dz = state.eef_pos[2] - grasp_pos[2]

    if xy_err < 0.012 and dz < 0.012 and yaw_err < 0.15:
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
    height = min(HOVER, max(0.0, 6.0 * (xy_err - 0.007)) + 0.15 * yaw_err)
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
    "DONE",
    "FINGERTIP_CLEARANCE",
    "HOVER",
    "OPEN",
    "finished",
    "grasp_at",
    "hold",
    "let_go",
    "via",
]
