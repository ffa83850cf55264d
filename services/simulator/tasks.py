"""The task registry: names, MPM task text, horizons, initial distributions and variants.

D0 / D1 follow MimicGen's meaning: D0 a narrow initial distribution, D1 a broad one.
Every task uses the Panda with the OSC_POSE composite controller at 20 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

CONTROL_FREQ = 20


@dataclass(frozen=True)
class Variant:
    """A disruption of a task (the paper's generalisation experiment)."""

    name: str
    description: str  # the task text under this variant
    env_kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TaskSpec:
    name: str
    description: str
    horizon: int
    env_name: str  # robosuite registry name, or one of ours
    objects: dict[str, str]  # short name -> MuJoCo object name, for privileged state
    placement: Callable[[], Any] | None = None  # builds the placement sampler (None: env default)
    variants: dict[str, Variant] = field(default_factory=dict)

    def text(self, variant: str | None = None) -> str:
        return self.variants[variant].description if variant else self.description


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
_STACK_THREE = "stack the red cube on the green cube, then the blue cube on the red cube"

TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec("Lift", "lift the red cube", 400, "Lift", {"cube": "cube"}),
        TaskSpec("Stack_D0", _STACK, 400, "Stack", _TWO, _uniform(0.08)),
        TaskSpec("Stack_D1", _STACK, 400, "Stack", _TWO, _uniform(0.20)),
        TaskSpec("StackThree_D0", _STACK_THREE, 500, "StackThree", _THREE, _uniform(0.10)),
        TaskSpec("StackThree_D1", _STACK_THREE, 500, "StackThree", _THREE, _uniform(0.20)),
        TaskSpec("PickPlaceCan", "pick up the can and place it in its bin", 400, "PickPlaceCan", {"can": "Can"}),
        TaskSpec("NutAssemblySquare", "fit the square nut onto the square peg", 500, "NutAssemblySquare", {"nut": "SquareNut"}),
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
