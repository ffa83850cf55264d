"""robomimic HDF5 demonstrations -> training samples, held in memory.

One sample per demo step t: the H observations t-H+1 .. t (repeating the first frame before the
demo starts), the `chunk` actions t .. t+chunk-1 (repeating the last action past the end) and
`motion_index[t]`, the annotated instruction of the window that starts at t.

Probe samples (demos collected with `--probe`): each tick s at which a probe ran (`probes[s]`)
also gives a sample of the probe itself: the observations up to s, the executed actions
s .. s+window-1 and the annotation of those executed actions. They sit after the N step samples
(indices N .. N+M-1), so a uniform draw over the dataset mixes them in. Everything is read
into RAM once (uint8 images: 200 Lift demos are ~130 MB), so a batch is a numpy gather and no
loader process competes with the model for the two cores.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch

from phoenix.annotation import DEFAULT_THRESHOLD, DEFAULT_WINDOW, annotate_actions
from phoenix.robomimic_io import DatasetError, check_vocabulary, demo_keys, open_data_group, open_dataset, read_env_args
from phoenix.vocabulary import VOCABULARY_SIZE

PROPRIO_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


@dataclass
class SourceInfo:
    path: str
    task: str
    demos: int
    steps: int
    threshold: float = DEFAULT_THRESHOLD  # the annotation threshold the file's motion_index was made with


@dataclass
class DemoData:
    images: np.ndarray  # (N, S, S, 3) uint8, upright
    proprio: np.ndarray  # (N, 9) float32
    actions: np.ndarray  # (N, 7) float32
    motion: np.ndarray  # (N,) int64
    start: np.ndarray  # (N,) index of the first step of each step's demo
    end: np.ndarray  # (N,) one past the last step of each step's demo
    sources: list[SourceInfo] = field(default_factory=list)
    probe_step: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (M,) step row of each probe
    probe_actions: np.ndarray = field(default_factory=lambda: np.zeros((0, DEFAULT_WINDOW, 7), np.float32))
    probe_motion: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (M,)

    def __len__(self) -> int:
        return len(self.actions) + len(self.probe_step)

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def tasks(self) -> list[str]:
        return sorted({s.task for s in self.sources})

    def motion_histogram(self) -> np.ndarray:
        return np.bincount(np.concatenate([self.motion, self.probe_motion]), minlength=VOCABULARY_SIZE)

    def indices(self, steps: np.ndarray, history: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
        """(B, H) observation rows and (B, chunk) action rows of the step samples at `steps` (< N)."""
        steps = np.asarray(steps, dtype=np.int64)
        obs = steps[:, None] + np.arange(-history + 1, 1)[None]
        obs = np.maximum(obs, self.start[steps][:, None])
        act = steps[:, None] + np.arange(chunk)[None]
        act = np.minimum(act, self.end[steps][:, None] - 1)
        return obs, act

    def batch(self, samples: np.ndarray, history: int, chunk: int) -> dict[str, torch.Tensor]:
        samples = np.asarray(samples, dtype=np.int64)
        probe = samples >= self.steps
        j = samples[probe] - self.steps  # probe sample rows
        steps = samples.copy()
        steps[probe] = self.probe_step[j]  # a probe sample sees the observations of its tick
        obs, act = self.indices(steps, history, chunk)
        actions, motion = self.actions[act], self.motion[steps]
        k = np.minimum(np.arange(chunk), self.probe_actions.shape[1] - 1)  # repeat the last past the probe
        actions[probe] = self.probe_actions[j][:, k]
        motion[probe] = self.probe_motion[j]
        return {
            "images": torch.from_numpy(self.images[obs]),  # (B, H, S, S, 3) uint8
            "proprio": torch.from_numpy(self.proprio[obs]),  # (B, H, 9)
            "actions": torch.from_numpy(actions),  # (B, chunk, 7)
            "motion": torch.from_numpy(motion),  # (B,)
        }


def _task_of(data: h5py.Group, path: Path) -> str:
    env_args = read_env_args(data)
    return str(env_args["phoenix"].get("task") or env_args.get("env_name") or path.stem)


def _read_file(
    path: Path, image_key: str, image_size: int, max_demos: int | None
) -> tuple[list[dict[str, np.ndarray]], SourceInfo]:
    with open_dataset(path) as f:
        data = open_data_group(f, path)
        check_vocabulary(data, path)
        keys = demo_keys(data)
        if not keys:
            raise DatasetError(f"{path}: 'data' has no demo_* groups")
        threshold = float(data.attrs.get("motion_threshold", DEFAULT_THRESHOLD))
        demos = [
            _read_demo(data[key], f"{path}: {key}", image_key, image_size, path, threshold) for key in keys[:max_demos]
        ]
        info = SourceInfo(str(path), _task_of(data, path), len(demos), sum(len(d["actions"]) for d in demos), threshold)
        return demos, info


def _read_demo(
    demo: h5py.Group, where: str, image_key: str, image_size: int, path: Path, threshold: float
) -> dict[str, np.ndarray]:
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
    return {"images": images, "proprio": proprio, "actions": actions, "motion": motion,
            **_read_probes(demo, where, t, threshold)}


def _read_probes(demo: h5py.Group, where: str, t: int, threshold: float) -> dict[str, np.ndarray]:
    """The demo's probe samples: (step, executed window, its annotation) per probed tick."""
    window = DEFAULT_WINDOW
    if "probes" not in demo:
        return {"probe_step": np.zeros(0, np.int64), "probe_actions": np.zeros((0, window, 7), np.float32),
                "probe_motion": np.zeros(0, np.int64)}
    if "actions_executed" not in demo:
        raise DatasetError(f"{where} has 'probes' but no 'actions_executed'")
    probes = np.asarray(demo["probes"][()]).astype(bool)
    executed = np.asarray(demo["actions_executed"][()], dtype=np.float32)
    if probes.shape != (t,) or executed.shape != (t, 7) or not np.isfinite(executed).all():
        raise DatasetError(f"{where}: probes {probes.shape} / actions_executed {executed.shape} do not match ({t},) / ({t}, 7)")
    # A probe starts on a tick and runs a whole window; one cut short by the episode's end is skipped.
    starts = np.array([s for s in range(0, t - window + 1, window) if probes[s : s + window].all()], dtype=np.int64)
    windows = executed[starts[:, None] + np.arange(window)[None]]
    # The annotation at step s reads the window s .. s+window-1: exactly the probe's executed move.
    motion = annotate_actions(executed, threshold, window)[starts]
    return {"probe_step": starts, "probe_actions": windows, "probe_motion": motion}


