"""`phoenix train mpm` and `phoenix eval mpm` as commands, and the evaluation metrics."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from phoenix.vocabulary import VOCABULARY, decompose, index_of
from services.mpm.data import BuildConfig, build_mpm_dataset
from services.mpm.evaluation import majority_baseline, part_accuracies
from support.mpm import write_demo_file

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "phoenix.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("mpm_cli")
    demos = write_demo_file(root / "lift.hdf5", n_demos=4, steps=12, image_size=64)
    build_mpm_dataset(BuildConfig((demos,), root / "ds", image_size=64, heldout_fraction=0.25), progress=False)
    return root / "ds"


def test_train_resume_init_from_and_eval_commands(dataset, tmp_path):
    run = tmp_path / "run"
    first = _cli("train", "mpm", "--data", str(dataset), "--out", str(run), "--preset", "cpu",
                 "--batch-size", "4", "--epochs", "2", "--max-steps", "2", "--tower-lr-scale", "0.5", "--threads", "0")
    assert first.returncode == 0, first.stderr[-2000:]
    # 3 training demos x 3 ticks = 9 samples, batch 4: 3 steps per epoch, 6 in all.
    assert "2/6 steps" in first.stdout
    assert (run / "loss_curve.png").is_file() and (run / "model" / "model.safetensors").is_file()
    # the progress bar, with the threads `--threads 0` took: the cores idle at the start
    assert re.search(r"train mpm \(cpu, [1-9]\d* threads?\)", first.stderr), first.stderr[-500:]

    again = _cli("train", "mpm", "--data", str(dataset), "--out", str(run))
    assert again.returncode == 2 and "--resume" in again.stderr

    # --resume keeps the run's own schedule (batch 4, 2 epochs) without being told again.
    resumed = _cli("train", "mpm", "--data", str(dataset), "--out", str(run), "--resume")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "6/6 steps" in resumed.stdout
    log = json.loads((run / "train_log.json").read_text())
    assert [h["step"] for h in log["history"]] == [1, 2, 3, 4, 5, 6]
    assert log["preset"]["tower_lr_scale"] == 0.5 and log["tower_pretraining"]["epochs"] == 8  # the cpu recipe

    # --init-from in-process (one command less to start): the child starts from the parent.
    from services.mpm.training import MPMTrainConfig, train_mpm

    child = train_mpm(MPMTrainConfig(dataset, tmp_path / "child", batch_size=4, max_steps=1, init_from=run, progress=False))
    assert json.loads((child.model_dir / "phoenix_mllm.json").read_text())["extra"]["init_from"] == str(run)
    assert child.history[0]["loss"] < log["history"][0]["loss"]

    out = tmp_path / "eval"
    ev = _cli("eval", "mpm", "--checkpoint", str(run), "--data", str(dataset), "--decoding", "both", "--out", str(out))
    assert ev.returncode == 0, ev.stderr[-2000:]
    for mode in ("scored", "greedy"):
        report = json.loads((out / f"eval_heldout_{mode}.json").read_text())
        assert report["samples"] == 3  # 1 held-out demo x 3 ticks
        for key in ("top1", "direction_accuracy", "majority_baseline", "in_vocabulary_rate"):
            assert 0.0 <= report[key] <= 1.0
        assert report["gripper_accuracy"] is None or 0.0 <= report["gripper_accuracy"] <= 1.0
        assert sum(map(sum, report["confusion"])) == 3
        assert (out / f"confusion_heldout_{mode}.png").stat().st_size > 5000
    assert json.loads((out / "eval_heldout_scored.json").read_text())["in_vocabulary_rate"] == 1.0


def test_train_and_eval_errors_exit_2_with_messages(dataset, tmp_path):
    paper = _cli("train", "mpm", "--data", str(dataset), "--out", str(tmp_path / "p"), "--preset", "paper")
    assert paper.returncode == 2 and "--base" in paper.stderr
    no_data = _cli("train", "mpm", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "q"))
    assert no_data.returncode == 2 and "phoenix data mpm" in no_data.stderr
    bad_ckpt = _cli("eval", "mpm", "--checkpoint", str(tmp_path / "none"), "--data", str(dataset))
    assert bad_ckpt.returncode == 2 and "no such checkpoint" in bad_ckpt.stderr
    bad_scale = _cli("train", "mpm", "--data", str(dataset), "--out", str(tmp_path / "r"), "--tower-lr-scale", "2")
    assert bad_scale.returncode == 2 and "--tower-lr-scale" in bad_scale.stderr
    for result in (paper, no_data, bad_ckpt, bad_scale):
        assert "Traceback" not in result.stderr


def test_part_accuracies_follow_the_vocabulary_structure():
    fl_open = index_of("I need to move arm forward and left with gripper open.")
    fl_closed = index_of("I need to move arm forward and left with gripper closed.")
    f_open = index_of("I need to move arm forward with gripper open.")
    slight = 0
    # Same directions, other gripper: direction right, gripper wrong.
    assert part_accuracies([fl_open], [fl_closed]) == (1.0, 0.0)
    # Same gripper, other directions.
    assert part_accuracies([fl_open], [f_open]) == (0.0, 1.0)
    # The slight adjustment has no gripper: it is left out of the gripper part (none left: undefined)...
    d, g = part_accuracies([slight], [slight])
    assert d == 1.0 and math.isnan(g)
    d, g = part_accuracies([slight, fl_open], [slight, slight])
    assert d == 0.5 and g == 0.0  # ...and predicting it for a gripper target is a gripper miss
    # Consistency with decompose over the whole vocabulary: identity predictions are perfect.
    every = list(range(len(VOCABULARY)))
    assert part_accuracies(every, every) == (1.0, 1.0)
    assert all(decompose(i)[1] is not None for i in every[1:])


def test_majority_baseline_is_per_task():
    train_tasks = ["Lift"] * 3 + ["Stack"] * 3
    train_targets = [1, 1, 2, 5, 5, 6]
    assert majority_baseline(["Lift", "Stack", "Stack"], [1, 5, 6], train_tasks, train_targets) == pytest.approx(2 / 3)


def test_presets_round_trip_through_their_json():
    from phoenix.mllm.presets import PRESETS, TrainPreset

    for preset in PRESETS.values():
        assert TrainPreset.from_json(json.loads(json.dumps(preset.to_json()))) == preset


def test_every_train_option_is_a_field_of_the_run_config():
    import dataclasses
    import inspect

    from services.mpm.cli import train_mpm_command
    from services.mpm.training import MPMTrainConfig

    fields = {f.name for f in dataclasses.fields(MPMTrainConfig)}
    assert set(inspect.signature(train_mpm_command).parameters) <= fields
    config = MPMTrainConfig(Path("ds"), Path("run"))
    assert config.preset == "cpu" and config.epochs is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.epochs = 3


def test_an_mpm_records_the_camera_it_learned_from_and_is_shown_it(tmp_path):
    import h5py
    import numpy as np

    from orchestrator.local import MPMInstructor, checkpoint_camera
    from orchestrator.rollout import Frame
    from phoenix.mllm.checkpoint import MLLMMeta
    from services.mpm.training import MPMTrainConfig, train_mpm

    demos = write_demo_file(tmp_path / "lift.hdf5", n_demos=4, steps=12, image_size=64)
    with h5py.File(demos, "a") as f:  # a wrist view beside agentview: the agentview frames, mirrored
        for key in f["data"]:
            obs = f["data"][key]["obs"]
            obs.create_dataset("robot0_eye_in_hand_image", data=obs["agentview_image"][()][:, :, ::-1])
    data = tmp_path / "ds_wrist"
    build_mpm_dataset(BuildConfig((demos,), data, image_size=64, heldout_fraction=0.25, camera="robot0_eye_in_hand"),
                      progress=False)
    run = train_mpm(MPMTrainConfig(data, tmp_path / "run", batch_size=4, max_steps=1, tower_pretrain_epochs=0,
                                   progress=False))
    assert MLLMMeta.load(run.model_dir).camera == "robot0_eye_in_hand" == checkpoint_camera(tmp_path / "run")

    instructor = MPMInstructor(run.model_dir, "lift the red cube")
    assert instructor.camera == "robot0_eye_in_hand"
    assert MPMInstructor(run.model_dir, "lift the red cube", camera="agentview").camera == "agentview"  # an explicit camera wins
    image = np.zeros((64, 64, 3), np.uint8)
    proprio = np.zeros(9, np.float32)
    assert 0 <= instructor.next_instruction(None, Frame({"robot0_eye_in_hand": image}, proprio, 0)) < len(VOCABULARY)
    with pytest.raises(KeyError):  # never silently shown another camera's frame
        instructor.next_instruction(None, Frame({"agentview": image}, proprio, 0))

    # A checkpoint from before the camera was recorded learned from agentview.
    meta = MLLMMeta.load(run.model_dir)
    assert MLLMMeta(meta.purpose, meta.preset, meta.vocabulary_hash).camera == "agentview"
