"""Scripted experts for the pick-and-place tasks: Lift, Stack, StackThree and PickPlaceCan.

Every call re-derives the phase from the state alone (which object is held, where the objects
are, how open the gripper is), so an expert can take over mid-episode from any state. The
building blocks, `grasp`, `carry` and `let_go`, each return a (Phase, action) plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from services.simulator.environment import ObjectPose, PrivilegedState
from services.simulator.experts.base import (
    Phase,
    box_yaw,
    choose_yaw,
    gripper_open,
    gripper_yaw,
    quat_to_mat,
    servo,
)
from services.simulator.experts.motions import CLOSE, DONE, HOVER, OPEN, Plan, grasp_at, hold, let_go, via

TRAVEL_MARGIN = 0.035  # clearance kept under a carried object while it travels
RELEASE_DZ = 0.006  # release once the carried object is this close to its resting height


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

    def grasp_yaw(self, pose: ObjectPose, current: float) -> float:
        if self.kind == "box":
            return choose_yaw(box_yaw(pose.quat), math.pi / 2, current)
        if self.upright(pose):  # any yaw grips an upright cylinder: keep the current one
            return choose_yaw(current, 2 * math.pi, current)
        # Lying cylinder: the fingers close across it, so the gripper's x follows its axis.
        axis = quat_to_mat(pose.quat)[:, 2]
        return choose_yaw(math.atan2(axis[1], axis[0]), math.pi, current)


def on_top(top: ObjectPose, bottom: ObjectPose, dz: float, xy_tol: float = 0.02) -> bool:
    """`top` rests on `bottom` (centres `dz` apart vertically, roughly aligned)."""
    xy = float(np.linalg.norm(top.pos[:2] - bottom.pos[:2]))
    return xy < xy_tol and abs(top.pos[2] - bottom.pos[2] - dz) < 0.012


# -- building blocks ----------------------------------------------------------------------------
def grasp(state: PrivilegedState, item: Item, safe_z: float) -> Plan:
    """Grasp `item` at its centre with the fingers across two faces (or across a cylinder)."""
    pose = item.pose(state)
    target_yaw = item.grasp_yaw(pose, gripper_yaw(state.eef_quat))
    return grasp_at(state, pose.pos, target_yaw, item.width(pose), f"grasp {item.label}", safe_z)


def carry(
    state: PrivilegedState,
    item: Item,
    place: np.ndarray,
    travel_z: float,
    texts: tuple[str, str, str, str],
    yaw: float | None = None,
) -> Plan:
    """Carry the held `item` so its centre comes to rest at `place`; open once it is there.

    `travel_z`: the height of the object's centre while it travels. `texts`: subgoals of the
    lift, carry, place and release phases. `yaw`: the gripper yaw to hold (default: current).
    """
    pose = item.pose(state)
    lift_text, carry_text, place_text, release_text = texts
    current = gripper_yaw(state.eef_quat)
    target_yaw = current if yaw is None else yaw
    offset = pose.pos - state.eef_pos  # the object in the hand, as it sits now
    xy_err = float(np.linalg.norm(place[:2] - pose.pos[:2]))
    height = pose.pos[2] - place[2]

    if xy_err < 0.008 and height < RELEASE_DZ:
        return Phase("release", release_text), servo(state, state.eef_pos, target_yaw, OPEN)
    if xy_err > 0.02:
        obj_target = np.array([place[0], place[1], travel_z])
        if pose.pos[2] < travel_z - 0.03:
            waypoint = via(state, obj_target - offset, travel_z - offset[2])
            return Phase("lift", lift_text), servo(state, waypoint, target_yaw, CLOSE)
        return Phase("carry", carry_text), servo(state, obj_target - offset, target_yaw, CLOSE)
    # Close above the spot: descend while centring; aim slightly low so it settles.
    allowed = min(travel_z - place[2], max(0.0, 8.0 * (xy_err - 0.003)))
    obj_target = place + np.array([0.0, 0.0, allowed - 0.004])
    return Phase("place", place_text), servo(state, obj_target - offset, target_yaw, CLOSE, max_speed=0.6)


# -- experts ------------------------------------------------------------------------------------
class _ScriptedExpert:
    """Common plumbing: `phase` and `act` both come from one `_plan(state)`."""

    task: str

    def __init__(self, task: str, noise: float = 0.0, rng: np.random.Generator | None = None) -> None:
        self.task = task
        self.noise = float(noise)
        self.rng = rng if rng is not None else np.random.default_rng(0)

    def _plan(self, state: PrivilegedState) -> Plan:
        raise NotImplementedError

    def phase(self, state: PrivilegedState) -> Phase:
        return self._plan(state)[0]

    def act(self, state: PrivilegedState) -> np.ndarray:
        action = np.asarray(self._plan(state)[1], dtype=np.float64)
        if self.noise > 0:  # exploration noise on the arm only; the gripper command stays clean
            action[:6] += self.rng.normal(0.0, self.noise, 6)
        return np.clip(action, -1.0, 1.0)


RED = Item("cubeA", "the red cube", "box", 0.02)
GREEN = Item("cubeB", "the green cube", "box", 0.025)
BLUE = Item("cubeC", "the blue cube", "box", 0.02)
CAN = Item("can", "the can", "cylinder", 0.04, radius=0.025)


class LiftExpert(_ScriptedExpert):
    LIFT_TO = 0.10  # cube centre above the table (success needs 0.04)

    def __init__(self, task: str = "Lift", **kwargs) -> None:
        super().__init__(task, **kwargs)
        self.cube = Item("cube", "the red cube", "box", 0.021)

    def _plan(self, state: PrivilegedState) -> Plan:
        pose = self.cube.pose(state)
        goal_z = state.table_height + self.LIFT_TO
        if not pose.grasped:
            return grasp(state, self.cube, state.table_height + 0.06)
        if pose.pos[2] > goal_z - 0.01:
            return DONE, hold(state, CLOSE)
        target = state.eef_pos.copy()
        target[2] += goal_z - pose.pos[2]
        return Phase("lift", "lift the red cube"), servo(state, target, gripper_yaw(state.eef_quat), CLOSE)


def _put(
    state: PrivilegedState,
    item: Item,
    base: Item | None,
    others: tuple[Item, ...],
    place: np.ndarray,
    placed: bool,
    verb: tuple[str, str],
) -> Plan:
    """One pick-and-place stage: grasp `item`, put it at `place`, let go, rise.

    `base`: the item it goes on (None: a free spot); `others`: everything it must clear;
    `placed`: whether it already rests where it should; `verb`: (carry, place) texts.
    """
    pose = item.pose(state)
    tops = [o.pose(state).pos[2] + o.half for o in others]
    clear_z = max(tops + [state.table_height]) + TRAVEL_MARGIN  # highest obstacle, plus margin
    if placed and not pose.grasped:
        return let_go(state, pose.pos[2] + HOVER, f"release {item.label}", f"move away from {item.label}")
    if not pose.grasped:
        return grasp(state, item, clear_z + 0.03)
    travel_z = max(clear_z, place[2] - item.half + TRAVEL_MARGIN) + item.half
    texts = (f"lift {item.label}", verb[0], verb[1], f"release {item.label}")
    return carry(state, item, place, travel_z, texts)


def _stack_on(state: PrivilegedState, top: Item, bottom: Item, others: tuple[Item, ...]) -> Plan:
    below = bottom.pose(state)
    place = below.pos + np.array([0.0, 0.0, bottom.half + top.half])
    placed = on_top(top.pose(state), below, bottom.half + top.half)
    texts = (f"move {top.label} above {bottom.label}", f"place {top.label} on {bottom.label}")
    return _put(state, top, bottom, others, place, placed, texts)


def _put_down(state: PrivilegedState, item: Item, others: tuple[Item, ...]) -> Plan:
    """Set a wrongly held item down on the table where it is."""
    pose = item.pose(state)
    place = np.array([pose.pos[0], pose.pos[1], state.table_height + item.half])
    placed = pose.pos[2] < place[2] + 0.01
    texts = (f"put down {item.label}", f"put down {item.label}")
    return _put(state, item, None, others, place, placed, texts)


class StackExpert(_ScriptedExpert):
    """Red cube (A) onto the green cube (B)."""

    def _plan(self, state: PrivilegedState) -> Plan:
        a, b = RED.pose(state), GREEN.pose(state)
        if state.success and not a.grasped and gripper_open(state):
            return DONE, hold(state, OPEN)
        if b.grasped and not a.grasped:  # holding the wrong cube
            return _put_down(state, GREEN, (RED,))
        return _stack_on(state, RED, GREEN, (GREEN,))


class StackThreeExpert(_ScriptedExpert):
    """Red (A) onto green (B), then blue (C) onto red."""

    def _plan(self, state: PrivilegedState) -> Plan:
        a, b, c = RED.pose(state), GREEN.pose(state), BLUE.pose(state)
        if state.success and gripper_open(state):
            return DONE, hold(state, OPEN)
        if b.grasped:
            return _put_down(state, GREEN, (RED, BLUE))
        red_done = on_top(a, b, GREEN.half + RED.half) and not a.grasped
        if not red_done:
            if c.grasped:
                return _put_down(state, BLUE, (RED, GREEN))
            return _stack_on(state, RED, GREEN, (GREEN, BLUE))
        if a.grasped:  # red sits on green but is held
            return _stack_on(state, RED, GREEN, (GREEN, BLUE))
        return _stack_on(state, BLUE, RED, (RED, GREEN))


class PickPlaceCanExpert(_ScriptedExpert):
    """The can from the left bin into its quadrant of the right bin."""

    FLOOR = 0.02  # bin floor above the bin's reference point
    WALL = 0.10  # bin wall top above the bin's reference point
    QUADRANT = (0.39 / 2, 0.49 / 2)  # quadrant size (x, y): a quarter of the bin arena table
    DROP = 0.012  # release the can this far above the floor

    def in_bin(self, state: PrivilegedState) -> bool:
        can, target = CAN.pose(state), state.targets["bin"]
        margin = np.array(self.QUADRANT) / 2 - 0.03
        inside = np.all(np.abs(can.pos[:2] - target[:2]) < margin)
        return bool(inside and can.pos[2] < target[2] + self.WALL)

    def _plan(self, state: PrivilegedState) -> Plan:
        can, target = CAN.pose(state), state.targets["bin"]
        if state.success and gripper_open(state):
            return DONE, hold(state, OPEN)
        wall_top = target[2] + self.WALL
        if self.in_bin(state) and not can.grasped:
            return let_go(state, wall_top + 0.08, "release the can", "move away from the can")
        if not can.grasped:
            return grasp(state, CAN, wall_top + 0.03)
        half = CAN.rest_half_height(can)
        place = np.array([target[0], target[1], target[2] + self.FLOOR + half + self.DROP])
        travel_z = wall_top + TRAVEL_MARGIN + CAN.half + 0.01  # a held can may hang tilted
        texts = ("lift the can", "move the can to its bin", "place the can in the bin", "release the can")
        return carry(state, CAN, place, travel_z, texts)


PICK_PLACE_EXPERTS: dict[str, Callable[..., _ScriptedExpert]] = {
    "Lift": LiftExpert,
    "Stack_D0": lambda **kw: StackExpert("Stack_D0", **kw),
    "Stack_D1": lambda **kw: StackExpert("Stack_D1", **kw),
    "StackThree_D0": lambda **kw: StackThreeExpert("StackThree_D0", **kw),
    "StackThree_D1": lambda **kw: StackThreeExpert("StackThree_D1", **kw),
    "PickPlaceCan": lambda **kw: PickPlaceCanExpert("PickPlaceCan", **kw),
}
