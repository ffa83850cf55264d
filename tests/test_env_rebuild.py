"""Demo files rebuild their environment the way robomimic's and MimicGen's tools do:
`import env_args["phoenix"]["env_module"]`, then plain `robosuite.make(env_name, **env_kwargs)`.

For every task and variant a short file (a few expert steps, no cameras) is written by the demo
writer; the environment rebuilt from its JSON alone must (1) place the objects as TaskEnv does
for the same seed (the placement is the class's own, not a Python sampler outside the file) and
(2) reproduce the stored observations from the stored `states`.
"""

from __future__ import annotations

import importlib
import json

import h5py
import numpy as np
import pytest
import robosuite

from phoenix.robomimic_io import LEGACY_CONTROLLERS, read_env_args
from services.simulator.demos import DemoWriter, run_episode
from services.simulator.environment import TaskEnv, controller_configs, env_args
from services.simulator.tasks import TASKS

CASES = [(t, None) for t in TASKS] + [(t, v) for t, spec in TASKS.items() for v in spec.variants]
STEPS = 6
SEED = 3


def _seeded_reset(env, seed: int) -> np.ndarray:
    """What TaskEnv.reset(seed) does to the robosuite env, on a bare one."""
    env.rng = np.random.default_rng(seed)
    sampler = env.placement_initializer
    if sampler is not None:
        sampler.rng = env.rng
        for child in getattr(sampler, "samplers", {}).values():
            child.rng = env.rng
    env.reset()
    return np.array(env.sim.get_state().flatten())


def _write_short_file(path, task, variant, cameras=(), image_size=32):
    env = TaskEnv(task, variant=variant, cameras=cameras, image_size=image_size)
    try:
        episode = run_episode(env, SEED, max_steps=STEPS)
        writer = DemoWriter(path, env_args(task, variant, cameras, image_size), threshold=0.3)
        writer.add(episode, 0.3, env.model_xml())
        writer.close()
    finally:
        env.close()
    return episode


def _rebuild(raw_env_args: dict):
    module = raw_env_args.get("phoenix", {}).get("env_module")
    if module:
        importlib.import_module(module)
    return robosuite.make(raw_env_args["env_name"], **raw_env_args["env_kwargs"])


# robosuite's Lift draws its cube's size (2.0-2.2 cm) from an unseeded generator when the env is
# built, so two Lift envs differ by up to 2 mm in the cube's resting height.
LIFT_SIZE_TOL = 3e-3


@pytest.mark.parametrize(("task", "variant"), CASES, ids=[f"{t}:{v}" if v else t for t, v in CASES])
def test_a_file_rebuilds_its_environment_with_plain_robosuite_make(tmp_path, task, variant):
    path = tmp_path / "short.hdf5"
    episode = _write_short_file(path, task, variant)
    with h5py.File(path) as f:
        raw = json.loads(f["data"].attrs["env_args"])  # as robomimic reads it: no Phoenix reader
        demo = f["data/demo_0"]
        states, eef, xml = demo["states"][()], demo["obs/robot0_eef_pos"][()], demo.attrs["model_file"]
    expected_name = TASKS[task].env_name
    assert raw["env_name"] == expected_name and raw["type"] == 1 and raw["env_version"] == robosuite.__version__
    assert "controller" not in raw["env_kwargs"] and "placement_initializer" not in raw["env_kwargs"]
    env = _rebuild(raw)
    try:
        assert type(env).__name__ == expected_name
        # (1) the same seed places the same objects as TaskEnv did.
        np.testing.assert_allclose(_seeded_reset(env, SEED), episode.states[0], rtol=0,
                                   atol=LIFT_SIZE_TOL if task == "Lift" else 0)
        # (2) the stored states replay, on the episode's own model (robomimic's reset_to).
        env.reset_from_xml_string(xml)
        env.sim.reset()
        for t in range(len(states)):
            env.sim.set_state_from_flattened(states[t])
            env.sim.forward()
            obs = env._get_observations(force_update=True)
            # robosuite samples observables on its last physics substep, one substep (2 ms)
            # before the state is read: the two agree to the distance the hand moves in 2 ms.
            np.testing.assert_allclose(obs["robot0_eef_pos"], eef[t], atol=1e-3)
    finally:
        env.close()


