"""Shared pieces of the scripted experts: the interface, pose and yaw helpers, and `servo`.

Conventions (robosuite 1.5 Panda, OSC_POSE, 20 Hz): an action is 7-D in [-1, 1]; xyz is a
position delta (1.0 = 0.05 m) and the next three an axis-angle delta (1.0 = 0.5 rad), both in the
world frame; the last entry drives the gripper (-1 open, +1 close). Quaternions are xyzw.

The gripper "points down" when its rotation is Rz(yaw) @ diag(1, -1, -1); its fingers then close
along the world direction (-sin yaw, cos yaw), i.e. along the gripper's local y axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from services.simulator.environment import PrivilegedState

POS_SCALE = 0.05  # metres per unit of position action
ROT_SCALE = 0.5  # radians per unit of rotation action
OPEN, CLOSE = -1.0, 1.0

GRIPPER_OPEN_WIDTH = 0.07  # finger separation (m) above which the gripper counts as open
# Gripper yaws the Panda reaches comfortably. Roughly yaw = q1 - (q7 - 0.8) (q1: base joint,
# q7: wrist, limits +-2.9), so the wrist has more room on the positive side; with q1 up to ~0.6
# (objects to the left), yaws below ~-1.5 can put q7 on its limit.
YAW_MIN, YAW_MAX = -1.5, 2.5

_DOWN = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Phase:
    name: str  # short id: "approach", "grasp", "lift", "carry", "place", "release", "retreat", "done"
    subgoal: str  # the sub-task in words, e.g. "grasp the red cube"


@dataclass(frozen=True)
class Command:
    """Where the gripper should go next: a pose target (pointing down, turned by `yaw`)."""

    pos: np.ndarray  # (3,) grip site target, world frame
    yaw: float  # gripper yaw target (rad)
    gripper: float  # OPEN or CLOSE
    max_speed: float = 1.0  # cap on the position action's norm


Plan = tuple[Phase, Command]  # what an expert decided: the phase it is in, and where to go


@runtime_checkable
class Expert(Protocol):
    task: str

    def phase(self, state: PrivilegedState) -> Phase: ...

    def act(self, state: PrivilegedState) -> np.ndarray: ...


class ScriptedExpert:
    """Common plumbing of the experts: `phase` and `act` both come from one `_plan(state)`.

    `_plan` must depend on the state alone, so the two always agree and any state is a valid
    starting point. `noise` (std, in action units) perturbs the arm part of `act` only.
    `robot_base`: the arm's base (x, y) in the world, for the tilt near the edge of its reach
    (see `reach_tilt`); None keeps the gripper pointing straight down.
    """

    task: str
    robot_base: tuple[float, float] | None = None

    def __init__(self, task: str, noise: float = 0.0, rng: np.random.Generator | None = None) -> None:
        self.task = task
        self.noise = float(noise)
        self.rng = rng if rng is not None else np.random.default_rng(0)

    def _plan(self, state: PrivilegedState) -> Plan:
        raise NotImplementedError

    def phase(self, state: PrivilegedState) -> Phase:
        return self._plan(state)[0]

    def act(self, state: PrivilegedState) -> np.ndarray:
        action = servo(state, self._plan(state)[1], robot_base=self.robot_base)
        if self.noise > 0:  # exploration noise on the arm only; the gripper command stays clean
            action[:6] += self.rng.normal(0.0, self.noise, 6)
        return np.clip(action, -1.0, 1.0)


# -- rotations ----------------------------------------------------------------------------------
def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of an xyzw quaternion (normalised here)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / max(float(np.linalg.norm(q)), 1e-12)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotvec_of(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (robust near pi: goes through a quaternion)."""
    trace = float(np.trace(r))
    # Shepperd's method: pick the largest of w, x, y, z to divide by.
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    v = np.array([x, y, z])
    sin_half = float(np.linalg.norm(v))
    if sin_half < 1e-12:
        return np.zeros(3)
    return v / sin_half * 2.0 * math.atan2(sin_half, w)


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def down_rotation(yaw: float) -> np.ndarray:
    """The gripper pointing straight down, turned by `yaw` about world z."""
    return rot_z(yaw) @ _DOWN


