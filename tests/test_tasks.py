"""The task registry and TaskEnv: construction, seeding, upright images, our StackThree."""

from __future__ import annotations

import numpy as np
import pytest

from services.simulator.environment import TaskEnv
from services.simulator.tasks import TASKS, UnknownTaskError, get_task

OPEN = np.array([0, 0, 0, 0, 0, 0, -1.0])


LONG_TASKS = ("StackThree", "NutAssemblySquare", "ThreePieceAssembly")


def test_registry_names_horizons_and_descriptions():
    first = ["Lift", "Stack_D0", "Stack_D1", "StackThree_D0", "StackThree_D1", "PickPlaceCan", "NutAssemblySquare"]
    assert list(TASKS)[: len(first)] == first
    assert {"Coffee_D0", "Coffee_D1"} <= set(TASKS)
    for spec in TASKS.values():
        assert spec.horizon == (500 if spec.name.startswith(LONG_TASKS) else 400)
        assert spec.description and spec.description == spec.description.strip()
    with pytest.raises(UnknownTaskError, match="unknown task 'Foo'"):
        get_task("Foo")


def test_every_task_names_a_robosuite_class_and_the_registry_itself_needs_no_robosuite():
    import subprocess
    import sys

    from robosuite.environments.base import REGISTERED_ENVS

    import services.simulator.envs as envs
    from services.simulator.environment import ENV_MODULE

    assert ENV_MODULE == envs.ENV_MODULE == envs.__name__
    for spec in TASKS.values():
        for variant in (None, *spec.variants):
            name, kwargs = spec.environment(variant)
            assert name in REGISTERED_ENVS, name
            assert name in ("Lift", "PickPlaceCan", "NutAssemblySquare") or name == spec.name
            assert all(isinstance(v, (str, int, float, bool, tuple, list)) for v in kwargs.values())  # JSON-able
    assert set(envs.ENVIRONMENTS) == {s.env_name for s in TASKS.values()} - {"Lift", "PickPlaceCan", "NutAssemblySquare"}
    check = "import sys, services.simulator.tasks; assert 'robosuite' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", check], capture_output=True).returncode == 0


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


def test_a_step_without_render_keeps_the_last_frame_and_the_next_renders_again():
    env = TaskEnv("Lift", cameras=("agentview",), image_size=64)
    try:
        env.reset(seed=0)
        move = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0])  # up: the wrist moves in the frame
        rendered, *_ = env.step(move)
        for _ in range(5):
            skipped, *_ = env.step(move, render=False)
        np.testing.assert_array_equal(skipped.images["agentview"], rendered.images["agentview"])
        assert skipped.step == rendered.step + 5 and not np.allclose(skipped.eef_pos, rendered.eef_pos)
        fresh, *_ = env.step(move)
        assert not np.array_equal(fresh.images["agentview"], rendered.images["agentview"])
    finally:
        env.close()


def test_the_frames_rendered_between_skipped_steps_are_the_ones_rendering_every_step_gives():
    # Re-enabling a robosuite camera resets its sampling clock: unrestored, the next frame came
    # from the first substep of its control step (a step stale) or was float zeros (black).
    every, some = (TaskEnv("Lift", cameras=("agentview",), image_size=64) for _ in range(2))
    try:
        every.reset(seed=3)
        some.reset(seed=3)
        rng = np.random.default_rng(0)
        for i in range(16):
            action = np.concatenate([rng.uniform(-1, 1, 6), [rng.choice([-1.0, 1.0])]])
            full, *_ = every.step(action)
            partial, *_ = some.step(action, render=i % 4 < 2)  # render, render, skip, skip, ...
            if i % 4 < 2:
                a, b = full.images["agentview"], partial.images["agentview"]
                assert b.dtype == np.uint8
                # Two instances render a hair apart (under 0.1 grey levels on average); a frame a
                # step stale differs by more than 1.
                assert np.abs(a.astype(int) - b.astype(int)).mean() < 0.3, i
    finally:
        every.close()
        some.close()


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


