"""In-process inference: an H-frame history and `PolicyRunner.act`, shared by the server,
the evaluation and the benchmarks so all three run exactly the same code path."""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from phoenix.batching import grouped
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


@dataclass(frozen=True)
class ChunkRequest:
    """One chunk to sample: a stacked history, an instruction and the sampling settings."""

    images: np.ndarray  # (H, S, S, 3) uint8
    proprio: np.ndarray  # (H, 9)
    motion_index: int
    sampler: str | None = None
    steps: int | None = None
    seed: int | None = None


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
        return self.act_many([ChunkRequest(images, proprio, motion_index, sampler, steps, seed)])[0]

    def act_many(self, requests: Sequence[ChunkRequest]) -> list[np.ndarray]:
        """One chunk per request; requests with the same sampler and step count share a forward
        pass. Each keeps its own noise (its seed, else a draw from torch's global generator), so
        its chunk is the one it would get alone, up to float rounding."""
        return grouped(requests, lambda r: (r.sampler, r.steps), self._act_group)

    def _act_group(self, requests: list[ChunkRequest]) -> list[np.ndarray]:
        seeds = [r.seed if r.seed is not None else int(torch.randint(2**62, ())) for r in requests]
        generators = [torch.Generator().manual_seed(s) for s in seeds]
        with self._lock, torch.inference_mode():
            actions = self.policy.predict_chunk(
                torch.from_numpy(np.stack([r.images for r in requests])),
                torch.from_numpy(np.stack([r.proprio for r in requests])),
                torch.tensor([r.motion_index for r in requests]),
                sampler=requests[0].sampler,
                steps=requests[0].steps,
                generator=generators,
            )
        return list(actions.double().numpy())
