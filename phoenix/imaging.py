"""Images on the wire: base64 PNG (lossless), upright, uint8 RGB."""

from __future__ import annotations

import base64
import binascii
import io

import numpy as np
from PIL import Image, UnidentifiedImageError

MAX_IMAGE_BYTES = 4 * 1024 * 1024  # encoded size bound for one image
MAX_IMAGE_SIDE = 1024


class ImageDecodeError(ValueError):
    """Raised with a message that says what is wrong with an encoded image."""


def encode_png(image: np.ndarray, compress_level: int = 1) -> str:
    """uint8 (H, W, 3) -> base64 PNG. Level 1: speed over size, PNG stays lossless."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected uint8 (H, W, 3), got {image.dtype} {image.shape}")
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=compress_level)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def decode_image(data: str, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """base64 PNG/JPEG (optionally a data URI) -> uint8 (H, W, 3); errors name the problem."""
    if data.startswith("data:"):
        _, _, data = data.partition(",")
    if len(data) > MAX_IMAGE_BYTES * 4 // 3 + 4:
        raise ImageDecodeError(f"image larger than {MAX_IMAGE_BYTES} bytes")
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError):
        raise ImageDecodeError("image is not valid base64") from None
    try:
        with Image.open(io.BytesIO(raw)) as img:
            if img.format not in ("PNG", "JPEG"):
                raise ImageDecodeError(f"image must be PNG or JPEG, got {img.format}")
            if max(img.size) > MAX_IMAGE_SIDE:
                raise ImageDecodeError(f"image side larger than {MAX_IMAGE_SIDE} px: {img.size}")
            if img.mode not in ("RGB", "RGBA", "L"):
                raise ImageDecodeError(f"image mode must be RGB, got {img.mode}")
            array = np.asarray(img.convert("RGB"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError):
        raise ImageDecodeError("data is not a decodable PNG or JPEG image") from None
    if expected_size is not None and array.shape[:2] != tuple(expected_size):
        raise ImageDecodeError(f"image must be {expected_size[0]}x{expected_size[1]}, got {array.shape[0]}x{array.shape[1]}")
    return array