# -- Coffee ---------------------------------------------------------------------------------------
def _coffee_state(env: TaskEnv, pod_offset, lid_angle: float) -> bool:
    """Put the pod at `pod_offset` from the holder floor, the lid at `lid_angle`; settle; success?"""
    from services.simulator.envs.coffee import POD_HALF

    inner = env.env
    floor = inner.task_targets()["holder"]
    pos = floor + np.array([0.0, 0.0, POD_HALF]) + np.asarray(pod_offset, dtype=float)
    inner.sim.data.set_joint_qpos(inner.pod.joints[0], np.concatenate([pos, [1, 0, 0, 0]]))
    inner.sim.data.set_joint_qpos(inner.hinge_joint, lid_angle)
    inner.sim.forward()
    for _ in range(3):
        _, _, _, success = env.step(OPEN)
    return success


def test_coffee_success_needs_the_pod_seated_and_the_lid_closed():
    env = TaskEnv("Coffee_D0", cameras=())
    try:
        env.reset(seed=0)
        assert not env.success()  # lid open, pod on the table
        assert _coffee_state(env, [0, 0, 0], 0.0)
        assert not _coffee_state(env, [0, 0, 0], 0.6)  # lid still open (34 degrees)
        assert not _coffee_state(env, [0.15, 0.0, -0.011], 0.0)  # pod on the table in front
        state = env.privileged()
        assert set(state.objects) == {"pod", "machine"} and {"holder", "hinge", "lid_angle"} <= set(state.targets)
    finally:
        env.close()


def _machine_xy(task: str, seeds, variant=None) -> np.ndarray:
    env = TaskEnv(task, variant=variant, cameras=())
    xy = []
    for seed in seeds:
        env.reset(seed)
        xy.append(env.privileged().objects["machine"].pos[:2])
    env.close()
    return np.array(xy)


def test_coffee_machine_is_fixed_in_d0_and_moves_in_d1():
    d0, d1 = _machine_xy("Coffee_D0", range(4)), _machine_xy("Coffee_D1", range(4))
    assert np.ptp(d0, axis=0).max() < 1e-6
    assert np.ptp(d1, axis=0).min() > 0.01


def test_coffee_machine_placement_lives_in_the_simulator_state():
    """The machine slides into place on joints, so a recorded state restores it (robomimic)."""
    env = TaskEnv("Coffee_D1", cameras=())
    try:
        env.reset(seed=1)
        state, where = env.sim_state(), env.privileged().objects["machine"].pos
        env.reset(seed=2)
        assert not np.allclose(env.privileged().objects["machine"].pos, where)
        env.set_sim_state(state)
        np.testing.assert_allclose(env.privileged().objects["machine"].pos, where, atol=1e-9)
    finally:
        env.close()


# -- ThreePieceAssembly and Threading --------------------------------------------------------------
def _set_free(env: TaskEnv, obj, pos, yaw: float = 0.0) -> None:
    quat = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    env.env.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([pos, quat]))


def _settle(env: TaskEnv, steps: int = 5) -> bool:
    env.env.sim.forward()
    for _ in range(steps):
        _, _, _, success = env.step(OPEN)
    return success


def test_three_piece_success_needs_both_pieces_seated_in_order():
    from services.simulator.envs.three_piece import P1_FLOOR, P1_HALF_Z, P2_HALF_Z

    env = TaskEnv("ThreePieceAssembly_D0", cameras=())
    try:
        env.reset(seed=0)
        inner = env.env
        floor = inner.task_targets()["base_socket"]
        _set_free(env, inner.piece1, floor + [0, 0, P1_HALF_Z + 0.001])
        assert not _settle(env)  # piece 2 still on the table
        p1_floor = inner.body_pos(inner.piece1) + [0, 0, P1_FLOOR]
        _set_free(env, inner.piece2, p1_floor + [0, 0, P2_HALF_Z + 0.001])
        assert _settle(env)
        _set_free(env, inner.piece1, np.array([-0.1, 0.15, 0.8 + P1_HALF_Z + 0.001]))  # piece 1 out again
        assert not _settle(env, 10)
        assert set(env.privileged().objects) == {"base", "piece1", "piece2"}
    finally:
        env.close()


