"""Demonstration collection and inspection on the real expert and simulator (Lift: short demos)."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from phoenix.annotation import annotate_actions
from phoenix.vocabulary import direction_vector
from phoenix.cli import app
from services.simulator import demos
from services.simulator.demos import CollectConfig, collect
from services.simulator.environment import TaskEnv

runner = CliRunner()
CAMS = ("agentview", "robot0_eye_in_hand")


@pytest.fixture(scope="module")
def lift_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "lift.hdf5"
    summary = collect(CollectConfig(task="Lift", n=2, out=out, image_size=32, cameras=CAMS))
    assert summary.kept == 2
    return out


def test_file_has_the_robomimic_layout_and_our_labels(lift_file):
    with h5py.File(lift_file) as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "Lift" and env_args["env_kwargs"]["control_freq"] == 20
        assert env_args["env_kwargs"]["controller_configs"]["body_parts"]["right"]["type"] == "OSC_POSE"
        assert "controller" not in env_args["env_kwargs"]  # robosuite.make rejects it
        assert env_args["phoenix"]["env_module"] == "services.simulator.envs"
        assert sorted(data.keys()) == ["demo_0", "demo_1"]
        lengths = []
        for key in ("demo_0", "demo_1"):
            demo = data[key]
            T = demo["actions"].shape[0]
            lengths.append(T)
            assert demo["actions"].shape == (T, 7) and demo["states"].shape[0] == T
            assert demo["rewards"].shape == (T,) and demo["dones"][-1] == 1 and demo["dones"][:-1].sum() == 0
            for cam in CAMS:
                images = demo[f"obs/{cam}_image"]
                assert images.shape == (T, 32, 32, 3) and images.dtype == np.uint8 and images.compression == "gzip"
            assert demo["obs/robot0_eef_pos"].shape == (T, 3)
            assert demo["obs/robot0_eef_quat"].shape == (T, 4)
            assert demo["obs/robot0_gripper_qpos"].shape == (T, 2)
            assert "<mujoco" in demo.attrs["model_file"]
            np.testing.assert_array_equal(demo["motion_index"][()], annotate_actions(demo["actions"][()]))
            subgoals = [s.decode() for s in demo["subgoal"][()]]
            assert len(subgoals) == T and all(subgoals) and "red cube" in subgoals[0]
        assert data.attrs["total"] == sum(lengths)
        assert data.attrs["motion_threshold"] == pytest.approx(0.3)


def test_states_restore_the_recorded_observations_and_actions_replay_to_success(lift_file):
    with h5py.File(lift_file) as f:
        states = f["data/demo_0/states"][()]
        actions = f["data/demo_0/actions"][()]
        eef = f["data/demo_0/obs/robot0_eef_pos"][()]
    env = TaskEnv("Lift", cameras=())
    try:
        env.reset(0)
        # robosuite samples observables on its last physics substep, one substep (2 ms) before
        # the state is read: the two agree to the distance the hand moves in 2 ms.
        for t in range(0, len(states), 5):
            np.testing.assert_allclose(env.set_sim_state(states[t]).eef_pos, eef[t], atol=1e-3)
        # Replaying the actions from the first state reaches success again (the controller's
        # internal goal is not part of the state, so the path matches closely, not exactly).
        env.set_sim_state(states[0])
        success = False
        for action in actions:
            _, _, _, success = env.step(action)
        assert success
    finally:
        env.close()


def test_inspect_prints_counts_and_histogram_and_draws_a_contact_sheet(lift_file, tmp_path):
    sheet = tmp_path / "sheet.png"
    result = runner.invoke(app, ["demos", "inspect", str(lift_file), "--contact-sheet", str(sheet)])
    assert result.exit_code == 0, result.output
    assert "demos" in result.output and "2" in result.output and "instructions at the 5 Hz ticks" in result.output
    assert "gripper" in result.output
    image = Image.open(sheet)
    assert image.width == 8 * 160 and image.height >= 160
    bad = runner.invoke(app, ["demos", "inspect", str(lift_file), "--contact-sheet", str(sheet), "--demo", "9"])
    assert bad.exit_code == 2 and "out of range" in bad.output


def test_subset_copies_the_first_demos_as_a_collection_cut_after_them(lift_file, tmp_path):
    out = tmp_path / "first.hdf5"
    result = runner.invoke(app, ["demos", "subset", str(lift_file), "--first", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    with h5py.File(lift_file) as f, h5py.File(out) as g:
        assert list(g["data"].keys()) == ["demo_0"]
        assert g["data"].attrs["env_args"] == f["data"].attrs["env_args"]
        assert g["data"].attrs["total"] == g["data/demo_0/actions"].shape[0] < f["data"].attrs["total"]
        for key in ("actions", "states", "obs/agentview_image", "motion_index", "subgoal"):
            assert np.array_equal(g[f"data/demo_0/{key}"][()], f[f"data/demo_0/{key}"][()])
        assert g["data/demo_0"].attrs["seed"] == f["data/demo_0"].attrs["seed"]
        collection = json.loads(g["data"].attrs["phoenix_collection"])
        kept_seed = int(g["data/demo_0"].attrs["seed"])
        original = json.loads(f["data"].attrs["phoenix_collection"])
        assert collection["first_seed"] == original["first_seed"]
        assert collection["failed_seeds"] == [s for s in original["failed_seeds"] if s < kept_seed]
        assert json.loads(g["data"].attrs["phoenix_subset"]) == {"source": str(lift_file), "first": 1}

    def refused(*args: str) -> str:
        result = runner.invoke(app, ["demos", "subset", *args])
        assert result.exit_code == 2, result.output
        return " ".join(result.output.split())

    assert "holds 2 demos; --first 3" in refused(str(lift_file), "--first", "3", "--out", str(tmp_path / "x.hdf5"))
    assert "exists; pass --overwrite" in refused(str(lift_file), "--first", "1", "--out", str(out))
    assert "the source file itself" in refused(str(lift_file), "--first", "1", "--out", str(lift_file), "--overwrite")
    assert "no such file" in refused(str(tmp_path / "none.hdf5"), "--first", "1", "--out", str(tmp_path / "y.hdf5"))
    assert not (tmp_path / "x.hdf5").exists() and not (tmp_path / "y.hdf5").exists()

    # a numbering gap (a resume after a demo cut mid-write): the demos are taken in order, renumbered
    gapped = tmp_path / "gapped.hdf5"
    shutil.copy(lift_file, gapped)
    with h5py.File(gapped, "a") as f:
        f["data"].move("demo_1", "demo_5")
    result = runner.invoke(app, ["demos", "subset", str(gapped), "--first", "2", "--out", str(tmp_path / "renumbered.hdf5")])
    assert result.exit_code == 0, result.output
    with h5py.File(lift_file) as f, h5py.File(tmp_path / "renumbered.hdf5") as g:
        assert list(g["data"].keys()) == ["demo_0", "demo_1"]
        assert np.array_equal(g["data/demo_1/actions"][()], f["data/demo_1/actions"][()])
        assert json.loads(g["data"].attrs["phoenix_subset"])["renamed"] == {"demo_5": "demo_1"}


def test_an_interrupted_run_leaves_a_valid_file_with_the_finished_demos(tmp_path, monkeypatch):
    from services.simulator.demos import collection

    real = collection.run_episode
    calls = {"n": 0}

    def interrupted(env, seed, *args):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(env, seed, *args)

    monkeypatch.setattr(collection, "run_episode", interrupted)
    out = tmp_path / "cut.hdf5"
    with pytest.raises(KeyboardInterrupt):
        collect(CollectConfig(task="Lift", n=3, out=out, image_size=32, cameras=("agentview",)))
    with h5py.File(out) as f:
        assert list(f["data"].keys()) == ["demo_0"]
        assert f["data"].attrs["total"] == f["data/demo_0/actions"].shape[0]


def _seeds(path):
    with h5py.File(path) as f:
        data = f["data"]
        kept = [int(data[k].attrs["seed"]) for k in sorted(data, key=lambda k: int(k.split("_")[1]))]
        failed = json.loads(data.attrs["phoenix_collection"])["failed_seeds"]
        total_ok = data.attrs["total"] == sum(data[k]["actions"].shape[0] for k in data)
    return kept, failed, total_ok


def test_a_resumed_run_keeps_the_finished_demos_and_tries_the_seeds_an_uninterrupted_run_would(tmp_path, monkeypatch):
    from services.simulator.demos import collection

    real = collection.run_episode

    def lost_seed_1_then_interrupted(env, seed, *args):
        if seed == 2:
            raise KeyboardInterrupt
        episode = real(env, seed, *args)
        if seed == 1:
            episode.success = False  # the expert "failed" seed 1: a resumed run must not retry it
        return episode

    monkeypatch.setattr(collection, "run_episode", lost_seed_1_then_interrupted)
    out = tmp_path / "cut.hdf5"
    config = CollectConfig(task="Lift", n=3, out=out, image_size=32, cameras=("agentview",))
    with pytest.raises(KeyboardInterrupt):
        collect(config)
    assert _seeds(out) == ([0], [1], True)
    with h5py.File(out) as f:
        first_actions = f["data/demo_0/actions"][()]

    monkeypatch.setattr(collection, "run_episode", real)
    summary = collect(CollectConfig(task="Lift", n=3, out=out, image_size=32, cameras=("agentview",), resume=True))
    assert (summary.resumed, summary.kept) == (1, 3)
    kept, failed, total_ok = _seeds(out)
    assert kept[0] == 0 and failed[0] == 1 and total_ok
    # No seed twice and none skipped: the seeds an uninterrupted run tries, in order.
    assert sorted(kept + failed) == list(range(max(kept + failed) + 1))
    with h5py.File(out) as f:
        np.testing.assert_array_equal(f["data/demo_0/actions"][()], first_actions)  # the finished demo is untouched
    again = collect(CollectConfig(task="Lift", n=3, out=out, image_size=32, cameras=("agentview",), resume=True))
    assert (again.resumed, again.kept, again.attempted) == (3, 3, 0)  # nothing left to do


def test_resume_drops_a_demo_cut_mid_write_and_goes_on_in_parallel(tmp_path):
    out = tmp_path / "cut.hdf5"
    collect(CollectConfig(task="Lift", n=2, out=out, image_size=32, cameras=("agentview",)))
    with h5py.File(out, "a") as f:
        del f["data/demo_1/subgoal"]  # what a SIGKILL between two datasets leaves
    summary = collect(CollectConfig(task="Lift", n=3, out=out, workers=2, image_size=32, cameras=("agentview",), resume=True))
    assert (summary.resumed, summary.kept) == (1, 3)
    kept, failed, total_ok = _seeds(out)
    assert len(set(kept)) == 3 and kept[0] == 0 and 1 in kept and total_ok  # seed 1 collected again, whole
    with h5py.File(out) as f:
        assert sorted(f["data"].keys()) == ["demo_0", "demo_1", "demo_2"]
    assert not list(tmp_path.glob("phoenix-demos-*"))  # the workers' scratch files are cleaned up


def test_a_collection_killed_with_sigkill_resumes_from_its_file(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "killed.hdf5"
    env = {**os.environ, "MUJOCO_GL": "egl"}

    def command(n: int, *extra: str) -> list[str]:
        return [sys.executable, "-m", "phoenix.cli", "demos", "collect", "--task", "Lift", "--n", str(n), "--out", str(out),
                "--image-size", "32", "--cameras", "agentview", *extra]

    proc = subprocess.Popen(command(6), stderr=subprocess.PIPE, text=True, env=env)
    progress = ""
    while "2/6" not in progress and proc.poll() is None:  # tqdm's bar: two demos written
        progress += proc.stderr.read(1)
    proc.send_signal(signal.SIGKILL)  # no handler runs: whatever is on disk is all there is
    proc.wait()
    kept, failed, total_ok = _seeds(out)
    assert len(kept) >= 2 and total_ok
    done = subprocess.run(command(len(kept) + 1, "--resume"), capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    kept_after, failed_after, total_ok = _seeds(out)
    assert kept_after[: len(kept)] == kept and len(kept_after) == len(kept) + 1 and total_ok
    assert sorted(kept_after + failed_after) == list(range(max(kept_after + failed_after) + 1))


def test_resume_refuses_a_file_collected_otherwise_and_leaves_it_whole(tmp_path):
    from phoenix.robomimic_io import DatasetError

    out = tmp_path / "one.hdf5"
    collect(CollectConfig(task="Lift", n=1, out=out, image_size=32, cameras=("agentview",)))
    before = out.read_bytes()
    other = demos.Perturbation(noise=0.2)
    with pytest.raises(DatasetError, match="other settings .*env_args"):
        collect(CollectConfig(task="Lift", n=2, out=out, image_size=32, cameras=("agentview",), perturbation=other, resume=True))
    with pytest.raises(DatasetError, match="--seed: 0 there, 5 now"):
        collect(CollectConfig(task="Lift", n=2, out=out, seed=5, image_size=32, cameras=("agentview",), resume=True))
    assert out.read_bytes() == before
    result = runner.invoke(app, ["demos", "collect", "--task", "Lift", "--n", "2", "--out", str(out), "--resume", "--overwrite"])
    assert result.exit_code == 2 and "pass one" in result.output
    result = runner.invoke(app, ["demos", "collect", "--task", "Lift", "--n", "2", "--out", str(out), "--resume", "--image-size", "48"])
    assert result.exit_code == 2 and "other settings" in result.output
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"not hdf5")
    result = runner.invoke(app, ["demos", "collect", "--task", "Lift", "--n", "1", "--out", str(junk), "--resume"])
    assert result.exit_code == 2 and "cannot reopen" in result.output and junk.read_bytes() == b"not hdf5"


def test_perturbed_demos_record_the_expert_action_and_replay_the_executed_one(tmp_path):
    out = tmp_path / "noisy.hdf5"
    perturbation = demos.Perturbation(noise=0.3, burst_prob=0.1)
    summary = collect(CollectConfig(task="Lift", n=1, out=out, image_size=32, cameras=("agentview",), perturbation=perturbation))
    assert summary.kept == 1
    with h5py.File(out) as f:
        meta = json.loads(f["data"].attrs["env_args"])["phoenix"]
        assert meta["perturbation"]["noise"] == pytest.approx(0.3)
        demo = f["data/demo_0"]
        recorded, executed, states = demo["actions"][()], demo["actions_executed"][()], demo["states"][()]
        seed = int(demo.attrs["seed"])
        np.testing.assert_array_equal(demo["motion_index"][()], annotate_actions(recorded))
    assert np.abs(recorded[:, :3] - executed[:, :3]).mean() > 0.05  # the pushes really happened
    np.testing.assert_array_equal(recorded[:, 6], executed[:, 6])  # the gripper is never perturbed
    # The recorded actions are what the clean expert says from each recorded state.
    from services.simulator.experts import make_expert

    env = TaskEnv("Lift", cameras=())
    try:
        env.reset(seed)
        expert = make_expert("Lift")
        for t in (0, len(states) // 2):
            env.set_sim_state(states[t])
            np.testing.assert_allclose(expert.act(env.privileged())[6], recorded[t, 6])
        # ... and the executed ones replay the episode to its success.
        env.reset(seed)
        env.set_sim_state(states[0])
        success = False
        for action in executed:
            *_, success = env.step(action)
        assert success
    finally:
        env.close()


def test_collect_cli_refuses_unknown_tasks_and_existing_files(tmp_path):
    result = runner.invoke(app, ["demos", "collect", "--task", "Nope", "--n", "1", "--out", str(tmp_path / "x.hdf5")])
    assert result.exit_code == 2 and "unknown task 'Nope'" in result.output
    existing = tmp_path / "exists.hdf5"
    existing.write_bytes(b"keep me")
    result = runner.invoke(app, ["demos", "collect", "--task", "Lift", "--n", "1", "--out", str(existing)])
    assert result.exit_code == 2 and "--overwrite" in result.output and "--resume" in result.output
    assert existing.read_bytes() == b"keep me"


def test_probes_are_clean_one_tick_moves_marked_in_the_file(tmp_path):
    out = tmp_path / "probes.hdf5"
    perturbation = demos.Perturbation(noise=0.2, burst_prob=0.05, probe_prob=0.5)
    collect(CollectConfig(task="Lift", n=1, out=out, image_size=32, cameras=("agentview",), perturbation=perturbation))
    with h5py.File(out) as f:
        meta = json.loads(f["data"].attrs["env_args"])["phoenix"]
        assert demos.Perturbation.from_dict(meta["perturbation"]) == perturbation
        demo = f["data/demo_0"]
        probes, executed = demo["probes"][()].astype(bool), demo["actions_executed"][()]
    steps = np.flatnonzero(probes)
    assert len(steps) >= 8
    starts = [s for s in steps if s % 4 == 0]
    assert set(steps) == {s + k for s in starts for k in range(4) if s + k < len(probes)}  # whole ticks from a tick
    for s in starts:
        window = executed[s : s + 4]
        np.testing.assert_array_equal(window, np.repeat(window[:1], len(window), 0))  # no noise on a probe
        index = int(annotate_actions(window)[0])
        if len(window) == 4:
            expected = np.sign(window[0, :3]) * (np.abs(window[0, :3]) > 1e-9)
            np.testing.assert_array_equal(np.asarray(direction_vector(index)), expected)  # a vocabulary direction


def test_bad_probe_settings_are_named():
    with pytest.raises(ValueError, match="probe_prob"):
        demos.Perturbation(probe_prob=1.5).validate()
    with pytest.raises(ValueError, match="probe_scale"):
        demos.Perturbation(probe_scale=(0.5, 0.2)).validate()
