"""Scripted experts: interface, success from reset, and taking over after someone else's mistake.

The 50-seed success table is a benchmark (benchmarks/expert_success.py), not a test.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.simulator.environment import TaskEnv
from services.simulator.experts import EXPERT_TASKS, make_expert
from services.simulator.tasks import TASKS, UnknownTaskError


def run(env: TaskEnv, expert, steps: int | None = None) -> bool:
    success = False
    for _ in range(steps or env.horizon - env.step_count):
        _, _, done, success = env.step(expert.act(env.privileged()))
        if done:
            break
    return success


def test_every_task_has_an_expert_and_unknown_tasks_are_refused():
    assert set(EXPERT_TASKS) == set(TASKS)
    with pytest.raises(UnknownTaskError, match="Nope"):
        make_expert("Nope")


def test_actions_are_bounded_and_deterministic_and_phases_name_subgoals():
    env = TaskEnv("Stack_D0", cameras=())
    try:
        env.reset(seed=3)
        expert = make_expert("Stack_D0")
        state = env.privileged()
        a, b = expert.act(state), make_expert("Stack_D0").act(state)
        assert a.shape == (7,) and np.all(np.abs(a) <= 1.0)
        np.testing.assert_array_equal(a, b)
        phase = expert.phase(state)
        assert phase.name and "red cube" in phase.subgoal
    finally:
        env.close()


@pytest.mark.parametrize("task, seed", [("Lift", 0), ("Stack_D0", 1)])
def test_expert_succeeds_from_reset(task, seed):
    env = TaskEnv(task, cameras=())
    try:
        env.reset(seed=seed)
        assert run(env, make_expert(task))
    finally:
        env.close()


def test_expert_recovers_after_someone_else_drops_the_cube():
    env = TaskEnv("Stack_D0", cameras=())
    expert = make_expert("Stack_D0")
    try:
        env.reset(seed=2)
        for _ in range(120):  # until the expert holds the cube
            env.step(expert.act(env.privileged()))
            if env.privileged().objects["cubeA"].grasped:
                break
        assert env.privileged().objects["cubeA"].grasped
        for _ in range(8):  # a mistake: open the gripper and move away
            env.step(np.array([0.0, 0.6, 0.3, 0, 0, 0, -1.0]))
        assert not env.privileged().objects["cubeA"].grasped
        assert run(env, expert)
    finally:
        env.close()
