"""`phoenix annotate` on robomimic-format files made here (the layout robomimic and MimicGen ship)."""

import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from phoenix.annotation import annotate_actions
from phoenix.cli import app
from phoenix.robomimic_io import DatasetError, annotate_file, demo_keys
from phoenix.vocabulary import VOCABULARY, vocabulary_hash

runner = CliRunner()


def make_robomimic_file(path, lengths=(30, 17, 9)):
    rng = np.random.default_rng(1)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        data.attrs["total"] = sum(lengths)
        for i, n in enumerate(lengths):
            demo = data.create_group(f"demo_{i}")
            demo.create_dataset("actions", data=rng.uniform(-1, 1, (n, 7)))
            demo.create_dataset("states", data=rng.normal(size=(n, 10)))
            demo.create_group("obs").create_dataset("robot0_eef_pos", data=rng.normal(size=(n, 3)))
        f.create_group("mask").create_dataset("train", data=np.array([b"demo_0", b"demo_1"]))
    return path


def test_annotate_writes_labels_vocabulary_and_threshold(tmp_path):
    path = make_robomimic_file(tmp_path / "lift.hdf5")
    result = runner.invoke(app, ["annotate", str(path), "--threshold", "0.4"])
    assert result.exit_code == 0, result.output
    with h5py.File(path) as f:
        data = f["data"]
        assert json.loads(data.attrs["motion_vocabulary"]) == list(VOCABULARY)
        assert data.attrs["motion_threshold"] == pytest.approx(0.4)
        assert data.attrs["motion_window"] == 4
        assert data.attrs["motion_vocabulary_hash"] == vocabulary_hash()
        for key in demo_keys(data):
            actions = data[key]["actions"][()]
            np.testing.assert_array_equal(data[key]["motion_index"][()], annotate_actions(actions, 0.4))
        assert "mask" in f and data.attrs["total"] == 56  # the rest of the file is untouched


def test_annotating_twice_replaces_the_labels(tmp_path):
    path = make_robomimic_file(tmp_path / "lift.hdf5")
    annotate_file(path, threshold=0.3)
    annotate_file(path, threshold=5.0)  # nothing is dominant at 5.0
    with h5py.File(path) as f:
        assert (f["data/demo_0/motion_index"][()] == 0).all()


def test_demo_keys_are_in_numeric_order(tmp_path):
    path = make_robomimic_file(tmp_path / "many.hdf5", lengths=[3] * 12)
    with h5py.File(path) as f:
        assert demo_keys(f["data"])[:3] == ["demo_0", "demo_1", "demo_2"]
        assert demo_keys(f["data"])[-1] == "demo_11"


def test_a_bad_demo_leaves_the_file_untouched(tmp_path):
    path = make_robomimic_file(tmp_path / "bad.hdf5")
    with h5py.File(path, "r+") as f:
        del f["data/demo_2/actions"]
        f["data/demo_2"].create_dataset("actions", data=np.full((5, 7), np.nan))
    with pytest.raises(DatasetError, match="demo_2/actions contains NaN"):
        annotate_file(path)
    with h5py.File(path) as f:
        assert "motion_index" not in f["data/demo_0"]
        assert "motion_vocabulary" not in f["data"].attrs


@pytest.mark.parametrize(
    "setup, message",
    [
        ("missing", "no such file"),
        ("not_hdf5", "not a readable HDF5 file"),
        ("no_data", "no 'data' group"),
        ("no_demos", "no demo_* groups"),
        ("wrong_shape", "expected (T, 7)"),
    ],
)
def test_bad_files_get_a_clear_error_and_exit_code_2(tmp_path, setup, message):
    path = tmp_path / "x.hdf5"
    if setup == "not_hdf5":
        path.write_text("hello")
    elif setup == "no_data":
        h5py.File(path, "w").close()
    elif setup == "no_demos":
        with h5py.File(path, "w") as f:
            f.create_group("data")
    elif setup == "wrong_shape":
        with h5py.File(path, "w") as f:
            f.create_group("data/demo_0").create_dataset("actions", data=np.zeros((5, 3)))
    result = runner.invoke(app, ["annotate", str(path)])
    assert result.exit_code == 2
    assert message in result.output
