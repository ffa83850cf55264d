"""`phoenix data mpm`: LLaVA conversation JSON + images from annotated demos, held out by demo."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from phoenix.robomimic_io import DatasetError
from phoenix.vocabulary import VOCABULARY
from services.mpm.data import BuildConfig, build_mpm_dataset, load_split, split_demos
from support.mpm import TASK, write_demo_file

ROOT = Path(__file__).resolve().parents[1]
QUESTION = f"<image>\nSuppose you are the robot to {TASK}, what would you do next?"


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory) -> Path:
    return write_demo_file(tmp_path_factory.mktemp("demos") / "lift_demos.hdf5", n_demos=5, steps=18)


def _build(demos, out, **kw):
    return build_mpm_dataset(BuildConfig(tuple(demos), out, **kw), progress=False)


def test_one_sample_per_tick_in_llava_format(demo_file, tmp_path):
    summary = _build([demo_file], tmp_path / "ds", image_size=48, heldout_fraction=0.2)
    train = json.loads((tmp_path / "ds" / "train.json").read_text())
    heldout = json.loads((tmp_path / "ds" / "heldout.json").read_text())
    ticks_per_demo = len(range(0, 18, 4))  # steps 0, 4, 8, 12, 16
    assert len(train) + len(heldout) == 5 * ticks_per_demo
    assert summary.counts == {"train": len(train), "heldout": len(heldout)}
    with h5py.File(demo_file) as f:
        for entry in train + heldout:
            assert set(entry) >= {"id", "image", "conversations"}
            human, gpt = entry["conversations"]
            assert human == {"from": "human", "value": QUESTION}
            assert gpt["from"] == "gpt" and gpt["value"] in VOCABULARY
            demo = entry["demo"].split("/")[1]
            assert entry["step"] % 4 == 0
            assert gpt["value"] == VOCABULARY[int(f["data"][demo]["motion_index"][entry["step"]])]
            image = np.asarray(Image.open(tmp_path / "ds" / entry["image"]))
            # Same size as the source: the stored frame itself, not flipped, not another step's.
            np.testing.assert_array_equal(image, f["data"][demo]["obs/agentview_image"][entry["step"]])


def test_labels_option_reads_another_instruction_dataset(tmp_path):
    path = write_demo_file(tmp_path / "relabelled.hdf5", n_demos=2, steps=9)
    with h5py.File(path, "a") as f:
        for key in ("demo_0", "demo_1"):
            f[f"data/{key}"].create_dataset("motion_index_oracle", data=np.full(9, 7, np.int64))
    _build([path], tmp_path / "ds", image_size=32, heldout_fraction=0.5, labels="motion_index_oracle")
    rows = json.loads((tmp_path / "ds" / "train.json").read_text()) + json.loads((tmp_path / "ds" / "heldout.json").read_text())
    assert {r["conversations"][1]["value"] for r in rows} == {VOCABULARY[7]}
    assert json.loads((tmp_path / "ds" / "dataset.json").read_text())["labels"] == "motion_index_oracle"
    with pytest.raises(DatasetError, match="has no motion_index_other; run `phoenix demos relabel"):
        _build([path], tmp_path / "ds2", image_size=32, labels="motion_index_other")


def test_held_out_split_is_by_demonstration(demo_file, tmp_path):
    _build([demo_file], tmp_path / "ds", image_size=32, heldout_fraction=0.4, seed=3)
    train = {e["demo"] for e in json.loads((tmp_path / "ds" / "train.json").read_text())}
    heldout = {e["demo"] for e in json.loads((tmp_path / "ds" / "heldout.json").read_text())}
    assert len(heldout) == 2 and len(train) == 3 and not train & heldout
    meta = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert sorted(f"lift_demos/{d}" for d in meta["sources"][0]["heldout_demos"]) == sorted(heldout)
    # Seeded: the same seed picks the same demos, another seed may not.
    keys = [f"demo_{i}" for i in range(20)]
    assert split_demos(keys, 0.2, 3, demo_file) == split_demos(keys, 0.2, 3, demo_file)
    assert len(split_demos(keys, 0.2, 3, demo_file)) == 4


def test_images_resized_and_upscaling_recorded(demo_file, tmp_path):
    small = _build([demo_file], tmp_path / "small", image_size=24)
    assert not small.sources[0].upscaled
    big = _build([demo_file], tmp_path / "big", image_size=64)
    assert big.sources[0].upscaled and big.sources[0].image_size == 48
    samples = load_split(tmp_path / "big", "train")
    assert all(s.image.shape == (64, 64, 3) for s in samples)


def test_train_stride_adds_frames_to_training_only(demo_file, tmp_path):
    ticks = _build([demo_file], tmp_path / "ticks", heldout_fraction=0.2)
    dense = _build([demo_file], tmp_path / "dense", heldout_fraction=0.2, train_stride=1)
    assert dense.counts["heldout"] == ticks.counts["heldout"]
    assert dense.counts["train"] == 4 * 18  # 4 training demos, every step
    assert ticks.counts["train"] == 4 * 5


def test_label_lead_labels_each_frame_with_a_later_steps_instruction(demo_file, tmp_path):
    _build([demo_file], tmp_path / "lead", heldout_fraction=0.2, train_stride=1, label_lead=2)
    rows = json.loads((tmp_path / "lead" / "train.json").read_text()) + json.loads((tmp_path / "lead" / "heldout.json").read_text())
    with h5py.File(demo_file) as f:
        for row in rows:
            labels = f["data"][row["demo"].split("/")[1]]["motion_index"][()]
            assert row["motion_index"] == int(labels[min(row["step"] + 2, len(labels) - 1)])
    assert json.loads((tmp_path / "lead" / "dataset.json").read_text())["label_lead"] == 2


def test_two_files_two_tasks(demo_file, tmp_path):
    other = write_demo_file(tmp_path / "stack_demos.hdf5", n_demos=3, steps=8, description="stack the red cube on the green cube")
    _build([demo_file, other], tmp_path / "ds")
    entries = json.loads((tmp_path / "ds" / "train.json").read_text()) + json.loads((tmp_path / "ds" / "heldout.json").read_text())
    questions = {e["conversations"][0]["value"] for e in entries}
    assert questions == {QUESTION, "<image>\nSuppose you are the robot to stack the red cube on the green cube, what would you do next?"}


@pytest.mark.parametrize(
    "make, kwargs, message",
    [
        (dict(annotate=False), {}, "phoenix annotate"),
        (dict(description=None), {}, "--task-text"),
        ({}, dict(camera="robot0_eye_in_hand"), "no obs/robot0_eye_in_hand_image"),
    ],
)
def test_unusable_files_are_refused_with_the_reason(tmp_path, make, kwargs, message):
    path = write_demo_file(tmp_path / "bad.hdf5", n_demos=2, steps=8, **make)
    with pytest.raises(DatasetError, match=message):
        _build([path], tmp_path / "out", **kwargs)


def test_other_vocabulary_and_task_text_override(tmp_path):
    path = write_demo_file(tmp_path / "d.hdf5", n_demos=2, steps=8, description=None)
    summary = _build([path], tmp_path / "ok", task_text="lift the cube")
    assert summary.sources[0].description == "lift the cube"
    with h5py.File(path, "r+") as f:
        f["data"].attrs["motion_vocabulary_hash"] = "ffffffffffffffff"
    with pytest.raises(DatasetError, match="another motion vocabulary"):
        _build([path], tmp_path / "bad", task_text="lift the cube")


def test_refuses_to_overwrite_without_flag(demo_file, tmp_path):
    _build([demo_file], tmp_path / "ds")
    with pytest.raises(DatasetError, match="--overwrite"):
        _build([demo_file], tmp_path / "ds")
    _build([demo_file], tmp_path / "ds", overwrite=True)
    (tmp_path / "notmine").mkdir()
    (tmp_path / "notmine" / "precious.txt").write_text("x")
    with pytest.raises(DatasetError, match="not an MPM dataset"):
        _build([demo_file], tmp_path / "notmine", overwrite=True)
    assert (tmp_path / "notmine" / "precious.txt").exists()


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "phoenix.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_cli_builds_and_exits_2_with_a_message(demo_file, tmp_path):
    ok = _cli("data", "mpm", "--demos", str(demo_file), "--out", str(tmp_path / "ds"), "--image-size", "32")
    assert ok.returncode == 0, ok.stderr
    assert "held-out" in ok.stdout and (tmp_path / "ds" / "dataset.json").is_file()
    not_hdf5 = tmp_path / "junk.hdf5"
    not_hdf5.write_text("not hdf5")
    junk = _cli("data", "mpm", "--demos", str(not_hdf5), "--out", str(tmp_path / "z"))
    assert junk.returncode == 2 and "not a readable HDF5" in junk.stderr and "Traceback" not in junk.stderr


def test_cli_takes_several_files_after_one_flag(demo_file, tmp_path):
    other = write_demo_file(tmp_path / "other_demos.hdf5", n_demos=2, steps=9)
    ok = _cli("data", "mpm", "--demos", str(demo_file), str(other), "--out", str(tmp_path / "ds"), "--image-size", "32")
    assert ok.returncode == 0, ok.stderr
    sources = json.loads((tmp_path / "ds" / "dataset.json").read_text())["sources"]
    assert [Path(s["path"]).name for s in sources] == ["lift_demos.hdf5", "other_demos.hdf5"]
    bad = _cli("data", "mpm", "--demos", str(demo_file), "--out", str(tmp_path / "ds2"), "--image-sise", "32")
    assert bad.returncode == 2 and "--image-sise" in bad.stderr


def test_missing_and_duplicate_files_are_refused(demo_file, tmp_path):
    with pytest.raises(DatasetError, match="no such file"):
        _build([tmp_path / "nope.hdf5"], tmp_path / "a")
    with pytest.raises(DatasetError, match="distinct names"):
        _build([demo_file, demo_file], tmp_path / "b")
    with pytest.raises(DatasetError, match="no demonstration files"):
        _build([], tmp_path / "c")
