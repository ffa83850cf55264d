"""In-process inference: an H-frame history and `PolicyRunner.act`, shared by the server,
the evaluation and the benchmarks so all three run exactly the same code path."""

from __future__ import annotations

import hashlib
import os
import threading
from collections import OrderedDict, deque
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


class FrameFeatureCache:
    """Encoded frames by content, least recently used dropped first.

    A history holds H frames and moves by one frame a chunk, so without it every frame is
    encoded H times; the image backbone is about a third of a batched pass. Keyed by a digest
    of the frame's bytes, so it needs nothing from the caller and cannot serve one session's
    frame to another unless the pixels are the same, when the feature is the same too."""

    def __init__(self, capacity: int = 4096) -> None:
        self.capacity = capacity
        self._features: OrderedDict[bytes, torch.Tensor] = OrderedDict()
        self._lock = threading.Lock()  # batches may run on several threads; encoding runs outside it
        self.hits = self.misses = 0

    @staticmethod
    def key(frame: np.ndarray) -> bytes:
        frame = np.ascontiguousarray(frame)
        return hashlib.blake2b(memoryview(frame).cast("B"), digest_size=16, person=repr(frame.shape).encode()[:16]).digest()

    def features(self, frames: Sequence[np.ndarray], encode) -> list[torch.Tensor]:
        """One feature per frame; the frames not cached are encoded together in one `encode` call
        (uint8 (N, S, S, 3) tensor -> (N, F))."""
        keys = [self.key(f) for f in frames]
        with self._lock:
            known = {k: self._features[k] for k in keys if k in self._features}
        missing = list(dict.fromkeys(k for k in keys if k not in known))
        if missing:
            first = {k: i for i, k in reversed(list(enumerate(keys)))}
            known.update(zip(missing, encode(torch.from_numpy(np.stack([frames[first[k]] for k in missing])))))
        with self._lock:
            self.misses += len(missing)
            self.hits += len(keys) - len(missing)
            for k in keys:
                self._features[k] = known[k]
                self._features.move_to_end(k)
            while len(self._features) > self.capacity:
                self._features.popitem(last=False)
        return [known[k] for k in keys]

    def info(self) -> dict:
        return {"entries": len(self._features), "capacity": self.capacity, "hits": self.hits, "misses": self.misses}


@dataclass(frozen=True)
class ChunkRequest:
    """One chunk to sample: a stacked history, an instruction and the sampling settings."""

    images: np.ndarray  # (H, S, S, 3) uint8
    proprio: np.ndarray  # (H, 9)
    motion_index: int
    sampler: str | None = None
    steps: int | None = None
    seed: int | None = None


EAGER_ENV = "PHOENIX_POLICY_EAGER"


def traced_by_default() -> bool:
    """TorchScript inference unless PHOENIX_POLICY_EAGER=1: for debugging and comparison, and in
    the test suite, where tracing and checking a tiny policy cost seconds at every load."""
    return os.environ.get(EAGER_ENV, "0") != "1"


class PolicyRunner:
    """A loaded policy; at most `concurrency` batches run at once (1 thread each: on a small net
    more threads only contend, but two batches on two threads use two cores)."""

    def __init__(self, policy: MotionDiffusionPolicy, meta: CheckpointMeta, fast: bool | None = None,
                 frame_cache: int = 4096, concurrency: int = 1) -> None:
        if frame_cache < 0:
            raise ValueError(f"frame_cache must be >= 0 (0: off), got {frame_cache}")
        if concurrency < 1:
            raise ValueError(f"concurrency must be >= 1, got {concurrency}")
        self.policy, self.meta = policy.eval(), meta
        self.config = policy.config
        self.fast = (traced_by_default() if fast is None else fast) and policy.enable_fast_inference()
        self.frames = FrameFeatureCache(frame_cache) if frame_cache else None
        self._slots = threading.BoundedSemaphore(concurrency)

    @classmethod
    def from_checkpoint(cls, directory: Path, fast: bool | None = None, frame_cache: int = 4096,
                        concurrency: int = 1) -> "PolicyRunner":
        return cls(*load_policy(directory), fast=fast, frame_cache=frame_cache, concurrency=concurrency)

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
        with self._slots, torch.inference_mode():
            images = features = None
            if self.frames is not None:
                flat = self.frames.features([f for r in requests for f in r.images], self.policy.encode_frames)
                features = torch.stack(flat).reshape(len(requests), -1, flat[0].shape[-1])
            else:
                images = torch.from_numpy(np.stack([r.images for r in requests]))
            actions = self.policy.predict_chunk(
                images,
                torch.from_numpy(np.stack([r.proprio for r in requests])),
                torch.tensor([r.motion_index for r in requests]),
                sampler=requests[0].sampler,
                steps=requests[0].steps,
                generator=generators,
                frame_features=features,
            )
        return list(actions.double().numpy())
