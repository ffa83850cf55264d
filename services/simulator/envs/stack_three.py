"""StackThree: stack cube A (red) on cube B (green), then cube C (blue) on cube A.

Written from robosuite's Stack: same arena and cube sizes, one more cube. Success: A touches B,
C touches A, both lifted off the table, and the gripper holds neither.

Placement: the cubes anywhere in +/- HALF_RANGE (m) around the table centre, any yaw:
StackThree_D0 0.10 (StackThree's own), StackThree_D1 0.20.
"""

from __future__ import annotations

import numpy as np
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.environments.manipulation.stack import Stack
from robosuite.models.arenas import TableArena
from robosuite.models.objects import BoxObject
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.mjcf_utils import CustomMaterial
from robosuite.utils.placement_samplers import UniformRandomSampler

_CUBES = (  # name, half size, rgba, texture
    ("cubeA", 0.02, (1, 0, 0, 1), "WoodRed"),
    ("cubeB", 0.025, (0, 1, 0, 1), "WoodGreen"),
    ("cubeC", 0.02, (0, 0, 1, 1), "WoodBlue"),
)


def make_cube(name: str, half: float, rgba: tuple, texture: str) -> BoxObject:
    material = CustomMaterial(
        texture=texture,
        tex_name=f"{name}_tex",
        mat_name=f"{name}_mat",
        tex_attrib={"type": "cube"},
        mat_attrib={"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"},
    )
    return BoxObject(name=name, size_min=[half] * 3, size_max=[half] * 3, rgba=list(rgba), material=material)


def cube_sampler(half_range: float, rng: np.random.Generator, z_offset: float = 0.01) -> UniformRandomSampler:
    """Cubes anywhere in +/- half_range (m) around the table centre, any z-rotation (the env's
    `_load_model` adds the objects)."""
    return UniformRandomSampler(
        name="ObjectSampler",
        x_range=[-half_range, half_range],
        y_range=[-half_range, half_range],
        rotation=None,
        ensure_object_boundary_in_range=False,
        ensure_valid_placement=True,
        reference_pos=np.array((0, 0, 0.8)),
        z_offset=z_offset,
        rng=rng,
    )


def load_cube_scene(env: Stack, specs, half_range: float = 0.10) -> list[BoxObject]:
    """Stack's table arena with the cubes of `specs` (name, half size, rgba, texture), placed by
    the env's placement sampler (a `cube_sampler(half_range)` if it has none)."""
    ManipulationEnv._load_model(env)
    xpos = env.robots[0].robot_model.base_xpos_offset["table"](env.table_full_size[0])
    env.robots[0].robot_model.set_base_xpos(xpos)
    arena = TableArena(
        table_full_size=env.table_full_size,
        table_friction=env.table_friction,
        table_offset=env.table_offset,
    )
    arena.set_origin([0, 0, 0])
    cubes = [make_cube(*spec) for spec in specs]
    if env.placement_initializer is None:
        env.placement_initializer = cube_sampler(half_range, env.rng)
    env.placement_initializer.reset()
    env.placement_initializer.add_objects(cubes)
    env.model = ManipulationTask(
        mujoco_arena=arena,
        mujoco_robots=[robot.robot_model for robot in env.robots],
        mujoco_objects=cubes,
    )
    return cubes


class StackThree(Stack):
    """Three-cube stacking on robosuite's table arena, cubes in +/- HALF_RANGE."""

    HALF_RANGE = 0.10

    def _load_model(self) -> None:
        self.cubeA, self.cubeB, self.cubeC = load_cube_scene(self, _CUBES, self.HALF_RANGE)

    def _setup_references(self) -> None:
        super()._setup_references()
        self.cubeC_body_id = self.sim.model.body_name2id(self.cubeC.root_body)

    def _stacked(self, top, bottom, top_body_id: int) -> bool:
        lifted = self.sim.data.body_xpos[top_body_id][2] > self.table_offset[2] + 0.04
        held = self._check_grasp(gripper=self.robots[0].gripper, object_geoms=top)
        return bool(lifted and not held and self.check_contact(top, bottom))

    def _check_success(self) -> bool:
        return self._stacked(self.cubeA, self.cubeB, self.cubeA_body_id) and self._stacked(
            self.cubeC, self.cubeA, self.cubeC_body_id
        )

    def reward(self, action=None) -> float:
        return 1.0 if self._check_success() else 0.0

    def staged_rewards(self):  # Stack's shaped reward does not describe this task
        raise NotImplementedError("StackThree uses a sparse reward only")


class StackThree_D0(StackThree):  # robosuite registers it by class name (MimicGen's task name)
    """StackThree, cubes in +/- 0.10 m."""


class StackThree_D1(StackThree):
    """StackThree, cubes in +/- 0.20 m."""

    HALF_RANGE = 0.20
