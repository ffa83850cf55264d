"""Reactive scripted experts, one per task, acting from `PrivilegedState` alone.

    expert = make_expert("Stack_D0")
    phase = expert.phase(env.privileged())   # Phase(name="approach", subgoal="grasp the red cube")
    action = expert.act(env.privileged())    # (7,) float64 in [-1, 1]

Each call decides the phase from the current state (no timers, no step counts), so an expert
can take over from any state, including after someone else's mistake.

Modules are named like the environments' (services/simulator/envs/): coffee, needle_threading,
three_piece; nut_assembly is robosuite's NutAssemblySquare (robosuite's nut_assembly.py);
pick_place holds the pick-and-place family (Lift, Stack, StackThree, PickPlaceCan); base and
motions are the shared building blocks.
"""

from __future__ import annotations

import numpy as np

from services.simulator.experts.base import Command, Expert, Phase, ScriptedExpert
from services.simulator.experts.coffee import CoffeeExpert
from services.simulator.experts.needle_threading import ThreadingExpert
from services.simulator.experts.nut_assembly import NutAssemblyExpert
from services.simulator.experts.pick_place import (
    PICK_PLACE_EXPERTS,
    LiftExpert,
    PickPlaceCanExpert,
    StackExpert,
    StackThreeExpert,
)
from services.simulator.experts.three_piece import ThreePieceAssemblyExpert
from services.simulator.tasks import UnknownTaskError

_FACTORIES = {
    **PICK_PLACE_EXPERTS,
    "NutAssemblySquare": NutAssemblyExpert,
    "Coffee_D0": lambda **kw: CoffeeExpert("Coffee_D0", **kw),
    "Coffee_D1": lambda **kw: CoffeeExpert("Coffee_D1", **kw),
    "Threading_D0": ThreadingExpert,
    "ThreePieceAssembly_D0": lambda **kw: ThreePieceAssemblyExpert("ThreePieceAssembly_D0", **kw),
    "ThreePieceAssembly_D1": lambda **kw: ThreePieceAssemblyExpert("ThreePieceAssembly_D1", **kw),
}
EXPERT_TASKS: tuple[str, ...] = tuple(_FACTORIES)


def make_expert(task: str, *, noise: float = 0.0, rng: np.random.Generator | None = None) -> Expert:
    """The scripted expert of `task`; `noise` (std, action units) adds Gaussian arm noise."""
    if task not in _FACTORIES:
        raise UnknownTaskError(f"no scripted expert for task {task!r}; known: {', '.join(EXPERT_TASKS)}")
    return _FACTORIES[task](noise=noise, rng=rng)


__all__ = [
    "EXPERT_TASKS",
    "CoffeeExpert",
    "Command",
    "Expert",
    "LiftExpert",
    "NutAssemblyExpert",
    "Phase",
    "PickPlaceCanExpert",
    "ScriptedExpert",
    "StackExpert",
    "StackThreeExpert",
    "ThreadingExpert",
    "ThreePieceAssemblyExpert",
    "make_expert",
]
