"""Stack_D0 / Stack_D1: robosuite's Stack with our two initial distributions, and cube A's colour.

Everything is robosuite's Stack (table, cube sizes, materials, success) except:

    placement     cubes anywhere in +/- HALF_RANGE (m) around the table centre, any yaw:
                  D0 0.08 (robosuite's own default), D1 0.20.
    cube_a_color  "red" (robosuite's) or "blue": the paper's colour disruption
                  (`Stack_D0 --variant color`): a policy that learnt "the red one" meets a blue
                  one. Only the colour changes, so the same seed places the same cubes.

`StackRecoloured` is the class files collected before the per-task classes named
(`env_name: "StackRecoloured"`, `cube_a_color: "blue"`); it is Stack_D0 with a blue default.
"""

from __future__ import annotations

from robosuite.environments.manipulation.stack import Stack

from services.simulator.envs.stack_three import cube_sampler, load_cube_scene

COLOURS = {  # name -> (rgba, robosuite texture)
    "red": ((1, 0, 0, 1), "WoodRed"),
    "blue": ((0, 0, 1, 1), "WoodBlue"),
}


class Stack_D0(Stack):  # robosuite registers it by class name (MimicGen's task name)
    """robosuite's Stack, cubes in +/- 0.08 m, cube A (the one to move) in `cube_a_color`."""

    HALF_RANGE = 0.08

    def __init__(self, robots, cube_a_color: str = "red", **kwargs) -> None:
        if cube_a_color not in COLOURS:
            raise ValueError(f"cube_a_color must be one of {sorted(COLOURS)}, got {cube_a_color!r}")
        self.cube_a_color = cube_a_color
        super().__init__(robots, **kwargs)

    def _load_model(self) -> None:
        if self.placement_initializer is None:  # ours; Stack adds the cubes to it
            self.placement_initializer = cube_sampler(self.HALF_RANGE, self.rng)
        if self.cube_a_color == "red":
            super()._load_model()  # robosuite's own model, materials and all
            return
        rgba, texture = COLOURS[self.cube_a_color]
        specs = (("cubeA", 0.02, rgba, texture), ("cubeB", 0.025, (0, 1, 0, 1), "WoodGreen"))
        self.cubeA, self.cubeB = load_cube_scene(self, specs)


class Stack_D1(Stack_D0):
    """Stack_D0 with the cubes anywhere in +/- 0.20 m."""

    HALF_RANGE = 0.20


class StackRecoloured(Stack_D0):
    """Old files' name for Stack_D0 with cube A blue (kept so that they still rebuild)."""

    def __init__(self, robots, cube_a_color: str = "blue", **kwargs) -> None:
        super().__init__(robots, cube_a_color=cube_a_color, **kwargs)
