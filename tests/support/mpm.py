"""Helpers (no tests) shared by the MLLM and MPM tests: a tiny LLaVA preset, a synthetic
image -> instruction task a tiny model learns in seconds, and synthetic annotated demo files
(robomimic layout, no simulator needed)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np

from phoenix.robomimic_io import annotate_file
from phoenix.vocabulary import VOCABULARY, index_of

TINY_SIZE = dict(
    image_size=32, patch_size=8, vision_hidden=32, vision_layers=1, vision_heads=2, vision_intermediate=64,
    text_hidden=64, text_layers=2, text_heads=2, text_intermediate=128, tokenizer_vocab=400, max_positions=256,
)

# Four image classes (a white block in one quadrant) and the instruction each one means.
CLASS_ANSWERS = (
    "I need to move arm forward and left with gripper open.",
    "I need to move arm forward and right with gripper open.",
    "I need to move arm downward with gripper closed.",
    "I need to make slight adjustments to the position of the end effector.",
)
TASK = "lift the red cube"


def tiny_preset(**overrides):
    from phoenix.mllm.presets import CPU, SmallModelSize

    base = replace(
        CPU, epochs=60, batch_size=16, micro_batch_size=16, lr=3e-3, weight_decay=0.0, warmup_fraction=0.05,
        small_model=SmallModelSize(**TINY_SIZE), checkpoint_every=1000, augment_shift=0, tower_pretrain_epochs=0,
    )
    return replace(base, **overrides)


def class_image(k: int, size: int = 32, rng: np.random.Generator | None = None) -> np.ndarray:
    """A gray image with a white block in quadrant k (and a little noise when rng is given)."""
    img = np.full((size, size, 3), 60, np.uint8)
    half = size // 2
    top, left = (k // 2) * half, (k % 2) * half
    img[top + 2 : top + half - 2, left + 2 : left + half - 2] = 255
    if rng is not None:
        img = np.clip(img.astype(np.int16) + rng.integers(-20, 21, img.shape), 0, 255).astype(np.uint8)
    return img


def class_samples(n_per_class: int, seed: int = 0):
    from phoenix.mllm.training import Sample
    from phoenix.mllm.motion import mpm_human_turn

    rng = np.random.default_rng(seed)
    turn = mpm_human_turn(TASK)
    return [Sample(class_image(k, rng=rng), turn, CLASS_ANSWERS[k]) for _ in range(n_per_class) for k in range(4)]


def train_tiny_mpm(out: Path, steps: int | None = None, **preset_overrides) -> Path:
    """Train a tiny MPM on the synthetic classes; returns its model directory."""
    from phoenix.mllm.training import RunConfig, train_mllm
    from phoenix.vocabulary import vocabulary_hash

    cfg = RunConfig(
        preset=tiny_preset(**preset_overrides), out=out, purpose="mpm", vocabulary_hash=vocabulary_hash(),
        overwrite=True, progress=False, max_steps=steps, tokenizer_corpus=list(VOCABULARY),
    )
    return train_mllm(cfg, class_samples(8)).model_dir


_SHARED: dict[str, Path] = {}
# Set by tests/conftest.py for the whole run: a directory every xdist worker of it sees.
SHARED_ROOT: Path | None = None


def shared_tiny_checkpoint() -> Path:
    """One tiny trained MPM per test run, shared by the test modules that only read it: the first
    xdist worker to ask trains it under a file lock, the others wait for it and read it."""
    if "dir" not in _SHARED:
        if SHARED_ROOT is None:
            import atexit
            import shutil
            import tempfile

            root = Path(tempfile.mkdtemp(prefix="phoenix-tiny-mpm-"))
            atexit.register(shutil.rmtree, root, ignore_errors=True)
            _SHARED["dir"] = train_tiny_mpm(root / "run")
        else:
            from filelock import FileLock

            run = SHARED_ROOT / "tiny-mpm"  # the lock beside it: training with overwrite clears the run
            SHARED_ROOT.mkdir(parents=True, exist_ok=True)
            with FileLock(str(SHARED_ROOT / "tiny-mpm.lock")):
                done = run / "model" / "phoenix_mllm.json"
                _SHARED["dir"] = done.parent if done.is_file() else train_tiny_mpm(run)
    return _SHARED["dir"]


def write_demo_file(
    path: Path,
    n_demos: int = 5,
    steps: int = 20,
    image_size: int = 48,
    description: str | None = TASK,
    annotate: bool = True,
    seed: int = 0,
) -> Path:
    """A robomimic-layout HDF5 with random actions, agentview images whose pixel (0, 0) holds
    (demo, step) so tests can trace each sample back, and (optionally) motion annotation."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {}}
        if description is not None:
            env_args["phoenix"] = {"task": "Lift", "variant": None, "description": description}
        data.attrs["env_args"] = json.dumps(env_args)
        for d in range(n_demos):
            g = data.create_group(f"demo_{d}")
            actions = np.concatenate([rng.uniform(-1, 1, (steps, 6)), rng.choice([-1.0, 1.0], (steps, 1))], axis=1)
            g.create_dataset("actions", data=actions)
            g.create_dataset("states", data=np.zeros((steps, 10)))
            images = rng.integers(0, 255, (steps, image_size, image_size, 3), dtype=np.uint8)
            images[:, 0, 0, 0] = d
            images[:, 0, 0, 1] = np.arange(steps)
            g.create_dataset("obs/agentview_image", data=images)
        data.attrs["total"] = n_demos * steps
    if annotate:
        annotate_file(path)
    return path


def answer_index(answer: str) -> int:
    return index_of(answer)
