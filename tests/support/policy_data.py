"""Tiny synthetic robomimic files for tests and benchmarks (no simulator needed).

Each demo moves a coloured square across the image; its actions follow the annotated direction,
so the file has the real layout (obs keys, motion_index, vocabulary metadata) and a learnable
relation between instruction and action.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from phoenix.annotation import annotate_actions
from phoenix.robomimic_io import write_motion_index, write_motion_metadata


def write_synthetic_dataset(
    path: Path, demos: int = 3, steps: int = 24, image_size: int = 84, seed: int = 0, task: str = "Synthetic"
) -> Path:
    rng = np.random.default_rng(seed)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": task, "phoenix": {"task": task}})
        total = 0
        for d in range(demos):
            direction = rng.normal(size=3)
            actions = np.zeros((steps, 7))
            actions[:, :3] = np.clip(0.5 * direction / np.linalg.norm(direction) + rng.normal(0, 0.05, (steps, 3)), -1, 1)
            actions[:, 6] = np.where(np.arange(steps) < steps // 2, -1.0, 1.0)
            pos = 0.5 + np.cumsum(actions[:, :3] * 0.01, axis=0)
            images = np.zeros((steps, image_size, image_size, 3), dtype=np.uint8)
            for t in range(steps):
                cx = int(np.clip(pos[t, 0], 0, 1) * (image_size - 8))
                cy = int(np.clip(pos[t, 1], 0, 1) * (image_size - 8))
                images[t, cy : cy + 8, cx : cx + 8] = (200, 40, 40)
            demo = data.create_group(f"demo_{d}")
            demo.attrs["num_samples"] = steps
            demo.create_dataset("actions", data=actions)
            obs = demo.create_group("obs")
            obs.create_dataset("agentview_image", data=images)
            obs.create_dataset("robot0_eef_pos", data=pos)
            quat = np.tile([1.0, 0.0, 0.0, 0.0], (steps, 1)) + rng.normal(0, 0.01, (steps, 4))
            obs.create_dataset("robot0_eef_quat", data=quat)
            grip = np.where(actions[:, 6:7] < 0, 0.04, 0.01) * np.array([1.0, -1.0])
            obs.create_dataset("robot0_gripper_qpos", data=grip)
            write_motion_index(demo, annotate_actions(actions))
            total += steps
        data.attrs["total"] = total
        write_motion_metadata(data, 0.3, 4)
    return path


# Proprio ranges of the simulator's Panda (eef pos, quat xyzw, gripper qpos): normalisation that
# keeps real observations inside [-1, 1].
PANDA_PROPRIO_LOW = [-0.3, -0.3, 0.8, -1, -1, -1, -1, -0.05, -0.05]
PANDA_PROPRIO_HIGH = [0.3, 0.3, 1.2, 1, 1, 1, 1, 0.05, 0.05]


def write_untrained_checkpoint(directory: Path, preset_name: str = "cpu", tasks: list[str] | None = None,
                               panda_proprio: bool = True, seed: int = 0) -> Path:
    """A policy checkpoint with freshly initialised weights (seeded): everything about the wire,
    the loop and the sessions can be tested without training."""
    import torch

    from services.policy.checkpoint import CheckpointMeta, save_checkpoint
    from services.policy.configuration import TrainConfig, preset
    from services.policy.policy import MotionDiffusionPolicy, Normalizer

    torch.manual_seed(seed)
    cfg, _ = preset(preset_name)
    action = Normalizer(np.full(7, -1.0), np.full(7, 1.0))
    if panda_proprio:
        proprio = Normalizer(np.array(PANDA_PROPRIO_LOW), np.array(PANDA_PROPRIO_HIGH))
    else:
        proprio = Normalizer(np.full(9, -1.0), np.full(9, 1.0))
    meta = CheckpointMeta(policy=cfg, train=TrainConfig(), action_norm=action, proprio_norm=proprio, step=0,
                          tasks=tasks or [])
    save_checkpoint(directory, meta, MotionDiffusionPolicy(cfg, action, proprio).net.state_dict())
    return directory
