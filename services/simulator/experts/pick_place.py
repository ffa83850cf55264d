"""Scripted experts for the pick-and-place tasks: Lift, Stack, StackThree and PickPlaceCan.

Every call re-derives the phase from the state alone (which object is held, where the objects
are, how open the gripper is), so an expert can take over mid-episode from any state. The
building blocks (`grasp`, `carry`, and `let_go` from motions) each return a (Phase, Command).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from services.simulator.environment import ObjectPose, PrivilegedState
from services.simulator.experts.base import (
    TILT_FROM,
    TILT_FULL,
    YAW_MAX,
    YAW_MIN,
    Command,
    Phase,
    Plan,
    ScriptedExpert,
    box_yaw,
    choose_yaw,
    gripper_open,
    gripper_yaw,
    quat_to_mat,
    rot_z,
)
from services.simulator.experts.motions import (
    CLOSE,
    CUBE,
    DONE,
    HOVER,
    OPEN,
    PRECISE,
    finished,
    grasp_at,
    hold,
    let_go,
    via,
)

TRAVEL_MARGIN = 0.035  # clearance kept under a carried object while it travels
RELEASE_DZ = 0.006  # release once the carried object is this close to its resting height
FINGER_REACH = 0.05  # open fingers: half the separation plus the finger's thickness
FINGER_CLEARANCE = 0.02  # wanted gap between an open finger and a neighbouring object
TABLE_BASE = (-0.56, 0.0)  # the Panda's base (x, y) in robosuite's table arena


# -- objects ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Item:
    """A graspable object: its key in `PrivilegedState.objects`, its name in words, its shape.

    kind "box": a cube of half size `half`; "cylinder": radius `radius`, half height `half`.
    """

    key: str
    label: str
    kind: str
    half: float
    radius: float = 0.0

    def pose(self, state: PrivilegedState) -> ObjectPose:
        return state.objects[self.key]

    def upright(self, pose: ObjectPose) -> bool:
        return self.kind == "box" or quat_to_mat(pose.quat)[2, 2] > 0.7

    def rest_half_height(self, pose: ObjectPose) -> float:
        """Height of the object's centre above the surface it rests on."""
        return self.half if self.upright(pose) else self.radius

    def width(self, pose: ObjectPose) -> float:
        """Width between the fingers once grasped (for telling a missed grasp)."""
        return 2 * self.half if self.kind == "box" else 2 * self.radius


def _box_gap(point: np.ndarray, item: Item, pose: ObjectPose) -> float:
    """Horizontal distance from `point` (xy) to the footprint of a box lying flat."""
    local = rot_z(-box_yaw(pose.quat))[:2, :2] @ (point - pose.pos[:2])
    return float(np.linalg.norm(np.maximum(np.abs(local) - item.half, 0.0)))


def grasp_yaw(
    state: PrivilegedState,
    item: Item,
    neighbours: tuple[Item, ...],
    robot_base: tuple[float, float] | None,
) -> float:
    """The gripper yaw for grasping `item`, chosen among its symmetric equivalents.

    Cost: the turn from the current yaw, plus a penalty where an open finger would come down on
    a neighbour, plus (where the hand will lean, see `reach_tilt`) a penalty for closing along
    the lean, which would tilt the pads against the faces.
    """
    pose = item.pose(state)
    current = gripper_yaw(state.eef_quat)
    if item.kind == "cylinder":
        if item.upright(pose):  # any yaw grips an upright cylinder: keep the current one
            return choose_yaw(current, 2 * math.pi, current)
        # Lying: the fingers close across it, so the gripper's x follows its axis.
        axis = quat_to_mat(pose.quat)[:, 2]
        return choose_yaw(math.atan2(axis[1], axis[0]), math.pi, current)

    base = choose_yaw(box_yaw(pose.quat), math.pi / 2, current)
    candidates = [base + k * math.pi / 2 for k in range(-3, 4)]
    candidates = [c for c in candidates if YAW_MIN <= c <= YAW_MAX] or [base]
    lean, tangent = 0.0, np.zeros(2)
    if robot_base is not None:
        radial = pose.pos[:2] - np.asarray(robot_base)
        reach = float(np.linalg.norm(radial))
        lean = float(np.clip((reach - TILT_FROM) / (TILT_FULL - TILT_FROM), 0.0, 1.0))
        tangent = np.array([-radial[1], radial[0]]) / reach

    def cost(yaw: float) -> float:
        closing = np.array([-math.sin(yaw), math.cos(yaw)])
        total = abs(yaw - current) + 1.2 * lean * (1.0 - abs(float(closing @ tangent)))
        for side in (-1.0, 1.0):
            finger = pose.pos[:2] + side * FINGER_REACH * closing
            for other in neighbours:
                total += 150.0 * max(0.0, FINGER_CLEARANCE - _box_gap(finger, other, other.pose(state)))
        return total

    return min(candidates, key=cost)


