"""Scripted expert for NutAssemblySquare: the square nut, by its handle, onto the square peg.

Nut geometry (robosuite's square-nut.xml): a square ring, outer half size 0.04375 m, hole half
size 0.02275 m, 0.02 m thick, with a handle along its local +x (0.029..0.079 m from the centre,
0.032 m wide). The peg (peg1) is a 0.032 m square post, axis-aligned, 0.1 m above its body
position; so the nut's yaw matters modulo 90 degrees and the hole leaves ~7 mm a side.

The nut's yaw is read from the handle direction (handle site minus nut centre), which stays
right even if the nut lies upside down.
"""

from __future__ import annotations

import math

import numpy as np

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
from services.simulator.experts.motions import CLOSE, HOVER, OPEN, finished, grasp_at, let_go, via

HANDLE_GRIP = 0.060  # grasp this far from the nut centre: the fingers then clear the ring
HANDLE_WIDTH = 0.03175  # across the handle, i.e. between the fingers once held
NUT_HALF_THICKNESS = 0.01
PEG_HEIGHT = 0.10  # peg top above the peg body position
PEG_YAW = 0.0
ON_PEG_XY = 0.02  # the nut counts as around the peg within this (success allows 0.03)
LOW = 0.05  # success needs the nut centre below table + LOW
HANDLE_AWAY_COST = 4.0  # radians of turning worth paying not to point the handle away (+x)

TEXTS = {
    "grasp": "grasp the square nut by its handle",
    "lift": "lift the square nut",
    "align": "align the nut over the square peg",
    "lower": "lower the nut onto the peg",
    "release": "release the nut",
    "retreat": "move away from the nut",
}