def wrap(angle: float) -> float:
    """An angle in [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def gripper_yaw(eef_quat: np.ndarray) -> float:
    """Yaw of the gripper: direction of its local x axis in the world xy plane."""
    r = quat_to_mat(eef_quat)
    return math.atan2(r[1, 0], r[0, 0])


def box_yaw(quat: np.ndarray) -> float:
    """Yaw of a box resting on any face, modulo 90 degrees: a horizontal edge's direction."""
    r = quat_to_mat(quat)
    up = int(np.argmax(np.abs(r[2])))  # the local axis closest to vertical
    horizontal = r[:, (up + 1) % 3]
    return math.atan2(horizontal[1], horizontal[0])


def choose_yaw(base: float, period: float, current: float) -> float:
    """The yaw equivalent to `base` (mod `period`) closest to `current`, within the wrist's range.

    Staying close to the current yaw keeps rotations under half a period; the range keeps the
    wrist away from its joint limit when several turns add up (e.g. grasp, then re-orient a nut).
    """
    k0 = math.floor((current - base) / period)
    candidates = [base + k * period for k in range(k0 - 3, k0 + 5)]
    inside = [c for c in candidates if YAW_MIN <= c <= YAW_MAX] or candidates
    return min(inside, key=lambda c: abs(c - current))


def yaw_error(target: float, current: float) -> float:
    return wrap(target - current)


def gripper_width(state: PrivilegedState) -> float:
    return float(state.gripper_qpos[0] - state.gripper_qpos[1])


def gripper_open(state: PrivilegedState) -> bool:
    return gripper_width(state) > GRIPPER_OPEN_WIDTH


# -- control ------------------------------------------------------------------------------------
def _limit(v: np.ndarray, max_norm: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (max_norm / n) if n > max_norm else v


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula: rotation by `angle` about the unit vector along `axis`."""
    a = np.asarray(axis, dtype=np.float64) / float(np.linalg.norm(axis))
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


# Near the edge of its reach, with the hand vertical, the Panda's OSC drives the elbow straight
# (against its joint limit) when lifting, and then cannot move back: a singular trap seen with
# cubes more than ~0.75 m from the base. Leaning the hand back toward the base (fingertips
# pointing a little outward) brings the wrist ~5 cm closer and keeps the elbow bent.
TILT_FROM, TILT_FULL, TILT_MAX = 0.66, 0.78, 0.35  # reach (m) where the lean starts / is full; rad


def reach_tilt(eef_pos: np.ndarray, robot_base: tuple[float, float]) -> np.ndarray:
    """The lean (a rotation matrix, applied on top of pointing down) at this gripper position."""
    radial = np.array([eef_pos[0] - robot_base[0], eef_pos[1] - robot_base[1], 0.0])
    reach = float(np.linalg.norm(radial))
    angle = TILT_MAX * float(np.clip((reach - TILT_FROM) / (TILT_FULL - TILT_FROM), 0.0, 1.0))
    if angle == 0.0:
        return np.eye(3)
    # Turning about (radial x up) carries the downward approach axis outward, away from the base.
    return rotation_about(np.cross(radial / reach, [0.0, 0.0, 1.0]), angle)


def servo(
    state: PrivilegedState,
    command: Command,
    *,
    robot_base: tuple[float, float] | None = None,
    pos_gain: float = 2.0,
    rot_gain: float = 1.5,
) -> np.ndarray:
    """The action moving the gripper toward `command`'s pose.

    Proportional on the error, the vector (not each axis) limited to the command's max_speed, so
    the direction of motion is kept when clipping. A gain of 2 reaches a target ~0.2 m away in
    ~20 steps without overshoot under robosuite's OSC (kp 150, critically damped).
    """
    pos_err = np.asarray(command.pos, dtype=np.float64) - state.eef_pos
    target = down_rotation(command.yaw)
    if robot_base is not None:
        target = reach_tilt(state.eef_pos, robot_base) @ target
    rot_err = rotvec_of(target @ quat_to_mat(state.eef_quat).T)
    action = np.zeros(7)
    action[:3] = _limit(pos_gain * pos_err / POS_SCALE, command.max_speed)
    action[3:6] = _limit(rot_gain * rot_err / ROT_SCALE, 1.0)
    action[6] = command.gripper
    return np.clip(action, -1.0, 1.0)
