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


FROM_RESET = [
    ("Lift", 0), ("Stack_D0", 1), ("Coffee_D0", 0), ("Coffee_D1", 3),
    ("Threading_D0", 1), ("ThreePieceAssembly_D0", 1), ("ThreePieceAssembly_D1", 2),
]


@pytest.mark.parametrize("task, seed", FROM_RESET)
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


def test_coffee_expert_names_its_subgoals_in_order():
    env = TaskEnv("Coffee_D0", cameras=())
    expert = make_expert("Coffee_D0")
    try:
        env.reset(seed=4)
        seen = []
        for _ in range(env.horizon):
            phase = expert.phase(env.privileged())
            if not seen or seen[-1] != phase.name:
                seen.append(phase.name)
            _, _, done, success = env.step(expert.act(env.privileged()))
            if done:
                break
        assert success
        order = [seen.index(p) for p in ("approach", "grasp", "carry", "place", "release", "approach_lid", "close_lid")]
        assert order == sorted(order)
    finally:
        env.close()


@pytest.mark.parametrize("task, key", [("Coffee_D0", "pod"), ("ThreePieceAssembly_D0", "piece1")])
def test_new_experts_recover_after_someone_else_drops_the_object(task, key):
    env = TaskEnv(task, cameras=())
    expert = make_expert(task)
    try:
        env.reset(seed=3)
        for _ in range(150):  # until the expert carries the object clear of the table
            env.step(expert.act(env.privileged()))
            state = env.privileged()
            if state.objects[key].grasped and state.objects[key].pos[2] > state.table_height + 0.06:
                break
        assert env.privileged().objects[key].grasped
        for _ in range(10):  # a mistake: open the gripper and move away
            env.step(np.array([0.0, -0.5, 0.3, 0, 0, 0, -1.0]))
        assert not env.privileged().objects[key].grasped
        assert run(env, expert)
    finally:
        env.close()


def test_assembly_expert_first_clears_a_piece_left_in_the_base():
    from services.simulator.envs.three_piece import P2_HALF_Z

    env = TaskEnv("ThreePieceAssembly_D0", cameras=())
    try:
        env.reset(seed=0)
        inner = env.env
        floor = inner.task_targets()["base_socket"]
        pose = np.concatenate([floor + [0.0, 0.0, P2_HALF_Z + 0.002], [1, 0, 0, 0]])
        inner.sim.data.set_joint_qpos(inner.piece2.joints[0], pose)  # the blue piece in the red one's place
        inner.sim.forward()
        expert = make_expert("ThreePieceAssembly_D0")
        assert expert.phase(env.privileged()).subgoal == "grasp the blue piece"
        assert run(env, expert)
    finally:
        env.close()