class NutAssemblyExpert(ScriptedExpert):
    """Grasp the handle, lift, turn the nut square to the peg while carrying it over, lower it
    down the peg to the table, let go and rise (success also needs the hand >4 cm from the nut
    centre, which the handle grasp already gives). The hand stays vertical here: a leaning hand
    would tilt the nut, and the hole leaves only ~7 mm."""

    def __init__(self, task: str = "NutAssemblySquare", **kwargs) -> None:
        super().__init__(task, **kwargs)

    @staticmethod
    def nut_yaw(state: PrivilegedState) -> float:
        nut, handle = state.objects["nut"].pos, state.targets["handle"]
        d = handle[:2] - nut[:2]
        return math.atan2(d[1], d[0])

    def on_peg(self, state: PrivilegedState) -> bool:
        nut, peg = state.objects["nut"].pos, state.targets["peg"]
        low = nut[2] < state.table_height + LOW
        return bool(np.linalg.norm(nut[:2] - peg[:2]) < ON_PEG_XY and low)

    @staticmethod
    def _best_fit(gripper: float, nut_yaw: float) -> tuple[float, float]:
        """(gripper yaw, cost) lining the nut's sides up with the peg's, with the nut held so.

        Of the four ways (modulo 90 degrees), prefer little turning, but not the handle pointing
        away from the robot (+x): the hand would then have to reach past the peg, beyond the
        arm's reach.
        """
        relative = wrap(nut_yaw - gripper)  # the nut's yaw in the hand
        base = choose_yaw(PEG_YAW - relative, math.pi / 2, gripper)
        candidates = [base + k * math.pi / 2 for k in (-2, -1, 0, 1, 2)]
        inside = [c for c in candidates if YAW_MIN <= c <= YAW_MAX] or [base]

        def cost(yaw: float) -> float:
            return abs(yaw - gripper) + HANDLE_AWAY_COST * max(0.0, math.cos(yaw + relative))

        best = min(inside, key=cost)
        return best, cost(best)

    def fit_yaw(self, state: PrivilegedState) -> float:
        """The gripper yaw that lines the held nut's sides up with the peg's."""
        return self._best_fit(gripper_yaw(state.eef_quat), self.nut_yaw(state))[0]

    def grasp_yaw(self, state: PrivilegedState) -> float:
        """The gripper yaw for grasping the handle: the nut's yaw, modulo 180 degrees.

        Of the two ways, take the one whose turn now plus the turn needed later to square the
        nut to the peg is smallest: long turns of a loaded wrist end on its joint limits.
        """
        current, nut = gripper_yaw(state.eef_quat), self.nut_yaw(state)
        base = choose_yaw(nut, math.pi, current)
        candidates = [c for c in (base - math.pi, base, base + math.pi) if YAW_MIN <= c <= YAW_MAX]
        return min(candidates or [base], key=lambda g: abs(g - current) + self._best_fit(g, nut)[1])

    def _plan(self, state: PrivilegedState) -> Plan:
        nut = state.objects["nut"]
        peg = state.targets["peg"]
        peg_top = peg[2] + PEG_HEIGHT
        if state.success and not nut.grasped:
            return finished(state, nut.pos[2] + HOVER + 0.04)
        if self.on_peg(state) and not nut.grasped:
            return let_go(state, nut.pos[2] + HOVER + 0.04, TEXTS["release"], TEXTS["retreat"])
        if not nut.grasped:
            return self._grasp(state)
        return self._fit(state, peg, peg_top)

    def _grasp(self, state: PrivilegedState) -> Plan:
        nut = state.objects["nut"].pos
        yaw = self.nut_yaw(state)
        point = nut + HANDLE_GRIP * np.array([math.cos(yaw), math.sin(yaw), 0.0])
        # Fingers across the handle: the gripper's local y (its closing axis) along the nut's
        # local y, i.e. the gripper yaw equals the nut yaw, modulo 180 degrees.
        target_yaw = self.grasp_yaw(state)
        safe_z = max(state.table_height + 0.08, nut[2] + 0.05)
        return grasp_at(state, point, target_yaw, HANDLE_WIDTH, TEXTS["grasp"], safe_z)

    def _fit(self, state: PrivilegedState, peg: np.ndarray, peg_top: float) -> Plan:
        nut = state.objects["nut"].pos
        current = gripper_yaw(state.eef_quat)
        target_yaw = self.fit_yaw(state)
        # Where the nut centre will be relative to the hand once that turn is done.
        offset = rot_z(target_yaw - current) @ (nut - state.eef_pos)
        xy_err = float(np.linalg.norm(peg[:2] - nut[:2]))
        turn_err = abs(target_yaw - current)

        entry_z = peg_top + NUT_HALF_THICKNESS + 0.012  # nut centre just above the peg top
        travel_z = entry_z + 0.03
        bottom_z = state.table_height + NUT_HALF_THICKNESS

        if nut[2] < state.table_height + LOW - 0.01 and xy_err < ON_PEG_XY:
            return Phase("release", TEXTS["release"]), Command(state.eef_pos.copy(), current, OPEN)
        if nut[2] < entry_z - 0.005 and xy_err < 0.012:
            # Around the peg already: slide straight down, keeping it centred.
            goal = np.array([peg[0], peg[1], bottom_z - 0.01]) - offset
            return Phase("lower", TEXTS["lower"]), Command(goal, target_yaw, CLOSE, max_speed=0.5)
        if xy_err > 0.01 or turn_err > 0.05:
            goal = np.array([peg[0], peg[1], travel_z]) - offset
            if nut[2] < travel_z - 0.03 and xy_err > 0.03:
                waypoint = via(state, goal, travel_z - offset[2])
                return Phase("lift", TEXTS["lift"]), Command(waypoint, target_yaw, CLOSE)
            return Phase("align", TEXTS["align"]), Command(goal, target_yaw, CLOSE)
        # Aligned above the peg: funnel down onto it, centring as it goes.
        allowed = min(travel_z - entry_z, max(0.0, 6.0 * (xy_err - 0.002)))
        goal = np.array([peg[0], peg[1], entry_z + allowed - 0.02]) - offset
        return Phase("lower", TEXTS["lower"]), Command(goal, target_yaw, CLOSE, max_speed=0.5)
