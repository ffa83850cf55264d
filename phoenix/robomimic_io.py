"""Reading and annotating robomimic-format HDF5 files (ours, robomimic's and MimicGen's).

Layout: `data` group with `env_args` (JSON attr) and `total`; `data/demo_i` groups with
`actions` (T, 7), `states`, `rewards`, `dones`, `obs/...`. We add per demo `motion_index` (T,)
and on `data` the attributes `motion_vocabulary` (JSON list in index order), `motion_threshold`,
`motion_window` and `motion_vocabulary_hash`, so each file says how to read its labels.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np

from phoenix.annotation import DEFAULT_THRESHOLD, DEFAULT_WINDOW, annotate_actions
from phoenix.vocabulary import VOCABULARY, vocabulary_hash


class DatasetError(ValueError):
    """A file that is not a usable robomimic dataset; the message says why."""


def demo_keys(data: h5py.Group) -> list[str]:
    """demo_* keys in numeric order (demo_2 before demo_10)."""
    keys = [k for k in data.keys() if re.fullmatch(r"demo_\d+", k)]
    return sorted(keys, key=lambda k: int(k.split("_")[1]))


def open_dataset(path: Path | str, mode: str = "r") -> h5py.File:
    """Open an HDF5 file, turning a missing or unreadable file into a DatasetError."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        return h5py.File(path, mode)
    except OSError as exc:
        raise DatasetError(f"{path}: not a readable HDF5 file ({exc})") from None


def read_env_args(data: h5py.Group) -> dict:
    """The `data` group's `env_args` as a dict, with `phoenix` (our task metadata: task, variant,
    description) always a dict; {} pieces where the attribute is missing or not JSON objects."""
    try:
        env_args = json.loads(data.attrs.get("env_args", "{}"))
    except (json.JSONDecodeError, TypeError):
        env_args = {}
    if not isinstance(env_args, dict):
        env_args = {}
    if not isinstance(env_args.get("phoenix"), dict):
        env_args["phoenix"] = {}
    return env_args


def check_vocabulary(data: h5py.Group, path: Path | str) -> None:
    """Refuse a file annotated with another motion vocabulary."""
    vocab = read_vocabulary(data)
    if vocab is not None and list(vocab) != list(VOCABULARY):
        raise DatasetError(f"{path}: annotated with a different motion vocabulary; re-annotate it with `phoenix annotate {path}`")


def open_data_group(f: h5py.File, path: Path | str) -> h5py.Group:
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        raise DatasetError(f"{path}: no 'data' group; not a robomimic-format file")
    return f["data"]


def write_motion_metadata(data: h5py.Group, threshold: float, window: int) -> None:
    data.attrs["motion_vocabulary"] = json.dumps(list(VOCABULARY))
    data.attrs["motion_vocabulary_hash"] = vocabulary_hash()
    data.attrs["motion_threshold"] = float(threshold)
    data.attrs["motion_window"] = int(window)


def write_motion_index(demo: h5py.Group, motion_index: np.ndarray) -> None:
    if "motion_index" in demo:
        del demo["motion_index"]
    demo.create_dataset("motion_index", data=np.asarray(motion_index, dtype=np.int64))


def annotate_file(
    path: Path | str, threshold: float = DEFAULT_THRESHOLD, window: int = DEFAULT_WINDOW
) -> dict[str, int]:
    """Write `motion_index` into every demo of a robomimic file; returns steps per demo.

    Every demo is checked before anything is written, so a bad file is left untouched.
    """
    with open_dataset(path, "r+") as f:
        data = open_data_group(f, path)
        keys = demo_keys(data)
        if not keys:
            raise DatasetError(f"{path}: 'data' has no demo_* groups")
        labels: dict[str, np.ndarray] = {}
        for key in keys:
            if "actions" not in data[key]:
                raise DatasetError(f"{path}: {key} has no 'actions' dataset")
            actions = data[key]["actions"][()]
            if actions.ndim != 2 or actions.shape[1] < 7:
                raise DatasetError(f"{path}: {key}/actions has shape {actions.shape}, expected (T, 7)")
            if not np.isfinite(actions).all():
                raise DatasetError(f"{path}: {key}/actions contains NaN or inf")
            labels[key] = annotate_actions(actions, threshold, window)
        for key, motion_index in labels.items():
            write_motion_index(data[key], motion_index)
        write_motion_metadata(data, threshold, window)
    return {k: len(v) for k, v in labels.items()}


def read_vocabulary(data: h5py.Group) -> list[str] | None:
    raw = data.attrs.get("motion_vocabulary")
    return None if raw is None else json.loads(raw)
