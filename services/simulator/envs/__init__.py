"""Our robosuite environments, one class per task that is not plain robosuite.

robosuite registers every environment class by its class name when the class is defined, so
`import services.simulator.envs` (this package: ENV_MODULE) registers all of them, after which
`robosuite.make(env_name, **env_kwargs)` builds any of them, as robomimic's and MimicGen's tools
do from a dataset's `env_args`. Each task's class owns its initial distribution (placement), so
a file's JSON `env_kwargs` are all it takes to rebuild it:

    Stack_D0, Stack_D1                    stack.py         (robosuite's Stack; `cube_a_color`)
    StackThree_D0, StackThree_D1          stack_three.py
    Coffee_D0, Coffee_D1                  coffee.py        (`machine_region`, `pod_region`)
    Threading_D0                          needle_threading.py
    ThreePieceAssembly_D0, _D1            three_piece.py

The generic classes (StackThree, Coffee, Threading, ThreePieceAssembly) and StackRecoloured are
registered too: files collected before the per-task classes name them.
"""

from services.simulator.robosuite_log import quiet_robosuite

quiet_robosuite()  # before robosuite's first import below: its import-time warnings too

from services.simulator.envs import coffee, needle_threading, stack, stack_three, three_piece  # noqa: E402

ENV_MODULE = __name__  # what a dataset's env_args["phoenix"]["env_module"] names

ENVIRONMENTS: dict[str, type] = {
    cls.__name__: cls
    for cls in (
        stack.Stack_D0, stack.Stack_D1, stack_three.StackThree_D0, stack_three.StackThree_D1,
        coffee.Coffee_D0, coffee.Coffee_D1, needle_threading.Threading_D0,
        three_piece.ThreePieceAssembly_D0, three_piece.ThreePieceAssembly_D1,
    )
}


def register_all() -> None:
    """Kept for old callers: importing this package is what registers the environments."""
