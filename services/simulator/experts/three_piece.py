"""Scripted expert for ThreePieceAssembly_D0 / _D1: piece 1 into the base, piece 2 into piece 1.

Square parts fit only when turned right (modulo 90 degrees), so while carrying a piece the hand
turns to bring the piece's yaw onto its socket's, and the position target accounts for where
the piece will be once the turn is done (as the nut expert does). Phases come from the state
alone: which piece is held, which is seated.
"""

from __future__ import annotations

import math

import numpy as np

from services.simulator.envs.three_piece import (
    BASE_HALF_Z,
    HEIGHT_TOL,
    P1_HALF,
    P1_HALF_Z,
    P2_HALF,
    P2_HALF_Z,
    PLATE_HALF,
)
from services.simulator.environment import ObjectPose, PrivilegedState
from services.simulator.experts.base import (
    Command,
    Phase,
    Plan,
    ScriptedExpert,
    box_yaw,
    choose_yaw,
    gripper_open,
    gripper_yaw,
    rot_z,
    wrap,
    yaw_error,
)
from services.simulator.experts.motions import CLOSE, HOVER, OPEN, finished, grasp_at, let_go, via
from services.simulator.experts.pick_place import Item, grasp_yaw

BASE = Item("base", "the base", "box", PLATE_HALF[0])
PIECE1 = Item("piece1", "the red piece", "box", P1_HALF)
PIECE2 = Item("piece2", "the blue piece", "box", P2_HALF)
HALF_Z = {"base": BASE_HALF_Z, "piece1": P1_HALF_Z, "piece2": P2_HALF_Z}
GRASP_ABOVE = {"piece1": 0.005, "piece2": 0.008}  # above the origin: fingertips clear the socket rims
DROP = 0.002  # release this far above the seated height
CLEAR = 0.035  # clearance under a carried piece while it travels
SEATED_XY = 0.012  # stricter than success (2 cm): a piece this close has dropped into its socket


def seated(top: ObjectPose, floor: np.ndarray, half_z: float, xy_tol: float = SEATED_XY) -> bool:
    xy = float(np.linalg.norm(top.pos[:2] - floor[:2]))
    return xy < xy_tol and abs(top.pos[2] - (floor[2] + half_z)) < HEIGHT_TOL


def carry_aligned(
    state: PrivilegedState,
    pose: ObjectPose,
    place: np.ndarray,
    travel_z: float,
    target_yaw: float,
    texts: tuple[str, str, str, str],
) -> Plan:
    """Carry the held object so its origin comes to `place`, the hand turned to `target_yaw`.

    `travel_z`: the object origin's height while it travels. `texts`: subgoals of the lift,
    align/carry, place and release phases.
    """
    lift_text, carry_text, place_text, release_text = texts
    current = gripper_yaw(state.eef_quat)
    offset = rot_z(target_yaw - current) @ (pose.pos - state.eef_pos)  # the object after the turn
    xy_err = float(np.linalg.norm(place[:2] - pose.pos[:2]))
    turn_err = abs(yaw_error(target_yaw, current))

    if xy_err < 0.004 and pose.pos[2] - place[2] < 0.004 and turn_err < 0.06:
        return Phase("release", release_text), Command(state.eef_pos.copy(), current, OPEN)
    if xy_err > 0.015 or turn_err > 0.08:
        goal = np.array([place[0], place[1], travel_z]) - offset
        if pose.pos[2] < travel_z - 0.03 and xy_err > 0.03:
            return Phase("lift", lift_text), Command(via(state, goal, travel_z - offset[2]), target_yaw, CLOSE)
        return Phase("align", carry_text), Command(goal, target_yaw, CLOSE)
    # Above the socket and turned: funnel down, centring as it goes.
    allowed = min(travel_z - place[2], max(0.0, 8.0 * (xy_err - 0.002)) + 0.3 * turn_err)
    goal = place + np.array([0.0, 0.0, allowed - 0.004]) - offset
    return Phase("place", place_text), Command(goal, target_yaw, CLOSE, max_speed=0.5)


