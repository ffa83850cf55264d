"""Environments written here from robosuite's object and arena APIs.

robosuite registers environment classes when they are defined, so importing the modules here
is what makes `robosuite.make("StackThree", ...)` work.
"""


def register_all() -> None:
    from services.simulator.envs import (  # noqa: F401  (registration side effect)
        coffee,
        needle_threading,
        stack_color,
        stack_three,
        three_piece,
    )
