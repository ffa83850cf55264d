"""The task registry and TaskEnv: construction, seeding, upright images, our StackThree."""

from __future__ import annotations

import numpy as np
import pytest

from services.simulator.environment import TaskEnv
from services.simulator.tasks import TASKS, UnknownTaskError, get_task

OPEN = np.array([0, 0, 0, 0, 0, 0, -1.0])


def test_registry_names_horizons_and_descriptions():
    assert list(TASKS) == ["Lift", "Stack_D0", "Stack_D1", "StackThree_D0", "StackThree_D1", "PickPlaceCan", "NutAssemblySquare"]
    for spec in TASKS.values():
        long = spec.name.startswith("StackThree") or spec.name == "NutAssemblySquare"
        assert spec.horizon == (500 if long else 400)
        assert spec.description and spec.description == spec.description.strip()
    with pytest.raises(UnknownTaskError, match="unknown task 'Foo'"):
        get_task("Foo")


@pytest.mark.parametrize("task", list(TASKS))
def test_every_task_resets_repeatably_from_a_seed(task):
    env = TaskEnv(task, cameras=())
    try:
        a = env.reset(seed=11)
        pa = env.privileged()
        env.step(OPEN)
        b = env.reset(seed=11)
        pb = env.privileged()
        env.reset(seed=12)
        pc = env.privileged()
        np.testing.assert_allclose(a.eef_pos, b.eef_pos)
        for name in pa.objects:
            np.testing.assert_allclose(pa.objects[name].pos, pb.objects[name].pos)
        assert any(not np.allclose(pa.objects[n].pos, pc.objects[n].pos) for n in pa.objects)
        assert a.proprio.shape == (9,) and not pa.success
    finally:
        env.close()


def test_d1_spreads_the_cubes_wider_than_d0():
    spread = {}
    for task in ("Stack_D0", "Stack_D1"):
        env = TaskEnv(task, cameras=())
        xy = []
        for seed in range(20):
            env.reset(seed)
            xy += [p.pos[:2] for p in env.privileged().objects.values()]
        env.close()
        spread[task] = np.abs(np.array(xy)).max()
    assert spread["Stack_D0"] <= 0.08 + 1e-6 < 0.12 < spread["Stack_D1"] <= 0.20 + 1e-6


def test_images_are_upright_flips_of_robosuites_bottom_up_render():
    env = TaskEnv("Lift", cameras=("agentview", "robot0_eye_in_hand"), image_size=64)
    try:
        obs = env.reset(seed=0)
        raw = env.env._get_observations(force_update=True)
        for cam in ("agentview", "robot0_eye_in_hand"):
            assert obs.images[cam].shape == (64, 64, 3) and obs.images[cam].dtype == np.uint8
            np.testing.assert_array_equal(obs.images[cam], raw[f"{cam}_image"][::-1])
        # Upright agentview: the robot's dark base is at the top, the bright table below it.
        gray = obs.images["agentview"].mean(axis=2)
        assert gray[-16:].mean() > gray[:16].mean()
    finally:
        env.close()


def test_bad_cameras_and_sizes_are_refused():
    with pytest.raises(ValueError, match="unknown camera"):
        TaskEnv("Lift", cameras=("birdview",))
    with pytest.raises(ValueError, match="image_size"):
        TaskEnv("Lift", image_size=4)
    env = TaskEnv("Lift", cameras=())
    env.reset(0)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        env.step(np.zeros(6))
    env.close()


def _place(env: TaskEnv, name: str, pos) -> None:
    obj = env._objects[name]
    env.env.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([pos, [1, 0, 0, 0]]))


def test_stack_three_success_needs_both_cubes_stacked_and_released():
    env = TaskEnv("StackThree_D0", cameras=())
    try:
        env.reset(seed=0)
        base = np.array([0.05, 0.0, 0.8 + 0.025])
        _place(env, "cubeB", base)
        _place(env, "cubeA", base + [0, 0, 0.045])
        _place(env, "cubeC", np.array([-0.1, -0.1, 0.82]))
        env.env.sim.forward()
        for _ in range(5):
            _, _, _, success = env.step(OPEN)
        assert not success  # only two cubes stacked
        _place(env, "cubeC", base + [0, 0, 0.085])
        env.env.sim.forward()
        for _ in range(5):
            _, _, done, success = env.step(OPEN)
        assert success and done
    finally:
        env.close()
