"""A base for our table-top tasks: robosuite's table arena, a Panda, objects placed by the env.

Written from robosuite's Stack (same table, same robot placement). What differs: each task lists
its objects in `_make_objects`, and places them itself in `_place_objects` from `self.rng` (which
TaskEnv seeds per episode). Fixtures that must stay put (a coffee machine, a tripod) carry x/y
slide joints with heavy damping instead of being static bodies: their placement is then part of
`qpos`, so a recorded simulator state (robomimic's `states`) restores it exactly.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.objects import MujocoObject
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.mjcf_utils import CustomMaterial

Region = tuple[float, float, float, float]  # x_min, x_max, y_min, y_max (m, table frame)

# A fixture's root joints: slide along x and y, damped so hard that the robot cannot push it
# noticeably within an episode (and frictionloss so that small forces do not move it at all).
_STIFF = {"damping": "5000", "frictionloss": "500", "armature": "10"}
FIXTURE_JOINTS = [
    {"name": "slide_x", "type": "slide", "axis": "1 0 0", **_STIFF},
    {"name": "slide_y", "type": "slide", "axis": "0 1 0", **_STIFF},
]
FIXTURE_YAW_JOINT = {"name": "yaw", "type": "hinge", "axis": "0 0 1", **_STIFF}  # for turnable fixtures


def fixture_joints(turnable: bool = False) -> list[dict]:
    """Fresh joint specs for a fixture's root (robosuite edits the dicts it is given)."""
    return [dict(j) for j in FIXTURE_JOINTS] + ([dict(FIXTURE_YAW_JOINT)] if turnable else [])


def material(name: str, texture: str) -> CustomMaterial:
    return CustomMaterial(
        texture=texture,
        tex_name=f"{name}_tex",
        mat_name=f"{name}_mat",
        tex_attrib={"type": "cube"},
        mat_attrib={"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"},
    )


def uniform_in(rng: np.random.Generator, region: Region) -> np.ndarray:
    return np.array([rng.uniform(region[0], region[1]), rng.uniform(region[2], region[3])])


def yaw_quat_wxyz(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def sample_apart(
    rng: np.random.Generator,
    regions: Sequence[Region],
    radii: Sequence[float],
    fixed: Sequence[tuple[np.ndarray, float]] = (),
    tries: int = 200,
) -> list[np.ndarray]:
    """One xy point per region, discs of the given radii not overlapping (nor the `fixed` ones).

    Rejection sampling of the whole set; after `tries` the last draw is returned (the regions of
    our tasks leave plenty of room, so that never happens in practice).
    """
    points: list[np.ndarray] = []
    for _ in range(tries):
        points = [uniform_in(rng, r) for r in regions]
        discs = list(fixed) + list(zip(points, radii))
        if all(
            np.linalg.norm(discs[i][0] - discs[j][0]) > discs[i][1] + discs[j][1]
            for i in range(len(discs))
            for j in range(i + 1, len(discs))
        ):
            break
    return points


class TabletopEnv(ManipulationEnv):
    """Table arena + one Panda; subclasses supply objects, placement and success."""

    def __init__(
        self,
        robots,
        table_full_size=(0.8, 0.8, 0.05),
        table_friction=(1.0, 5e-3, 1e-4),
        use_object_obs=False,
        reward_scale=1.0,
        reward_shaping=False,
        placement_initializer=None,
        **kwargs,
    ) -> None:
        self.table_full_size = table_full_size
        self.table_friction = table_friction
        self.table_offset = np.array((0, 0, 0.8))
        self.reward_scale = reward_scale
        self.reward_shaping = reward_shaping
        self.use_object_obs = use_object_obs
        if placement_initializer is not None:
            raise ValueError(f"{type(self).__name__} places its objects itself; placement_initializer must be None")
        self.placement_initializer = None
        super().__init__(robots=robots, **kwargs)

    # -- subclass hooks -------------------------------------------------------------------------
    def _make_objects(self) -> list[MujocoObject]:
        raise NotImplementedError

    def _place_objects(self) -> None:
        """Set the objects' joints for a new episode (called after the robot's reset)."""
        raise NotImplementedError

    def task_targets(self) -> dict[str, np.ndarray]:
        """Task-specific privileged quantities (a holder centre, a hinge angle...)."""
        return {}

    # -- robosuite plumbing ---------------------------------------------------------------------
    def _load_model(self) -> None:
        super()._load_model()
        xpos = self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0])
        self.robots[0].robot_model.set_base_xpos(xpos)
        arena = TableArena(
            table_full_size=self.table_full_size,
            table_friction=self.table_friction,
            table_offset=self.table_offset,
        )
        arena.set_origin([0, 0, 0])
        self.objects = self._make_objects()
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot.robot_model for robot in self.robots],
            mujoco_objects=self.objects,
        )

    def _setup_references(self) -> None:
        super()._setup_references()
        self.body_ids = {o.name: self.sim.model.body_name2id(o.root_body) for o in self.objects}

    def _reset_internal(self) -> None:
        super()._reset_internal()
        if not self.deterministic_reset:
            self._place_objects()
            self.sim.forward()

    # -- helpers for subclasses -----------------------------------------------------------------
    def set_free_pose(self, obj: MujocoObject, xy: np.ndarray, z: float, yaw: float = 0.0) -> None:
        pose = np.concatenate([[xy[0], xy[1], z], yaw_quat_wxyz(yaw)])
        self.sim.data.set_joint_qpos(obj.joints[0], pose)

    def set_fixture_xy(self, obj: MujocoObject, xy: np.ndarray, yaw: float | None = None) -> None:
        """Place a fixture (built at the table centre, see FIXTURE_JOINTS) at `xy`, turned by
        `yaw` if it has the yaw joint."""
        self.sim.data.set_joint_qpos(obj.naming_prefix + "slide_x", float(xy[0]))
        self.sim.data.set_joint_qpos(obj.naming_prefix + "slide_y", float(xy[1]))
        if yaw is not None:
            self.sim.data.set_joint_qpos(obj.naming_prefix + "yaw", float(yaw))

    def body_pos(self, obj: MujocoObject) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.body_ids[obj.name]])

    def held(self, obj: MujocoObject) -> bool:
        return bool(self._check_grasp(gripper=self.robots[0].gripper, object_geoms=obj))

    def reward(self, action=None) -> float:
        return self.reward_scale * float(self._check_success())

    def _check_success(self) -> bool:
        raise NotImplementedError