def on_top(top: ObjectPose, bottom: ObjectPose, dz: float, xy_tol: float = 0.02) -> bool:
    """`top` rests on `bottom` (centres `dz` apart vertically, roughly aligned)."""
    xy = float(np.linalg.norm(top.pos[:2] - bottom.pos[:2]))
    return xy < xy_tol and abs(top.pos[2] - bottom.pos[2] - dz) < 0.012


# -- building blocks ----------------------------------------------------------------------------
def grasp(
    state: PrivilegedState,
    item: Item,
    safe_z: float,
    neighbours: tuple[Item, ...] = (),
    robot_base: tuple[float, float] | None = None,
) -> Plan:
    """Grasp `item` at its centre, the fingers across two faces (or across a cylinder)."""
    pose = item.pose(state)
    yaw = grasp_yaw(state, item, neighbours, robot_base)
    tolerance = CUBE if item.kind == "box" and item.half <= 0.025 else PRECISE
    return grasp_at(state, pose.pos, yaw, item.width(pose), f"grasp {item.label}", safe_z, tolerance)


def carry(
    state: PrivilegedState,
    item: Item,
    place: np.ndarray,
    travel_z: float,
    texts: tuple[str, str, str, str],
) -> Plan:
    """Carry the held `item` so its centre comes to rest at `place`; open once it is there.

    `travel_z`: the height of the object's centre while it travels. `texts`: subgoals of the
    lift, carry, place and release phases. The gripper keeps its current yaw.
    """
    pose = item.pose(state)
    lift_text, carry_text, place_text, release_text = texts
    yaw = gripper_yaw(state.eef_quat)
    offset = pose.pos - state.eef_pos  # the object in the hand, as it sits now
    xy_err = float(np.linalg.norm(place[:2] - pose.pos[:2]))

    if xy_err < 0.008 and pose.pos[2] - place[2] < RELEASE_DZ:
        return Phase("release", release_text), Command(state.eef_pos.copy(), yaw, OPEN)
    if xy_err > 0.02:
        goal = np.array([place[0], place[1], travel_z]) - offset
        if pose.pos[2] < travel_z - 0.03:
            return Phase("lift", lift_text), Command(via(state, goal, travel_z - offset[2]), yaw, CLOSE)
        return Phase("carry", carry_text), Command(goal, yaw, CLOSE)
    # Close above the spot: descend while centring; aim slightly low so it settles.
    allowed = min(travel_z - place[2], max(0.0, 8.0 * (xy_err - 0.003)))
    goal = place + np.array([0.0, 0.0, allowed - 0.004]) - offset
    return Phase("place", place_text), Command(goal, yaw, CLOSE, max_speed=0.6)


# -- experts ------------------------------------------------------------------------------------
RED = Item("cubeA", "the red cube", "box", 0.02)
GREEN = Item("cubeB", "the green cube", "box", 0.025)
BLUE = Item("cubeC", "the blue cube", "box", 0.02)
BLUE_A = Item("cubeA", "the blue cube", "box", 0.02)  # cube A under Stack's colour variant
CAN = Item("can", "the can", "cylinder", 0.04, radius=0.025)