class ThreePieceAssemblyExpert(ScriptedExpert):
    """Piece 1 into the base, then piece 2 into piece 1; a piece held out of turn is put down."""

    def __init__(self, task: str = "ThreePieceAssembly_D0", **kwargs) -> None:
        super().__init__(task, **kwargs)

    # -- state ----------------------------------------------------------------------------------
    @staticmethod
    def _tops(state: PrivilegedState, skip: str) -> float:
        """The highest top among the parts other than `skip`."""
        tops = [p.pos[2] + HALF_Z[k] for k, p in state.objects.items() if k != skip]
        return max(tops + [state.table_height])

    def _fit_yaw(self, state: PrivilegedState, item: Item, socket_yaw: float) -> float:
        """The hand yaw that turns the held `item` square to a socket of yaw `socket_yaw`."""
        current = gripper_yaw(state.eef_quat)
        in_hand = wrap(box_yaw(item.pose(state).quat) - current)
        return choose_yaw(socket_yaw - in_hand, math.pi / 2, current)

    # -- plan -----------------------------------------------------------------------------------
    def _plan(self, state: PrivilegedState) -> Plan:
        p1, p2 = PIECE1.pose(state), PIECE2.pose(state)
        base_floor, p1_floor = state.targets["base_socket"], state.targets["piece1_socket"]
        first = seated(p1, base_floor, P1_HALF_Z)
        second = seated(p2, p1_floor, P2_HALF_Z)
        if state.success and gripper_open(state):
            return finished(state, p2.pos[2] + HOVER)
        if not first:
            if p2.grasped:
                return self._put_down(state, PIECE2)
            if self._blocks_base(state):  # the blue piece sits in the base: take it out first
                return self._stage(state, PIECE2, BASE, base_floor, ())
            return self._stage(state, PIECE1, BASE, base_floor, (PIECE2,))
        if p1.grasped or (self._near(state, p1) and not p2.grasped and not second):
            return let_go(state, p1.pos[2] + HOVER, "release the red piece", "move away from the red piece")
        if second and not p2.grasped:
            return let_go(state, p2.pos[2] + HOVER, "release the blue piece", "move away from the blue piece")
        return self._stage(state, PIECE2, PIECE1, p1_floor, ())

    @staticmethod
    def _blocks_base(state: PrivilegedState) -> bool:
        """The blue piece rests on or in the base, where the red one must go."""
        base, p2 = BASE.pose(state).pos, PIECE2.pose(state).pos
        on = p2[2] < base[2] + BASE_HALF_Z + P2_HALF_Z + 0.01
        return bool(np.linalg.norm(p2[:2] - base[:2]) < PLATE_HALF[0] + 0.005 and on)

    @staticmethod
    def _clear_spot(state: PrivilegedState) -> np.ndarray:
        """Where to set a piece down out of the way: 13 cm from the base, away from piece 1."""
        base, p1 = BASE.pose(state).pos, PIECE1.pose(state).pos
        side = -1.0 if p1[1] > base[1] else 1.0
        y = float(np.clip(base[1] + side * 0.13, -0.25, 0.25))
        if abs(y - base[1]) < 0.1:  # clipped at the table's edge: go the other way
            y = base[1] - side * 0.13
        return np.array([base[0] - 0.03, y])

    @staticmethod
    def _near(state: PrivilegedState, pose: ObjectPose) -> bool:
        rel = state.eef_pos - pose.pos
        return float(np.linalg.norm(rel[:2])) < 0.04 and rel[2] < 0.06

    def _stage(self, state: PrivilegedState, item: Item, onto: Item, floor: np.ndarray, others: tuple) -> Plan:
        """Grasp `item` and fit it into the socket of `onto` (whose floor centre is `floor`)."""
        pose = item.pose(state)
        clear_z = self._tops(state, item.key) + CLEAR
        if not pose.grasped:
            neighbours = tuple(o for o in (BASE, PIECE1, PIECE2) if o.key != item.key)
            yaw = grasp_yaw(state, item, neighbours, None)
            point = pose.pos + np.array([0.0, 0.0, GRASP_ABOVE[item.key]])
            return grasp_at(state, point, yaw, item.width(pose), f"grasp {item.label}", clear_z + 0.03)
        place = floor + np.array([0.0, 0.0, HALF_Z[item.key] + DROP])
        travel_z = max(clear_z, place[2] - HALF_Z[item.key] + CLEAR) + HALF_Z[item.key]
        target_yaw = self._fit_yaw(state, item, box_yaw(onto.pose(state).quat))
        texts = (
            f"lift {item.label}",
            f"align {item.label} above {onto.label}",
            f"insert {item.label} into {onto.label}",
            f"release {item.label}",
        )
        return carry_aligned(state, pose, place, travel_z, target_yaw, texts)

    def _put_down(self, state: PrivilegedState, item: Item) -> Plan:
        """Set a piece held out of turn back on the table: where it is, or, over the base, at a
        clear spot beside it."""
        pose = item.pose(state)
        base = BASE.pose(state).pos
        xy = pose.pos[:2]
        travel_z = max(pose.pos[2], state.table_height + HALF_Z[item.key] + DROP)
        if float(np.linalg.norm(xy - base[:2])) < PLATE_HALF[0] + 0.04:
            xy = self._clear_spot(state)
            travel_z = max(travel_z, self._tops(state, item.key) + CLEAR + HALF_Z[item.key])
        place = np.array([xy[0], xy[1], state.table_height + HALF_Z[item.key] + DROP])
        texts = (f"put down {item.label}",) * 3 + (f"release {item.label}",)
        return carry_aligned(state, pose, place, travel_z, gripper_yaw(state.eef_quat), texts)
