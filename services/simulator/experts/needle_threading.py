"""Scripted expert for Threading_D0: the needle by its handle, tip through the tripod's ring.

Targets from the env: "ring" (centre), "ring_axis" (unit, horizontal), "tip" and "handle" (the
needle's tip and handle centre). The needle lies flat in the hand (grasped across its handle
from above), so lining it up with the ring's axis is a yaw turn of the hand; the tip's height
is servoed directly, which absorbs any droop of the needle in the fingers.
"""

from __future__ import annotations

import math

import numpy as np

from services.simulator.envs.needle_threading import HANDLE_HALF, RING_OPENING
from services.simulator.environment import PrivilegedState
from services.simulator.experts.base import (
    YAW_MAX,
    YAW_MIN,
    Command,
    Phase,
    Plan,
    ScriptedExpert,
    choose_yaw,
    gripper_yaw,
    rot_z,
    wrap,
)
from services.simulator.experts.motions import CLOSE, grasp_at, hold, via

PRE_INSERT = 0.04  # the tip waits this far before the ring's plane
THROUGH = 0.025  # and is pushed this far past it
LATERAL_OK = 0.005  # tip this close to the ring's axis (the hole leaves ~13 mm for the rod)
TURN_OK = 0.05  # rad

TEXTS = {
    "grasp": "grasp the needle by its handle",
    "lift": "lift the needle",
    "align": "align the needle with the ring",
    "insert": "push the needle through the ring",
    "back_off": "pull the needle back from the ring",
    "done": "task complete",
}


def yaw_of(v: np.ndarray) -> float:
    return math.atan2(float(v[1]), float(v[0]))


class ThreadingExpert(ScriptedExpert):
    """Grasp the handle, carry the needle to just before the ring, aligned, and push it through."""

    def __init__(self, task: str = "Threading_D0", **kwargs) -> None:
        super().__init__(task, **kwargs)

    def _plan(self, state: PrivilegedState) -> Plan:
        needle = state.objects["needle"]
        if state.success:
            return Phase("done", TEXTS["done"]), hold(state, CLOSE)
        if not needle.grasped:
            return self._grasp(state)
        return self._thread(state)

    # -- grasp ----------------------------------------------------------------------------------
    def grasp_yaw(self, state: PrivilegedState) -> float:
        """Fingers across the handle: the hand's yaw equals the needle's, modulo 180 degrees.

        Of the two ways, take the one from which the later turn (needle onto the ring's axis)
        stays in the wrist's range, turning least in all.
        """
        t = state.targets
        needle_yaw, ring_yaw = yaw_of(t["tip"] - t["handle"]), yaw_of(t["ring_axis"])
        current = gripper_yaw(state.eef_quat)
        base = choose_yaw(needle_yaw, math.pi, current)

        def cost(g: float) -> float:
            final = g + wrap(ring_yaw - needle_yaw)
            outside = 0.0 if YAW_MIN <= final <= YAW_MAX and YAW_MIN <= g <= YAW_MAX else 10.0
            return abs(g - current) + abs(final - g) + outside

        return min((base - math.pi, base, base + math.pi), key=cost)

    def _grasp(self, state: PrivilegedState) -> Plan:
        handle = state.targets["handle"]
        safe_z = state.targets["ring"][2] + 0.02
        return grasp_at(state, handle, self.grasp_yaw(state), 2 * HANDLE_HALF[1], TEXTS["grasp"], safe_z)

    # -- thread ---------------------------------------------------------------------------------
    def _thread(self, state: PrivilegedState) -> Plan:
        t = state.targets
        ring, axis, tip = t["ring"], t["ring_axis"], t["tip"]
        current = gripper_yaw(state.eef_quat)
        turn = wrap(yaw_of(axis) - yaw_of(tip - t["handle"]))
        target_yaw = current + turn
        offset = rot_z(turn) @ (tip - state.eef_pos)  # the tip relative to the hand, once turned
        v = tip - ring
        s = float(v @ axis)
        lateral = float(np.linalg.norm(v - s * axis))

        if lateral < LATERAL_OK and abs(turn) < TURN_OK and s > -PRE_INSERT - 0.01:
            goal = ring + THROUGH * axis - offset
            return Phase("insert", TEXTS["insert"]), Command(goal, target_yaw, CLOSE, max_speed=0.3)
        if s > -0.01 and lateral < RING_OPENING + 0.03:
            # The tip is at (or past) the ring's plane but off its axis: pull straight back first.
            goal = tip - 0.05 * axis - offset
            return Phase("back_off", TEXTS["back_off"]), Command(goal, current, CLOSE, max_speed=0.3)
        pre = ring - PRE_INSERT * axis
        goal = pre - offset
        if tip[2] < pre[2] - 0.03:
            return Phase("lift", TEXTS["lift"]), Command(via(state, goal, goal[2]), target_yaw, CLOSE)
        return Phase("align", TEXTS["align"]), Command(goal, target_yaw, CLOSE, max_speed=0.6)
