"""The task registry: names, MPM task text, horizons, initial distributions and variants.

D0 / D1 follow MimicGen's meaning: D0 a narrow initial distribution, D1 a broad one.
Every task uses the Panda with the OSC_POSE composite controller at 20 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

CONTROL_FREQ = 20


@dataclass(frozen=True)
class Variant:
    """A disruption of a task (the paper's generalisation experiment)."""

    name: str
    description: str  # the task text under this variant
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # on top of the task's own
    env_name: str | None = None  # a different environment class (None: the task's)


@dataclass(frozen=True)
class TaskSpec:
    name: str
    description: str
    horizon: int
    env_name: str  # robosuite registry name, or one of ours
    objects: dict[str, str]  # short name -> MuJoCo object name, for privileged state
    placement: Callable[[], Any] | None = None  # builds the placement sampler (None: env default)
    variants: dict[str, Variant] = field(default_factory=dict)
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # extra robosuite.make arguments

    def text(self, variant: str | None = None) -> str:
        return self.variants[variant].description if variant else self.description

    def environment(self, variant: str | None = None) -> tuple[str, dict[str, Any]]:
        """(environment name, its extra arguments) under `variant`."""
        kwargs = dict(self.env_kwargs)
        if not variant:
            return self.env_name, kwargs
        chosen = self.variants[variant]
        kwargs.update(chosen.env_kwargs)
        return chosen.env_name or self.env_name, kwargs


def _uniform(half_range: float, z_offset: float = 0.01) -> Callable[[], Any]:
    """Cubes anywhere in +/- half_range (m) around the table centre, any z-rotation."""

    def build():
        from robosuite.utils.placement_samplers import UniformRandomSampler

        return UniformRandomSampler(
            name="ObjectSampler",
            x_range=[-half_range, half_range],
            y_range=[-half_range, half_range],
            rotation=None,
            ensure_object_boundary_in_range=False,
            ensure_valid_placement=True,
            reference_pos=np.array((0, 0, 0.8)),
            z_offset=z_offset,
        )

    return build


_TWO = {"cubeA": "cubeA", "cubeB": "cubeB"}
_THREE = {**_TWO, "cubeC": "cubeC"}
_STACK = "stack the red cube on the green cube"
_STACK_BLUE = "stack the blue cube on the green cube"  # the colour disruption of Stack_D0
_STACK_THREE = "stack the red cube on the green cube, then the blue cube on the red cube"
_COFFEE = "put the coffee pod into the coffee machine and close the lid"
_COFFEE_OBJECTS = {"pod": "pod", "machine": "coffee_machine"}
# Regions (x_min, x_max, y_min, y_max) on the table, metres from its centre; the robot is at -x.
_MACHINE_FIXED = (-0.02, -0.02, 0.12, 0.12)
_MACHINE_WIDE = (-0.10, 0.04, 0.06, 0.20)
_COFFEE_D0 = {"machine_region": _MACHINE_FIXED, "pod_region": (-0.08, -0.02, -0.16, -0.10)}
_THREADING = "pick up the needle and thread it through the ring of the tripod"
_ASSEMBLY = "insert the red piece into the base, then the blue piece into the red piece"
_ASSEMBLY_OBJECTS = {"base": "base", "piece1": "piece1", "piece2": "piece2"}
_QUARTER = (-math.pi / 4, math.pi / 4)  # any yaw, for square parts
_ASSEMBLY_D1 = {
    "base_region": (-0.10, 0.06, -0.12, 0.12),
    "base_yaw_range": _QUARTER,
    "piece1_region": (-0.18, 0.10, -0.22, 0.22),
    "piece2_region": (-0.18, 0.10, -0.22, 0.22),
}
# The pod stays >= 14 cm to the machine's right: the hand, ~20 cm wide along its fingers, then
# never comes down on the open lid while grasping the pod.
_COFFEE_D1 = {"machine_region": _MACHINE_WIDE, "pod_region": (-0.16, 0.06, -0.22, -0.08)}

TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec("Lift", "lift the red cube", 400, "Lift", {"cube": "cube"}),
        TaskSpec(
            "Stack_D0", _STACK, 400, "Stack", _TWO, _uniform(0.08),
            variants={"color": Variant("color", _STACK_BLUE, {"cube_a_color": "blue"}, env_name="StackRecoloured")},
        ),
        TaskSpec("Stack_D1", _STACK, 400, "Stack", _TWO, _uniform(0.20)),
        TaskSpec("StackThree_D0", _STACK_THREE, 500, "StackThree", _THREE, _uniform(0.10)),
        TaskSpec("StackThree_D1", _STACK_THREE, 500, "StackThree", _THREE, _uniform(0.20)),
        TaskSpec("PickPlaceCan", "pick up the can and place it in its bin", 400, "PickPlaceCan", {"can": "Can"}),
        TaskSpec("NutAssemblySquare", "fit the square nut onto the square peg", 500, "NutAssemblySquare", {"nut": "SquareNut"}),
        TaskSpec(
            "Coffee_D0", _COFFEE, 400, "Coffee", _COFFEE_OBJECTS, env_kwargs=_COFFEE_D0,
            # The position disruption: the machine anywhere in a rectangle, not at its fixed spot.
            variants={"position": Variant("position", _COFFEE, {"machine_region": _MACHINE_WIDE})},
        ),
        TaskSpec("Coffee_D1", _COFFEE, 400, "Coffee", _COFFEE_OBJECTS, env_kwargs=_COFFEE_D1),
        TaskSpec("Threading_D0", _THREADING, 400, "Threading", {"needle": "needle", "tripod": "tripod"}),
        TaskSpec("ThreePieceAssembly_D0", _ASSEMBLY, 500, "ThreePieceAssembly", _ASSEMBLY_OBJECTS),
        TaskSpec("ThreePieceAssembly_D1", _ASSEMBLY, 500, "ThreePieceAssembly", _ASSEMBLY_OBJECTS, env_kwargs=_ASSEMBLY_D1),
    )
}


class UnknownTaskError(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


def get_task(name: str, variant: str | None = None) -> TaskSpec:
    """The spec of a task; a clear error names the unknown task or variant."""
    if name not in TASKS:
        raise UnknownTaskError(f"unknown task {name!r}; known: {', '.join(TASKS)}")
    spec = TASKS[name]
    if variant is not None and variant not in spec.variants:
        known = ", ".join(spec.variants) or "none"
        raise UnknownTaskError(f"task {name!r} has no variant {variant!r}; its variants: {known}")
    return spec