def test_a_file_with_cameras_rebuilds_and_renders(tmp_path):
    path = tmp_path / "cams.hdf5"
    _write_short_file(path, "Stack_D0", "color", cameras=("agentview",), image_size=32)
    with h5py.File(path) as f:
        raw = json.loads(f["data"].attrs["env_args"])
        stored = f["data/demo_0/obs/agentview_image"][0]
        state = f["data/demo_0/states"][0]
    env = _rebuild(raw)
    try:
        env.reset()
        env.sim.set_state_from_flattened(state)
        env.sim.forward()
        image = env._get_observations(force_update=True)["agentview_image"][::-1]  # robosuite: bottom-up
        assert image.shape == stored.shape == (32, 32, 3)
        assert np.abs(image.astype(int) - stored.astype(int)).mean() < 3.0
    finally:
        env.close()


def test_the_legacy_controller_is_what_robosuite_builds_for_basic_on_the_panda():
    assert LEGACY_CONTROLLERS["BASIC/OSC_POSE"] == controller_configs()


# What files collected before the per-task classes held (env_name, task-specific env_kwargs).
OLD = {
    ("Stack_D1", None): ("Stack", {}),
    ("Stack_D0", "color"): ("StackRecoloured", {"cube_a_color": "blue"}),
    ("Coffee_D1", None): ("Coffee", {"machine_region": [-0.10, 0.04, 0.06, 0.20], "pod_region": [-0.16, 0.06, -0.22, -0.08]}),
    ("ThreePieceAssembly_D1", None): ("ThreePieceAssembly", {
        "base_region": [-0.10, 0.06, -0.12, 0.12], "base_yaw_range": [-0.7853981633974483, 0.7853981633974483],
        "piece1_region": [-0.18, 0.10, -0.22, 0.22], "piece2_region": [-0.18, 0.10, -0.22, 0.22],
    }),
}


@pytest.mark.parametrize(("task", "variant"), list(OLD), ids=[f"{t}:{v}" if v else t for t, v in OLD])
def test_old_files_are_read_in_the_rebuildable_form(tmp_path, task, variant):
    old_name, task_kwargs = OLD[(task, variant)]
    spec = TASKS[task]
    old = {
        "env_name": old_name, "type": 1,
        "env_kwargs": {"robots": ["Panda"], "controller": "BASIC/OSC_POSE", "control_freq": 20, "camera_names": [],
                       "camera_heights": 84, "camera_widths": 84, "horizon": spec.horizon, **task_kwargs},
        "phoenix": {"task": task, "variant": variant, "description": spec.text(variant)},
    }
    with h5py.File(tmp_path / "old.hdf5", "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps(old)
        upgraded = read_env_args(f["data"])
    assert upgraded["env_name"] == task and "controller" not in upgraded["env_kwargs"]
    assert upgraded["phoenix"]["upgraded_from"] == {"env_name": old_name, "controller": "BASIC/OSC_POSE"}
    assert upgraded["phoenix"]["env_module"] == "services.simulator.envs"
    reference = TaskEnv(task, variant=variant, cameras=())
    env = _rebuild(upgraded)
    try:
        reference.reset(SEED)
        np.testing.assert_array_equal(_seeded_reset(env, SEED), reference.sim_state())
    finally:
        env.close()
        reference.close()
    # The old class names still exist, for tools that read the raw attribute.
    raw = _rebuild({**upgraded, "env_name": old_name})
    raw.close()


def test_new_files_and_foreign_files_are_read_as_they_are(tmp_path):
    new = env_args("Coffee_D0", "position", ("agentview",), 84)
    foreign = {"env_name": "Lift", "type": 1, "env_kwargs": {"controller_configs": {"type": "BASIC"}}}
    with h5py.File(tmp_path / "f.hdf5", "w") as f:
        for name, args in (("new", new), ("foreign", foreign)):
            f.create_group(name).attrs["env_args"] = json.dumps(args)
        assert read_env_args(f["new"]) == json.loads(json.dumps(new))
        assert read_env_args(f["foreign"]) == {**foreign, "phoenix": {}}
