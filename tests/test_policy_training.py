"""Dataset sampling, the training workspace (seed, EMA, checkpoints, resume) and
`phoenix train policy`, on tiny synthetic robomimic files."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from phoenix.cli import app
from phoenix.robomimic_io import DatasetError
from services.policy.configuration import PolicyConfig, TrainConfig
from services.policy.dataset import load_demos
from support.policy_data import write_synthetic_dataset
from services.policy.training import TrainingWorkspace, batch_steps, learning_rate

torch.set_num_threads(1)
cli = CliRunner()


def tiny_model(**overrides) -> PolicyConfig:
    """Smaller than the cpu preset so a test step takes milliseconds."""
    values = dict(
        conv_channels=(8, 8, 8), keypoints=8, image_feature_dim=16, proprio_feature_dim=16, obs_feature_dim=32,
        motion_dim=32, down_dims=(16, 32), step_embed_dim=16, obs_blocks=1, image_size=32, temporal_heads=2,
    )
    values.update(overrides)
    return PolicyConfig(**values).validate()


def tiny_train(**overrides) -> TrainConfig:
    values = dict(steps=6, batch_size=8, warmup_steps=2, checkpoint_every=3, log_every=1, threads=1)
    values.update(overrides)
    return TrainConfig(**values)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy_data")
    a = write_synthetic_dataset(root / "a.hdf5", demos=3, steps=20, image_size=32, seed=1, task="TaskA")
    b = write_synthetic_dataset(root / "b.hdf5", demos=2, steps=16, image_size=32, seed=2, task="TaskB")
    return a, b


# -- dataset ------------------------------------------------------------------------------------
def test_samples_take_history_chunk_and_the_instruction_at_the_chunk_start(files):
    data = load_demos(list(files), image_size=32)
    assert len(data) == 3 * 20 + 2 * 16 and data.tasks == ["TaskA", "TaskB"]
    with h5py.File(files[0]) as f:
        demo1 = f["data/demo_1"]
        actions, motion = demo1["actions"][()], demo1["motion_index"][()]
        images = demo1["obs/agentview_image"][()]
        eef = demo1["obs/robot0_eef_pos"][()]
    first = 20  # demo_1 starts after demo_0's 20 steps
    batch = data.batch(np.array([first, first + 1, first + 10, first + 19]), history=3, chunk=4)
    assert batch["images"].shape == (4, 3, 32, 32, 3) and batch["images"].dtype == torch.uint8
    # At the demo's first step the history repeats that step (never the previous demo's frames).
    for k in range(3):
        np.testing.assert_array_equal(batch["images"][0, k].numpy(), images[0])
    np.testing.assert_array_equal(batch["images"][1, 1].numpy(), images[0])
    np.testing.assert_array_equal(batch["images"][2].numpy(), images[8:11])
    np.testing.assert_allclose(batch["proprio"][2, -1, :3].numpy(), eef[10], rtol=1e-6)
    # The chunk is the next 4 actions; at the end the last one repeats.
    np.testing.assert_allclose(batch["actions"][2].numpy(), actions[10:14], rtol=1e-6)
    np.testing.assert_allclose(batch["actions"][3].numpy(), np.repeat(actions[19:20], 4, 0), rtol=1e-6)
    assert batch["motion"].tolist() == [motion[0], motion[1], motion[10], motion[19]]


def test_probe_ticks_become_samples_of_the_executed_move(tmp_path):
    from phoenix.annotation import annotate_actions

    path = write_synthetic_dataset(tmp_path / "p.hdf5", demos=2, steps=12, image_size=32, seed=3)
    with h5py.File(path, "a") as f:
        for key in ("demo_0", "demo_1"):
            demo = f[f"data/{key}"]
            executed = demo["actions"][()].copy()
            probes = np.zeros(12, np.uint8)
            probes[4:8] = 1  # one probe on the second tick: a clean move left, gripper open
            executed[4:8, :3], executed[4:8, 6] = [0.0, -0.6, 0.0], -1.0
            if key == "demo_1":
                probes[10:12] = 1  # cut short by the episode's end: no sample
            demo.create_dataset("actions_executed", data=executed)
            demo.create_dataset("probes", data=probes)
    data = load_demos([path], image_size=32)
    assert data.steps == 24 and len(data) == 26 and data.probe_step.tolist() == [4, 12 + 4]
    left_open = int(annotate_actions(np.tile([0, -0.6, 0, 0, 0, 0, -1.0], (4, 1)))[0])
    batch = data.batch(np.array([5, 24, 25]), history=2, chunk=4)
    assert batch["motion"].tolist()[1:] == [left_open, left_open]
    np.testing.assert_allclose(batch["actions"][2, :, 1].numpy(), -0.6)
    with h5py.File(path) as f:
        images = f["data/demo_1/obs/agentview_image"][()]
        np.testing.assert_allclose(batch["actions"][0].numpy(), f["data/demo_0/actions"][5:9], rtol=1e-6)
    np.testing.assert_array_equal(batch["images"][2].numpy(), images[3:5])  # the history up to the probe's tick
    assert data.motion_histogram().sum() == 26


def test_probes_without_executed_actions_are_refused(tmp_path):
    path = write_synthetic_dataset(tmp_path / "q.hdf5", demos=1, steps=8, image_size=32, seed=4)
    with h5py.File(path, "a") as f:
        f["data/demo_0"].create_dataset("probes", data=np.ones(8, np.uint8))
    with pytest.raises(DatasetError, match="demo_0 has 'probes' but no 'actions_executed'"):
        load_demos([path], image_size=32)


def test_max_demos_per_file(files):
    data = load_demos(list(files), image_size=32, max_demos_per_file=1)
    assert len(data) == 20 + 16 and [s.demos for s in data.sources] == [1, 1]


def _broken(tmp_path, change):
    path = write_synthetic_dataset(tmp_path / "bad.hdf5", demos=2, steps=8, image_size=32)
    with h5py.File(path, "r+") as f:
        change(f)
    return path


@pytest.mark.parametrize(
    "change,message",
    [
        (lambda f: f["data/demo_1"].__delitem__("motion_index"), r"demo_1 has no 'motion_index'; annotate the file first"),
        (lambda f: f["data/demo_0/obs"].__delitem__("agentview_image"), r"demo_0/obs lacks agentview_image"),
        (lambda f: f["data/demo_0/obs"].__delitem__("robot0_eef_quat"), r"lacks robot0_eef_quat"),
        (lambda f: f.__delitem__("data"), r"no 'data' group"),
        (lambda f: [f["data"].__delitem__(k) for k in list(f["data"])], r"no demo_\* groups"),
        (lambda f: f["data/demo_0/actions"].__setitem__((3, 2), np.nan), r"NaN"),
        (lambda f: f["data"].attrs.__setitem__("motion_vocabulary", json.dumps(["a", "b"])), r"different motion vocabulary"),
    ],
)
def test_bad_data_files_are_named_with_the_reason(tmp_path, change, message):
    path = _broken(tmp_path, change)
    with pytest.raises(DatasetError, match=message):
        load_demos([path], image_size=32)


def test_wrong_image_size_and_non_hdf5_files(tmp_path, files):
    with pytest.raises(DatasetError, match=r"expected uint8 \(20, 84, 84, 3\)"):
        load_demos([files[0]], image_size=84)
    text = tmp_path / "notes.hdf5"
    text.write_text("hello")
    with pytest.raises(DatasetError, match="not a readable HDF5 file"):
        load_demos([text], image_size=32)
    with pytest.raises(DatasetError, match="no such file"):
        load_demos([tmp_path / "absent.hdf5"], image_size=32)


# -- schedule and sampling ----------------------------------------------------------------------
def test_batches_cover_each_epoch_once_and_depend_only_on_seed_and_step():
    n, b = 50, 8
    epoch = np.concatenate([batch_steps(3, s, b, n) for s in range(n // b)])
    assert len(set(epoch.tolist())) == len(epoch) == (n // b) * b
    np.testing.assert_array_equal(batch_steps(3, 9, b, n), batch_steps(3, 9, b, n))
    assert not np.array_equal(batch_steps(3, 9, b, n), batch_steps(4, 9, b, n))
    cfg = TrainConfig(steps=100, lr=1e-3, warmup_steps=10)
    assert learning_rate(cfg, 0) == pytest.approx(1e-4) and learning_rate(cfg, 9) == pytest.approx(1e-3)
    assert learning_rate(cfg, 100) == pytest.approx(0.0, abs=1e-12) and learning_rate(cfg, 55) == pytest.approx(5e-4)


# -- training -----------------------------------------------------------------------------------
def _weights(directory):
    return load_file(str(directory / "model.safetensors"))


def test_same_seed_same_run_and_resume_continues_exactly(tmp_path, files):
    full = TrainingWorkspace(tiny_model(), tiny_train(steps=6), list(files), tmp_path / "full", progress=False).run()
    again = TrainingWorkspace(tiny_model(), tiny_train(steps=6), list(files), tmp_path / "again", progress=False).run()
    assert full.checkpoint_id == again.checkpoint_id  # identical EMA weights, byte for byte
    other = TrainingWorkspace(tiny_model(), tiny_train(steps=6, seed=1), list(files), tmp_path / "other", progress=False).run()
    assert other.checkpoint_id != full.checkpoint_id

    TrainingWorkspace(tiny_model(), tiny_train(steps=3), list(files), tmp_path / "split", progress=False).run()
    resumed = TrainingWorkspace(tiny_model(), tiny_train(steps=6), list(files), tmp_path / "split", resume=True, progress=False)
    assert resumed.start_step == 3
    result = resumed.run()
    a, b = _weights(tmp_path / "full"), _weights(tmp_path / "split")
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=key)
    assert result.steps == 6 and [s for s, _ in result.history] == [1, 2, 3, 4, 5, 6]


def test_workspace_writes_checkpoints_ema_and_a_loss_curve(tmp_path, files):
    out = tmp_path / "run"
    result = TrainingWorkspace(tiny_model(), tiny_train(steps=6, checkpoint_every=2), list(files), out, progress=False).run()
    names = {p.name for p in out.iterdir()}
    assert {"config.json", "model.safetensors", "training_state.safetensors", "training_state.json", "loss.png"} <= names
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_0000002", "step_0000004"]
    assert (out / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads((out / "config.json").read_text())
    assert meta["step"] == 6 and meta["tasks"] == ["TaskA", "TaskB"] and meta["extra"]["samples"] == 92
    assert sum(meta["extra"]["motion_histogram"]) == 92
    # EMA weights (served) differ from the raw weights (kept for resuming).
    ema, state = _weights(out), load_file(str(out / "training_state.safetensors"))
    key = "codebook.weight"
    assert not torch.allclose(ema[key], state[f"model.{key}"])
    assert any(k.startswith("optim.") for k in state)
    assert result.samples_per_s > 0 and np.isfinite(result.final_loss)


def test_training_lowers_the_loss(tmp_path, files):
    # A wider U-Net than tiny_model's: at 16/32 channels learning takes too many steps for a test.
    result = TrainingWorkspace(
        tiny_model(random_shift=0, down_dims=(32, 64)),
        tiny_train(steps=150, batch_size=16, lr=1e-3, warmup_steps=5, checkpoint_every=1000),
        list(files), tmp_path / "learn", progress=False,
    ).run()
    losses = [loss for _, loss in result.history]
    assert np.mean(losses[-20:]) < 0.9 * np.mean(losses[:20]), (losses[:20], losses[-20:])


# -- CLI ----------------------------------------------------------------------------------------
def test_cli_trains_on_several_files_after_one_data_flag(tmp_path, files):
    out = tmp_path / "cli"
    args = ["train", "policy", "--data", str(files[0]), str(files[1]), "--out", str(out), "--steps", "2",
            "--batch-size", "4", "--threads", "1", "--history", "2", "--quiet"]
    result = cli.invoke(app, args)
    # The cpu preset's 84x84 images do not match the 32x32 synthetic files: a clear error.
    assert result.exit_code == 2 and "expected uint8" in result.output
    big = [write_synthetic_dataset(tmp_path / f"{n}.hdf5", demos=1, steps=10, seed=i, task=n) for i, n in enumerate("AB")]
    args[3:5] = [str(big[0]), str(big[1])]
    result = cli.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "20 samples from 2 demos (A, B)" in result.output and "trained to step 2" in result.output
    assert json.loads((out / "config.json").read_text())["policy"]["history"] == 2
    # Existing checkpoint: refused unless --resume / --overwrite; --resume extends it.
    again = cli.invoke(app, args)
    assert again.exit_code == 2 and "already holds a checkpoint" in again.output
    resumed = cli.invoke(app, [*args[:8], "3", *args[9:], "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert "resuming at step 2" in resumed.output and json.loads((out / "config.json").read_text())["step"] == 3


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--preset", "giant"], "unknown preset 'giant'"),
        (["--condition", "both"], "condition_mode"),
        (["--resume"], "no checkpoint in"),
        (["--bogus", "1"], "unknown option"),
    ],
)
def test_cli_bad_options_exit_2_with_a_message(tmp_path, files, extra, message):
    result = cli.invoke(app, ["train", "policy", "--data", str(files[0]), "--out", str(tmp_path / "x"), "--steps", "1", *extra])
    assert result.exit_code == 2 and message in result.output, result.output


def test_cli_bad_data_files_exit_2(tmp_path):
    missing = cli.invoke(app, ["train", "policy", "--data", str(tmp_path / "nope.hdf5"), "--out", str(tmp_path / "o")])
    assert missing.exit_code == 2 and "no such file" in missing.output
    unannotated = write_synthetic_dataset(tmp_path / "raw.hdf5", demos=1, steps=6)
    with h5py.File(unannotated, "r+") as f:
        del f["data/demo_0/motion_index"]
    result = cli.invoke(app, ["train", "policy", "--data", str(unannotated), "--out", str(tmp_path / "o"), "--steps", "1"])
    assert result.exit_code == 2 and "phoenix annotate" in result.output and "Traceback" not in result.output


def test_sigterm_stops_a_training_as_ctrl_c_does_with_a_resumable_checkpoint(tmp_path):
    """`kill`, `docker stop` and make demo's parallel stages stop a training with SIGTERM."""
    import os
    import re
    import signal
    import subprocess
    import sys

    data = write_synthetic_dataset(tmp_path / "A.hdf5", demos=1, steps=10, task="A")
    out = tmp_path / "termed"
    args = [sys.executable, "-m", "phoenix.cli", "train", "policy", "--data", str(data), "--out", str(out),
            "--batch-size", "4", "--threads", "1"]
    proc = subprocess.Popen([*args, "--steps", "100000"], stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    seen = ""
    while not re.search(r"\| *[2-9]\d*/100000", seen) and proc.poll() is None:  # the bar past step 2
        seen += proc.stderr.read(1)
    proc.send_signal(signal.SIGTERM)
    rest = proc.communicate(timeout=60)[1]
    assert proc.returncode == 130, seen[-1000:] + rest[-1000:]
    assert "continue with --resume" in rest
    step = json.loads((out / "config.json").read_text())["step"]
    assert step >= 2
    resumed = subprocess.run([*args, "--steps", str(step + 1), "--resume", "--quiet"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"resuming at step {step}" in resumed.stdout
