"""The task registry: names, MPM task text, horizons, environments and variants.

D0 / D1 follow MimicGen's meaning: D0 a narrow initial distribution, D1 a broad one.
Every task uses the Panda with the OSC_POSE composite controller at 20 Hz.

Each task's `env_name` is a robosuite environment class: robosuite's own (Lift, PickPlaceCan,
NutAssemblySquare) or one of ours named like the task (Stack_D0, Coffee_D1, ...: registered by
importing `services.simulator.envs`), which owns the task's initial distribution. So a task is
fully described by JSON: `robosuite.make(env_name, **env_kwargs)` rebuilds it, and a variant is
extra JSON arguments (`cube_a_color`, `machine_region`). This module does not import robosuite.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

CONTROL_FREQ = 20


@dataclass(frozen=True)
class Variant:
    """A disruption of a task (the paper's generalisation experiment)."""

    name: str
    description: str  # the task text under this variant
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # on top of the task's own (JSON values)
    env_name: str | None = None  # a different environment class (None: the task's)


@dataclass(frozen=True)
class TaskSpec:
    name: str
    description: str
    horizon: int
    env_name: str  # robosuite registry name: robosuite's, or ours (services/simulator/envs/)
    objects: dict[str, str]  # short name -> MuJoCo object name, for privileged state
    variants: dict[str, Variant] = field(default_factory=dict)
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # extra robosuite.make arguments (JSON values)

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


_TWO = {"cubeA": "cubeA", "cubeB": "cubeB"}
_THREE = {**_TWO, "cubeC": "cubeC"}
_STACK = "stack the red cube on the green cube"
_STACK_BLUE = "stack the blue cube on the green cube"  # the colour disruption of Stack_D0
_STACK_THREE = "stack the red cube on the green cube, then the blue cube on the red cube"
_COFFEE = "put the coffee pod into the coffee machine and close the lid"
_COFFEE_OBJECTS = {"pod": "pod", "machine": "coffee_machine"}
# Coffee_D1's machine region (services/simulator/envs/coffee.py MACHINE_WIDE; a test checks it):
# x_min, x_max, y_min, y_max in metres from the table centre. JSON-able, as env_kwargs must be.
_MACHINE_WIDE = (-0.10, 0.04, 0.06, 0.20)
_THREADING = "pick up the needle and thread it through the ring of the tripod"
_ASSEMBLY = "insert the red piece into the base, then the blue piece into the red piece"
_ASSEMBLY_OBJECTS = {"base": "base", "piece1": "piece1", "piece2": "piece2"}

TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec("Lift", "lift the red cube", 400, "Lift", {"cube": "cube"}),
        TaskSpec(
            "Stack_D0", _STACK, 400, "Stack_D0", _TWO,
            variants={"color": Variant("color", _STACK_BLUE, {"cube_a_color": "blue"})},
        ),
        TaskSpec("Stack_D1", _STACK, 400, "Stack_D1", _TWO),
        TaskSpec("StackThree_D0", _STACK_THREE, 500, "StackThree_D0", _THREE),
        TaskSpec("StackThree_D1", _STACK_THREE, 500, "StackThree_D1", _THREE),
        TaskSpec("PickPlaceCan", "pick up the can and place it in its bin", 400, "PickPlaceCan", {"can": "Can"}),
        TaskSpec("NutAssemblySquare", "fit the square nut onto the square peg", 500, "NutAssemblySquare", {"nut": "SquareNut"}),
        TaskSpec(
            "Coffee_D0", _COFFEE, 400, "Coffee_D0", _COFFEE_OBJECTS,
            # The position disruption: the machine anywhere in a rectangle, not at its fixed spot.
            variants={"position": Variant("position", _COFFEE, {"machine_region": _MACHINE_WIDE})},
        ),
        TaskSpec("Coffee_D1", _COFFEE, 400, "Coffee_D1", _COFFEE_OBJECTS),
        TaskSpec("Threading_D0", _THREADING, 400, "Threading_D0", {"needle": "needle", "tripod": "tripod"}),
        TaskSpec("ThreePieceAssembly_D0", _ASSEMBLY, 500, "ThreePieceAssembly_D0", _ASSEMBLY_OBJECTS),
        TaskSpec("ThreePieceAssembly_D1", _ASSEMBLY, 500, "ThreePieceAssembly_D1", _ASSEMBLY_OBJECTS),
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
