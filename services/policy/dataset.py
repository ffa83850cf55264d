"""robomimic HDF5 demonstrations -> training samples, held in memory.

One sample per demo step t: the H observations t-H+1 .. t (repeating the first frame before the
demo starts), the `chunk` actions t .. t+chunk-1 (repeating the last action past the end) and
`motion_index[t]`, the annotated instruction of the window that starts at t. Everything is read
into RAM once (uint8 images: 200 Lift demos are ~130 MB), so a batch is a numpy gather and no
loader process competes with the model for the two cores.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch

from phoenix.robomimic_io import DatasetError, demo_keys, open_data_group, read_vocabulary
from phoenix.vocabulary import VOCABULARY, VOCABULARY_SIZE

PROPRIO_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


@dataclass
class SourceInfo:
    path: str
    task: str
    demos: int
    steps: int
    threshold: float = 0.3  # the annotation threshold the file's motion_index was made with


@dataclass
class DemoData:
    images: np.ndarray  # (N, S, S, 3) uint8, upright
    proprio: np.ndarray  # (N, 9) float32
    actions: np.ndarray  # (N, 7) float32
    motion: np.ndarray  # (N,) int64
    start: np.ndarray  # (N,) index of the first step of each step's demo
    end: np.ndarray  # (N,) one past the last step of each step's demo
    sources: list[SourceInfo] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def tasks(self) -> list[str]:
        return sorted({s.task for s in self.sources})

    def motion_histogram(self) -> np.ndarray:
        return np.bincount(self.motion, minlength=VOCABULARY_SIZE)

    def indices(self, steps: np.ndarray, history: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
        """(B, H) observation rows and (B, chunk) action rows of the samples at `steps`."""
        steps = np.asarray(steps, dtype=np.int64)
        obs = steps[:, None] + np.arange(-history + 1, 1)[None]
        obs = np.maximum(obs, self.start[steps][:, None])
        act = steps[:, None] + np.arange(chunk)[None]
        act = np.minimum(act, self.end[steps][:, None] - 1)
        return obs, act

    def batch(self, steps: np.ndarray, history: int, chunk: int) -> dict[str, torch.Tensor]:
        obs, act = self.indices(steps, history, chunk)
        return {
            "images": torch.from_numpy(self.images[obs]),  # (B, H, S, S, 3) uint8
            "proprio": torch.from_numpy(self.proprio[obs]),  # (B, H, 9)
            "actions": torch.from_numpy(self.actions[act]),  # (B, chunk, 7)
            "motion": torch.from_numpy(self.motion[np.asarray(steps)]),  # (B,)
        }


def _task_of(data: h5py.Group, path: Path) -> str:
    try:
        env_args = json.loads(data.attrs.get("env_args", "{}"))
    except (json.JSONDecodeError, TypeError):
        return path.stem
    phoenix = env_args.get("phoenix") or {}
    return str(phoenix.get("task") or env_args.get("env_name") or path.stem)


def _read_file(path: Path, image_key: str, image_size: int, max_demos: int | None) -> list[dict[str, np.ndarray]]:
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: not a readable HDF5 file ({exc})") from None
    with f:
        data = open_data_group(f, path)
        vocab = read_vocabulary(data)
        if vocab is not None and list(vocab) != list(VOCABULARY):
            raise DatasetError(f"{path}: annotated with a different motion vocabulary; re-annotate it with `phoenix annotate {path}`")
        keys = demo_keys(data)
        if not keys:
            raise DatasetError(f"{path}: 'data' has no demo_* groups")
        demos = []
        for key in keys[:max_demos]:
            demos.append(_read_demo(data[key], f"{path}: {key}", image_key, image_size, path))
        return demos


def _read_demo(demo: h5py.Group, where: str, image_key: str, image_size: int, path: Path) -> dict[str, np.ndarray]:
    if "actions" not in demo:
        raise DatasetError(f"{where} has no 'actions'")
    if "motion_index" not in demo:
        raise DatasetError(f"{where} has no 'motion_index'; annotate the file first: `phoenix annotate {path}`")
    if "obs" not in demo:
        raise DatasetError(f"{where} has no 'obs' group")
    obs = demo["obs"]
    missing = [k for k in (image_key, *PROPRIO_KEYS) if k not in obs]
    if missing:
        raise DatasetError(f"{where}/obs lacks {', '.join(missing)} (collect with --cameras {image_key.removesuffix('_image')})")
    actions = np.asarray(demo["actions"][()], dtype=np.float32)
    t = len(actions)
    if actions.ndim != 2 or actions.shape[1] != 7 or t == 0:
        raise DatasetError(f"{where}/actions has shape {actions.shape}, expected (T, 7) with T >= 1")
    images = np.asarray(obs[image_key][()])
    if images.dtype != np.uint8 or images.shape != (t, image_size, image_size, 3):
        raise DatasetError(
            f"{where}/obs/{image_key} is {images.dtype} {images.shape}, expected uint8 ({t}, {image_size}, {image_size}, 3)"
        )
    proprio = np.concatenate([np.asarray(obs[k][()], dtype=np.float32).reshape(t, -1) for k in PROPRIO_KEYS], axis=1)
    if proprio.shape != (t, 9):
        raise DatasetError(f"{where}: proprio {PROPRIO_KEYS} give shape {proprio.shape}, expected ({t}, 9)")
    motion = np.asarray(demo["motion_index"][()], dtype=np.int64)
    if motion.shape != (t,) or motion.min() < 0 or motion.max() >= VOCABULARY_SIZE:
        raise DatasetError(f"{where}/motion_index must be ({t},) indices in 0..{VOCABULARY_SIZE - 1}")
    if not (np.isfinite(actions).all() and np.isfinite(proprio).all()):
        raise DatasetError(f"{where}: actions or proprio contain NaN or inf")
    return {"images": images, "proprio": proprio, "actions": actions, "motion": motion}


def load_demos(
    paths: list[Path], image_key: str = "agentview_image", image_size: int = 84, max_demos_per_file: int | None = None
) -> DemoData:
    """Every demo of every file, concatenated; DatasetError names the file and demo at fault."""
    if not paths:
        raise DatasetError("no data files given")
    parts: list[dict[str, np.ndarray]] = []
    sources: list[SourceInfo] = []
    for path in map(Path, paths):
        demos = _read_file(path, image_key, image_size, max_demos_per_file)
        with h5py.File(path, "r") as f:
            task = _task_of(f["data"], path)
            threshold = float(f["data"].attrs.get("motion_threshold", 0.3))
        parts += demos
        sources.append(SourceInfo(str(path), task, len(demos), sum(len(d["actions"]) for d in demos), threshold))
    thresholds = {s.threshold for s in sources}
    if len(thresholds) > 1:
        raise DatasetError(f"data files were annotated with different thresholds {sorted(thresholds)}; re-annotate them alike")
    lengths = np.array([len(d["actions"]) for d in parts])
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    start = np.repeat(offsets[:-1], lengths)
    end = np.repeat(offsets[1:], lengths)
    return DemoData(
        images=np.concatenate([d["images"] for d in parts]),
        proprio=np.concatenate([d["proprio"] for d in parts]),
        actions=np.concatenate([d["actions"] for d in parts]),
        motion=np.concatenate([d["motion"] for d in parts]),
        start=start,
        end=end,
        sources=sources,
    )