def test_three_piece_d1_moves_and_turns_the_base():
    from services.simulator.experts.base import box_yaw

    env = TaskEnv("ThreePieceAssembly_D1", cameras=())
    try:
        poses = []
        for seed in range(3):
            env.reset(seed)
            base = env.privileged().objects["base"]
            poses.append((*base.pos[:2], box_yaw(base.quat)))
        assert np.ptp(np.array(poses), axis=0).min() > 0.01
    finally:
        env.close()


def test_threading_success_needs_the_needle_through_the_ring():
    from services.simulator.envs.needle_threading import TIP

    env = TaskEnv("Threading_D0", cameras=())
    try:
        env.reset(seed=0)
        inner = env.env
        targets = inner.task_targets()
        ring, axis = targets["ring"], targets["ring_axis"]
        through = ring + 0.02 * axis - TIP * axis  # needle origin with its tip 2 cm past the ring
        _set_free(env, inner.needle, through)
        inner.sim.forward()
        assert inner.threaded()
        _set_free(env, inner.needle, through + [0.0, 0.05, 0.0])  # beside the ring
        inner.sim.forward()
        assert not inner.threaded()
        _set_free(env, inner.needle, through - 0.04 * axis)  # tip short of the ring
        inner.sim.forward()
        assert not inner.threaded()
        assert {"ring", "ring_axis", "tip", "handle"} <= set(env.privileged().targets)
    finally:
        env.close()


def test_render_mosaic_lays_out_tiles_with_both_frames():
    from services.simulator.render import CAPTION_HEIGHT, TaskFrames, mosaic

    first = np.zeros((16, 16, 3), np.uint8)
    second = np.full((16, 16, 3), 255, np.uint8)
    frames = [TaskFrames(f"T{i}", first, second, True, 10) for i in range(4)]
    image = mosaic(frames, columns=3)
    tile_w = 2 * 16 + 4
    assert image.shape == (2 * (16 + CAPTION_HEIGHT) + 6, 3 * tile_w + 2 * 6, 3)
    np.testing.assert_array_equal(image[CAPTION_HEIGHT : CAPTION_HEIGHT + 16, :16], first)  # initial on the left
    np.testing.assert_array_equal(image[CAPTION_HEIGHT : CAPTION_HEIGHT + 16, 20:36], second)  # middle on the right


def test_tasks_render_refuses_unknown_tasks_before_simulating():
    from typer.testing import CliRunner

    from phoenix.cli import app

    result = CliRunner().invoke(app, ["tasks", "render", "--tasks", "Nope", "--out", "/tmp/never.png"])
    assert result.exit_code != 0 and "Nope" in result.output


def test_tasks_render_refuses_unknown_variants():
    from typer.testing import CliRunner

    from phoenix.cli import app

    result = CliRunner().invoke(app, ["tasks", "render", "--tasks", "Stack_D0:purple", "--out", "/tmp/never.png"])
    assert result.exit_code != 0 and "purple" in result.output


def test_each_environment_keeps_its_own_model_xml():
    # MuJoCo's mj_saveLastXML is the process's last parsed model: a second environment (a
    # simulator server's other session) must not change what the first reports as its model.
    from services.simulator.environment import TaskEnv

    a = TaskEnv("Lift", cameras=(), seed=1)
    mine = a.model_xml()
    b = TaskEnv("Stack_D0", cameras=(), seed=2)
    try:
        assert "cubeA" in b.model_xml() and "cubeA" not in mine
        assert a.model_xml() == mine  # not Stack's, parsed after it
        b.use_model(b.model_xml())  # a model loaded later is still b's own, and a's is untouched
        assert a.model_xml() == mine and "cubeA" in b.model_xml()
    finally:
        a.close()
        b.close()
