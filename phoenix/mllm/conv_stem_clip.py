"""A CLIP vision tower whose patch embedding is a small convolutional stem.

Why: trained from scratch on a few thousand frames, a plain ViT learns far slower than a
convolution (`benchmarks/mpm_baselines.py`: the `cpu` MPM's own tower as a classifier stays at
the MPM's ~27% where a 3-layer CNN reaches ~60%). Early convolutions are the known cure
(Xiao et al. 2021, "Early convolutions help transformers see better"): the stem replaces the
single patch-sized convolution by stride-2 3x3 convolutions with the same output grid, and
everything after it -- CLS token, position embeddings, encoder, LLaVA's feature selection --
is CLIP's, unchanged.

The config and model are registered with transformers' Auto classes on import, so a LLaVA
whose `vision_config` has this model type builds, saves (`save_pretrained`) and loads
(`from_pretrained`) like any other; `phoenix.mllm.checkpoint` imports this module.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from transformers import AutoConfig, AutoModel, CLIPVisionConfig, CLIPVisionModel

MODEL_TYPE = "phoenix_conv_clip_vision"


class ConvStemCLIPVisionConfig(CLIPVisionConfig):
    model_type = MODEL_TYPE

    def __init__(self, stem_channels: list[int] | tuple[int, ...] = (32, 64), **kwargs) -> None:
        super().__init__(**kwargs)
        self.stem_channels = list(stem_channels)


class ConvStem(nn.Module):
    """log2(patch_size) stride-2 3x3 convolutions: (B, C, S, S) -> (B, hidden, S/p, S/p)."""

    def __init__(self, config: ConvStemCLIPVisionConfig) -> None:
        super().__init__()
        layers = int(round(math.log2(config.patch_size)))
        if 2**layers != config.patch_size or layers < 1:
            raise ValueError(f"a conv stem needs a power-of-two patch_size >= 2, got {config.patch_size}")
        widths = list(config.stem_channels)[: layers - 1]
        widths += [widths[-1] if widths else config.hidden_size] * (layers - 1 - len(widths))
        channels = [config.num_channels, *widths, config.hidden_size]
        blocks: list[nn.Module] = []
        for i in range(layers):
            blocks.append(nn.Conv2d(channels[i], channels[i + 1], 3, stride=2, padding=1, bias=i < layers - 1))
            if i < layers - 1:
                blocks.append(nn.GELU())
        self.layers = nn.Sequential(*blocks)

    @property
    def weight(self) -> torch.Tensor:
        # CLIPVisionEmbeddings reads `patch_embedding.weight` for its dtype and initialisation.
        return self.layers[-1].weight

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class ConvStemCLIPVisionModel(CLIPVisionModel):
    config_class = ConvStemCLIPVisionConfig
    config: ConvStemCLIPVisionConfig

    def __init__(self, config: ConvStemCLIPVisionConfig) -> None:
        super().__init__(config)
        self.embeddings.patch_embedding = ConvStem(config)
        self.post_init()


AutoConfig.register(MODEL_TYPE, ConvStemCLIPVisionConfig, exist_ok=True)
AutoModel.register(ConvStemCLIPVisionConfig, ConvStemCLIPVisionModel, exist_ok=True)
