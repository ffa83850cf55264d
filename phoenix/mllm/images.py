"""Image preprocessing for the vision tower: centre-crop to square, resize, normalise.

Done here with PIL + numpy (no torchvision) so the server and the trainer share one exact
transform. For a square input it equals CLIP's resize-shortest-edge + centre-crop. The
trainers keep their images as uint8 tensors already at size and normalise each batch with
`ImageTransform.normalise` (the tensor twin of calling the transform); `random_shift` is
their augmentation. torch is imported inside those: the data builder uses this module
without needing torch.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def square_resize(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 (H, W, 3) -> uint8 (size, size, 3): centre crop to square, bicubic resize."""
    h, w = image.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    image = image[top : top + side, left : left + side]
    if side != size:
        image = np.asarray(Image.fromarray(image).resize((size, size), Image.BICUBIC), dtype=np.uint8)
    return image


@dataclass(frozen=True)
class ImageTransform:
    size: int
    mean: tuple[float, float, float] = CLIP_MEAN
    std: tuple[float, float, float] = CLIP_STD

    def to_uint8(self, image: np.ndarray) -> np.ndarray:
        return square_resize(image, self.size)

    def __call__(self, images: Sequence[np.ndarray]):
        """uint8 (H, W, 3) images -> float torch tensor (B, 3, size, size), normalised."""
        import torch  # here: the data builder uses this module without needing torch

        batch = np.stack([self.to_uint8(im) for im in images]).astype(np.float32) / 255.0
        batch = (batch - np.asarray(self.mean, np.float32)) / np.asarray(self.std, np.float32)
        return torch.from_numpy(batch).permute(0, 3, 1, 2).contiguous()

    def uint8_batch(self, images: Sequence[np.ndarray]):
        """uint8 (H, W, 3) images -> one uint8 torch tensor (B, size, size, 3), not normalised:
        how the trainers hold their images between batches."""
        import torch

        return torch.from_numpy(np.stack([self.to_uint8(im) for im in images]))

    def normalise(self, images_u8):
        """uint8 torch tensor (B, size, size, 3), already `to_uint8`-ed -> float (B, 3, size, size),
        normalised as `__call__` normalises."""
        import torch

        x = images_u8.permute(0, 3, 1, 2).float() / 255.0
        mean = torch.tensor(self.mean).view(1, 3, 1, 1)
        std = torch.tensor(self.std).view(1, 3, 1, 1)
        return (x - mean) / std

    def save(self, directory: Path) -> None:
        """A `preprocessor_config.json` that transformers' LLaVA image processor also reads."""
        from transformers.models.llava.image_processing_pil_llava import LlavaImageProcessorPil

        LlavaImageProcessorPil(
            size={"shortest_edge": self.size},
            crop_size={"height": self.size, "width": self.size},
            image_mean=list(self.mean),
            image_std=list(self.std),
        ).save_pretrained(directory)

    @classmethod
    def from_directory(cls, directory: Path, default_size: int) -> "ImageTransform":
        """Read mean/std/crop size from a checkpoint's preprocessor config when there is one."""
        path = Path(directory) / "preprocessor_config.json"
        if not path.is_file():
            return cls(size=default_size)
        cfg = json.loads(path.read_text())
        crop = cfg.get("crop_size") or {}
        size = int(crop.get("height") or (cfg.get("size") or {}).get("shortest_edge") or default_size)
        return cls(
            size=size,
            mean=tuple(cfg.get("image_mean") or CLIP_MEAN),
            std=tuple(cfg.get("image_std") or CLIP_STD),
        )


def random_shift(images, pixels: int, generator):
    """Random translation of a (B, 3, H, W) batch by up to `pixels` (edge-padded), one offset per
    image drawn from `generator`: cheap augmentation for ~1k frames. `pixels` <= 0: unchanged."""
    if pixels <= 0:
        return images
    import torch
    import torch.nn.functional as F

    n, _, h, w = images.shape
    padded = F.pad(images, (pixels, pixels, pixels, pixels), mode="replicate")
    offsets = torch.randint(0, 2 * pixels + 1, (n, 2), generator=generator)
    return torch.stack([padded[i, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(offsets.tolist())])
