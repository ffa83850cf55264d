"""The subgoals each task's scripted expert names, for the console's goal list.

`subgoals.json` beside this file is what `python -m orchestrator.console.subgoals` writes: it
runs every task's (and variant's) expert from two seeds without cameras and keeps the distinct
subgoals in the order they came (about a minute). Read at run time, it costs the orchestrator no
simulator.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

FILE = Path(__file__).with_name("subgoals.json")


def key(task: str, variant: str | None) -> str:
    return task if variant is None else f"{task}:{variant}"


@lru_cache(maxsize=1)
def _table() -> dict[str, list[str]]:
    return json.loads(FILE.read_text())


def task_subgoals(task: str, variant: str | None = None) -> list[str]:
    """The expert's subgoals of `task` (its variant's wording when it has one); [] for a task
    the table does not know."""
    table = _table()
    return list(table.get(key(task, variant)) or table.get(task) or [])


def collect(seeds: tuple[int, ...] = (0, 1)) -> dict[str, list[str]]:
    from services.simulator.environment import TaskEnv
    from services.simulator.experts import EXPERT_TASKS, make_expert
    from services.simulator.tasks import TASKS

    jobs = [(t, None) for t in EXPERT_TASKS] + [(t, v) for t in EXPERT_TASKS for v in TASKS[t].variants]
    out: dict[str, list[str]] = {}
    for task, variant in jobs:
        seen: list[str] = []
        for seed in seeds:
            env = TaskEnv(task, cameras=(), variant=variant)
            try:
                expert = make_expert(task)
                env.reset(seed=seed)
                for _ in range(env.horizon):
                    state = env.privileged()
                    goal = expert.phase(state).subgoal
                    if goal and goal not in seen:
                        seen.append(goal)
                    if env.step(expert.act(state))[2]:
                        break
            finally:
                env.close()
        out[key(task, variant)] = seen
    return out


if __name__ == "__main__":
    FILE.write_text(json.dumps(collect(), indent=1) + "\n")
    print(f"wrote {FILE}")