class LiftExpert(ScriptedExpert):
    LIFT_TO = 0.10  # cube centre above the table (success needs 0.04)
    CUBE = Item("cube", "the red cube", "box", 0.021)  # robosuite draws its half size in 0.020-0.022
    robot_base = TABLE_BASE

    def __init__(self, task: str = "Lift", **kwargs) -> None:
        super().__init__(task, **kwargs)

    def _plan(self, state: PrivilegedState) -> Plan:
        pose = self.CUBE.pose(state)
        goal_z = state.table_height + self.LIFT_TO
        if not pose.grasped:
            return grasp(state, self.CUBE, state.table_height + 0.06, robot_base=self.robot_base)
        if pose.pos[2] > goal_z - 0.01:
            return DONE, hold(state, CLOSE)
        target = state.eef_pos + np.array([0.0, 0.0, goal_z - pose.pos[2]])
        return Phase("lift", "lift the red cube"), Command(target, gripper_yaw(state.eef_quat), CLOSE)


class _StackingExpert(ScriptedExpert):
    """Shared stages of Stack and StackThree: put one cube on another, put a wrong one down."""

    robot_base = TABLE_BASE
    CUBES: tuple[Item, ...] = ()

    def _others(self, item: Item) -> tuple[Item, ...]:
        return tuple(c for c in self.CUBES if c.key != item.key)

    def _put(
        self, state: PrivilegedState, item: Item, place: np.ndarray, placed: bool, verbs: tuple[str, str]
    ) -> Plan:
        """One stage: grasp `item`, carry it so its centre rests at `place`, let go, rise.

        `placed`: whether it already rests where it should; `verbs`: the carry and place texts.
        """
        pose = item.pose(state)
        others = self._others(item)
        tops = [o.pose(state).pos[2] + o.half for o in others]
        clear_z = max(tops + [state.table_height]) + TRAVEL_MARGIN  # highest obstacle, plus margin
        if placed and not pose.grasped:
            texts = (f"release {item.label}", f"move away from {item.label}")
            return let_go(state, pose.pos[2] + HOVER, *texts)
        if not pose.grasped:
            return grasp(state, item, clear_z + 0.03, others, self.robot_base)
        travel_z = max(clear_z, place[2] - item.half + TRAVEL_MARGIN) + item.half
        texts = (f"lift {item.label}", verbs[0], verbs[1], f"release {item.label}")
        return carry(state, item, place, travel_z, texts)

    def _stack_on(self, state: PrivilegedState, top: Item, bottom: Item) -> Plan:
        below = bottom.pose(state)
        place = below.pos + np.array([0.0, 0.0, bottom.half + top.half])
        placed = on_top(top.pose(state), below, bottom.half + top.half)
        verbs = (f"move {top.label} above {bottom.label}", f"place {top.label} on {bottom.label}")
        return self._put(state, top, place, placed, verbs)

    def _put_down(self, state: PrivilegedState, item: Item) -> Plan:
        """Set a wrongly held cube down on the table where it is."""
        pose = item.pose(state)
        place = np.array([pose.pos[0], pose.pos[1], state.table_height + item.half])
        placed = pose.pos[2] < place[2] + 0.01
        return self._put(state, item, place, placed, (f"put down {item.label}", f"put down {item.label}"))


class StackExpert(_StackingExpert):
    """Red cube (A) onto the green cube (B)."""

    CUBES = (RED, GREEN)

    def _plan(self, state: PrivilegedState) -> Plan:
        top = BLUE_A if state.variant == "color" else RED  # the colour disruption: cube A is blue
        a, b = top.pose(state), GREEN.pose(state)
        if state.success and not a.grasped and gripper_open(state):
            return finished(state, a.pos[2] + HOVER)
        if b.grasped and not a.grasped:  # holding the wrong cube
            return self._put_down(state, GREEN)
        return self._stack_on(state, top, GREEN)


