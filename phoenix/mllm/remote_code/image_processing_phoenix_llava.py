"""Phoenix's image preprocessing as a stock-transformers image processor (shipped in checkpoints).

Phoenix (`phoenix.mllm.images.ImageTransform`) centre-crops a frame to a square, then resizes it
(PIL bicubic, on uint8) and normalises it with CLIP's mean and std. LLaVA's own processor resizes
the shortest edge first and crops after: the same pixels for a square frame, a slightly different
window for any other. This subclass crops first, so its pixel values equal Phoenix's for every
frame. It imports only numpy and transformers (never `phoenix`).
"""

from __future__ import annotations

from transformers.image_utils import ChannelDimension, get_image_size
from transformers.models.llava.image_processing_pil_llava import LlavaImageProcessorPil


class PhoenixLlavaImageProcessor(LlavaImageProcessorPil):
    def resize(self, image, size, resample=None, reducing_gap=None, **kwargs):
        """Centre-crop the (C, H, W) image to its largest square, then resize as LLaVA does."""
        height, width = get_image_size(image, channel_dim=ChannelDimension.FIRST)
        side = min(height, width)
        top, left = (height - side) // 2, (width - side) // 2
        image = image[:, top : top + side, left : left + side]
        return super().resize(image, size, resample=resample, reducing_gap=reducing_gap, **kwargs)
