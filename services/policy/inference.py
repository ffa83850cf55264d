"""In-process inference: an H-frame history and `PolicyRunner.act`, shared by the server,
the evaluation and the benchmarks so all three run exactly the same code path."""

from __future__ import annotations

import threading
from collections import deque
from pathlib import Path

import numpy as np
import torch

from services.policy.checkpoint import CheckpointMeta, load_policy
from services.policy.policy import MotionDiffusionPolicy


class History:
    """The last H observations; fewer at an episode's start are padded by repeating the oldest,
    exactly as the dataset pads samples at the start of a demo."""

    def __init__(self, length: int) -> None:
        self.length = length
        self.images: deque[np.ndarray] = deque(maxlen=length)
        self.proprio: deque[np.ndarray] = deque(maxlen=length)

    def __len__(self) -> int:
        return len(self.images)

    def push(self, image: np.ndarray, proprio: np.ndarray) -> None:
        self.images.append(np.asarray(image, dtype=np.uint8))
        self.proprio.append(np.asarray(proprio, dtype=np.float32))

    def reset(self) -> None:
        self.images.clear()
        self.proprio.clear()

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.images:
            raise ValueError("history is empty")
        pad = self.length - len(self.images)
        images = [self.images[0]] * pad + list(self.images)
        proprio = [self.proprio[0]] * pad + list(self.proprio)
        return np.stack(images), np.stack(proprio)


class PolicyRunner:
    """A loaded policy behind a lock (torch runs one chunk at a time; threads would only contend)."""

    def __init__(self, policy: MotionDiffusionPolicy, meta: CheckpointMeta, fast: bool = True) -> None:
        self.policy, self.meta = policy.eval(), meta
        self.config = policy.config
        self.fast = fast and policy.enable_fast_inference()
        self._lock = threading.Lock()

    @classmethod
    def from_checkpoint(cls, directory: Path, fast: bool = True) -> "PolicyRunner":
        return cls(*load_policy(directory), fast=fast)

    def new_history(self) -> History:
        return History(self.config.history)

    def act(
        self,
        history: History,
        motion_index: int,
        *,
        sampler: str | None = None,
        steps: int | None = None,
        seed: int | None = None,
    ) -> np.ndarray:
        """(chunk, 7) float64 actions for the history's newest frame and one instruction."""
        images, proprio = history.stacked()
        generator = torch.Generator().manual_seed(seed) if seed is not None else None
        with self._lock, torch.inference_mode():
            actions = self.policy.predict_chunk(
                torch.from_numpy(images)[None],
                torch.from_numpy(proprio)[None],
                torch.tensor([motion_index]),
                sampler=sampler,
                steps=steps,
                generator=generator,
            )
        return actions[0].double().numpy()