class StackThreeExpert(_StackingExpert):
    """Red (A) onto green (B), then blue (C) onto red."""

    CUBES = (RED, GREEN, BLUE)

    def _plan(self, state: PrivilegedState) -> Plan:
        a, b, c = RED.pose(state), GREEN.pose(state), BLUE.pose(state)
        if state.success and gripper_open(state):
            return finished(state, c.pos[2] + HOVER)
        if b.grasped:
            return self._put_down(state, GREEN)
        red_done = on_top(a, b, GREEN.half + RED.half) and not a.grasped
        if not red_done:
            if c.grasped:
                return self._put_down(state, BLUE)
            return self._stack_on(state, RED, GREEN)
        near_red = float(np.linalg.norm(state.eef_pos - a.pos)) < 0.05
        if near_red and not c.grasped and not on_top(c, a, RED.half + BLUE.half):
            # Just let go of the red cube: finish opening and rise before going for the blue one.
            return let_go(state, a.pos[2] + HOVER, "release the red cube", "move away from the red cube")
        return self._stack_on(state, BLUE, RED)


class PickPlaceCanExpert(ScriptedExpert):
    """The can from the left bin into its quadrant of the right bin."""

    FLOOR = 0.02  # bin floor above the bin's reference point
    WALL = 0.10  # bin wall top above the bin's reference point
    QUADRANT = (0.39 / 2, 0.49 / 2)  # quadrant size (x, y): a quarter of the bin arena table
    DROP = 0.012  # release the can this far above the floor
    # The quadrant's centre is at the edge of the Panda's reach; aim for its inner corner
    # (toward the robot), keeping the can clear of the bin's dividers.
    AIM = (-0.045, -0.065)

    def in_bin(self, state: PrivilegedState) -> bool:
        can, target = CAN.pose(state), state.targets["bin"]
        margin = np.array(self.QUADRANT) / 2 - 0.03
        inside = np.all(np.abs(can.pos[:2] - target[:2]) < margin)
        return bool(inside and can.pos[2] < target[2] + self.WALL)

    def _plan(self, state: PrivilegedState) -> Plan:
        can, target = CAN.pose(state), state.targets["bin"]
        wall_top = target[2] + self.WALL
        if state.success and gripper_open(state):
            return finished(state, wall_top + 0.08)
        if self.in_bin(state) and not can.grasped:
            return let_go(state, wall_top + 0.08, "release the can", "move away from the can")
        if not can.grasped:
            return grasp(state, CAN, wall_top + 0.03)
        if self.in_bin(state) and can.pos[2] < wall_top - 0.02:
            # Low inside the quadrant: let it drop the last centimetres (a lying can may be held
            # too long to reach the floor between the dividers).
            return Phase("release", "release the can"), hold(state, OPEN)
        floor = target[2] + self.FLOOR
        place_z = floor + CAN.rest_half_height(can) + self.DROP
        place = np.array([target[0] + self.AIM[0], target[1] + self.AIM[1], place_z])
        travel_z = wall_top + TRAVEL_MARGIN + CAN.half + 0.01  # a held can may hang tilted
        texts = ("lift the can", "move the can to its bin", "place the can in the bin", "release the can")
        return carry(state, CAN, place, travel_z, texts)


PICK_PLACE_EXPERTS: dict[str, Callable[..., ScriptedExpert]] = {
    "Lift": LiftExpert,
    "Stack_D0": lambda **kw: StackExpert("Stack_D0", **kw),
    "Stack_D1": lambda **kw: StackExpert("Stack_D1", **kw),
    "StackThree_D0": lambda **kw: StackThreeExpert("StackThree_D0", **kw),
    "StackThree_D1": lambda **kw: StackThreeExpert("StackThree_D1", **kw),
    "PickPlaceCan": lambda **kw: PickPlaceCanExpert("PickPlaceCan", **kw),
}
