"""Stack with cube A recoloured: the paper's colour disruption (`Stack_D0 --variant color`).

Everything else is robosuite's Stack (sizes, placement, success): only the colour of the cube
to pick changes, so a policy that learnt "the red one" meets a blue one.
"""

from __future__ import annotations

from robosuite.environments.manipulation.stack import Stack

from services.simulator.envs.stack_three import load_cube_scene

COLOURS = {  # name -> (rgba, robosuite texture)
    "red": ((1, 0, 0, 1), "WoodRed"),
    "blue": ((0, 0, 1, 1), "WoodBlue"),
}


class StackRecoloured(Stack):
    """robosuite's Stack, cube A (the one to move) in `cube_a_color` instead of red."""

    def __init__(self, robots, cube_a_color: str = "blue", **kwargs) -> None:
        if cube_a_color not in COLOURS:
            raise ValueError(f"cube_a_color must be one of {sorted(COLOURS)}, got {cube_a_color!r}")
        self.cube_a_color = cube_a_color
        super().__init__(robots, **kwargs)

    def _load_model(self) -> None:
        rgba, texture = COLOURS[self.cube_a_color]
        specs = (("cubeA", 0.02, rgba, texture), ("cubeB", 0.025, (0, 1, 0, 1), "WoodGreen"))
        self.cubeA, self.cubeB = load_cube_scene(self, specs)
