"""Scripted expert for Coffee_D0 / Coffee_D1: pod into the holder, then push the lid shut.

Geometry comes from the environment module (services/simulator/envs/coffee.py); the state from
`PrivilegedState` only: the pod's pose, and the targets "holder" (floor centre), "hinge" (the
lid's hinge point) and "lid_angle" (rad, 0 = closed).

Closing the lid: the lid lies along u(a) = (-cos a, 0, sin a) from the hinge, its top face
facing n(a) = (sin a, 0, cos a). Open (~85 deg) the top face looks away from the robot, so the
closed fingers go over the lid to its back, then press on the face at a point a little further
along the closing arc than the lid is now; the target follows the lid down as it turns, so the
same rule pushes a nearly vertical lid forward and a nearly closed one down.
"""

from __future__ import annotations

import math

import numpy as np

from services.simulator.envs.coffee import CLEARANCE, LID_HALF, POD_HALF, POD_RADIUS, SEATED_DZ, WALL_HEIGHT
from services.simulator.environment import PrivilegedState
from services.simulator.experts.base import Command, Phase, Plan, ScriptedExpert, choose_yaw, gripper_yaw
from services.simulator.experts.motions import CLOSE, finished, grasp_at, let_go, via
from services.simulator.experts.pick_place import Item, carry

POD = Item("pod", "the coffee pod", "cylinder", POD_HALF, radius=POD_RADIUS)
GRASP_ABOVE = 0.008  # grasp the pod above its centre: the fingertips then clear the cup walls
INSERT_DEPTH = 0.005  # release once the pod's bottom is this far inside the cup
LID_LENGTH = 2 * LID_HALF[0]
PUSH_AT = 0.075  # where along the lid (from the hinge) the fingers press
FINGER_OFFSET = 0.014  # grip site to the closed fingers' face, plus the lid's half thickness
PRESS = 0.006  # how far into the lid the target lies: the pushing force
LEAD = 0.3  # rad: the target's lead along the closing arc
STANDOFF = 0.05  # distance off the lid's top face where the push starts

TEXTS = {
    "grasp": "grasp the coffee pod",
    "lift": "lift the coffee pod",
    "carry": "move the pod above the pod holder",
    "insert": "insert the pod into the holder",
    "release": "release the pod",
    "retreat": "move away from the pod",
    "approach_lid": "move behind the lid of the coffee machine",
    "close_lid": "close the lid of the coffee machine",
}


# The machine never turns (its fixture joints slide only), so the hinge axis is always world y.
def lid_axis(angle: float) -> np.ndarray:
    return np.array([-math.cos(angle), 0.0, math.sin(angle)])


def lid_normal(angle: float) -> np.ndarray:
    return np.array([math.sin(angle), 0.0, math.cos(angle)])


class CoffeeExpert(ScriptedExpert):
    """Grasp the pod, drop it into the holder, let go, go behind the lid and push it shut."""

    def __init__(self, task: str = "Coffee_D0", **kwargs) -> None:
        super().__init__(task, **kwargs)

    # -- state ----------------------------------------------------------------------------------
    @staticmethod
    def seated(state: PrivilegedState) -> bool:
        pod, floor = state.objects["pod"].pos, state.targets["holder"]
        centred = float(np.linalg.norm(pod[:2] - floor[:2])) < CLEARANCE
        return bool(centred and pod[2] - (floor[2] + POD_HALF) < SEATED_DZ)

    @staticmethod
    def lid_angle(state: PrivilegedState) -> float:
        return float(state.targets["lid_angle"][0])

    # -- plan -----------------------------------------------------------------------------------
    def _plan(self, state: PrivilegedState) -> Plan:
        pod = state.objects["pod"]
        hinge = state.targets["hinge"]
        above_lid = hinge[2] + LID_LENGTH * math.sin(max(self.lid_angle(state), 0.0)) + 0.05
        if state.success and not pod.grasped:
            return finished(state, above_lid)
        if self.seated(state) and not pod.grasped:
            near = float(np.linalg.norm(state.eef_pos[:2] - pod.pos[:2])) < 0.05
            if near and state.eef_pos[2] < pod.pos[2] + POD_HALF + 0.04:
                return let_go(state, pod.pos[2] + 0.1, TEXTS["release"], TEXTS["retreat"])
            return self._close_lid(state, hinge)
        if pod.grasped:
            return self._insert(state)
        return self._grasp(state)

    def _grasp(self, state: PrivilegedState) -> Plan:
        pod = state.objects["pod"].pos
        point = pod + np.array([0.0, 0.0, GRASP_ABOVE])
        # Fingers closing along y: closing along x, an open finger would hit the open lid.
        yaw = choose_yaw(0.0, math.pi, gripper_yaw(state.eef_quat))
        safe_z = max(state.table_height + 0.08, state.targets["holder"][2] + WALL_HEIGHT + 0.07)
        return grasp_at(state, point, yaw, 2 * POD_RADIUS, TEXTS["grasp"], safe_z)

    def _insert(self, state: PrivilegedState) -> Plan:
        floor = state.targets["holder"]
        place = floor + np.array([0.0, 0.0, WALL_HEIGHT - INSERT_DEPTH + POD_HALF])
        # Travel with the pod's bottom above the open lid's top: the hand is far wider than the
        # pod (along y), and sweeping it past the lid would knock the lid shut.
        hinge, angle = state.targets["hinge"], max(self.lid_angle(state), 0.0)
        lid_top = hinge[2] + LID_LENGTH * math.sin(angle) + LID_HALF[2]
        travel_z = max(floor[2] + WALL_HEIGHT + 0.03, lid_top + 0.02) + POD_HALF
        texts = (TEXTS["lift"], TEXTS["carry"], TEXTS["insert"], TEXTS["release"])
        return carry(state, POD, place, travel_z, texts)

    def _close_lid(self, state: PrivilegedState, hinge: np.ndarray) -> Plan:
        angle = self.lid_angle(state)
        yaw = gripper_yaw(state.eef_quat)
        rel = state.eef_pos - hinge
        along, off = float(rel @ lid_axis(angle)), float(rel @ lid_normal(angle))
        on_face = 0.03 < along < LID_LENGTH + 0.01 and -0.005 < off < STANDOFF + 0.02 and abs(rel[1]) < 0.03
        if on_face and angle > -0.05:
            lead = max(angle - LEAD, -0.1)
            target = hinge + PUSH_AT * lid_axis(lead) + (FINGER_OFFSET - PRESS) * lid_normal(lead)
            return Phase("close_lid", TEXTS["close_lid"]), Command(target, yaw, CLOSE, max_speed=0.5)
        standoff = hinge + PUSH_AT * lid_axis(angle) + STANDOFF * lid_normal(angle)
        safe_z = hinge[2] + LID_LENGTH * math.sin(max(angle, 0.0)) + 0.04
        # The closed fingers push (a compact block); the hand is clear of the seated pod by now.
        return Phase("approach_lid", TEXTS["approach_lid"]), Command(via(state, standoff, safe_z), yaw, CLOSE)