def load_demos(
    paths: list[Path], image_key: str = "agentview_image", image_size: int = 84, max_demos_per_file: int | None = None
) -> DemoData:
    """Every demo of every file, concatenated; DatasetError names the file and demo at fault."""
    if not paths:
        raise DatasetError("no data files given")
    parts: list[dict[str, np.ndarray]] = []
    sources: list[SourceInfo] = []
    for path in map(Path, paths):
        demos, info = _read_file(path, image_key, image_size, max_demos_per_file)
        parts += demos
        sources.append(info)
    thresholds = {s.threshold for s in sources}
    if len(thresholds) > 1:
        raise DatasetError(f"data files were annotated with different thresholds {sorted(thresholds)}; re-annotate them alike")
    lengths = np.array([len(d["actions"]) for d in parts])
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    start = np.repeat(offsets[:-1], lengths)
    end = np.repeat(offsets[1:], lengths)
    probe_step = np.concatenate([d["probe_step"] + o for d, o in zip(parts, offsets[:-1])])
    return DemoData(
        images=np.concatenate([d["images"] for d in parts]),
        proprio=np.concatenate([d["proprio"] for d in parts]),
        actions=np.concatenate([d["actions"] for d in parts]),
        motion=np.concatenate([d["motion"] for d in parts]),
        start=start,
        end=end,
        sources=sources,
        probe_step=probe_step.astype(np.int64),
        probe_actions=np.concatenate([d["probe_actions"] for d in parts]),
        probe_motion=np.concatenate([d["probe_motion"] for d in parts]),
    )
