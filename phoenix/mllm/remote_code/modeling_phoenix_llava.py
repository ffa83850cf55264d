"""Phoenix's small LLaVA for stock transformers (>= 5): a LLaVA whose CLIP vision tower has a
convolutional stem in place of its patch convolution.

This file is copied into every Phoenix checkpoint that has such a tower, next to config.json,
whose `auto_map` points here, so stock tooling loads the checkpoint with no Phoenix code
installed:

    AutoModelForImageTextToText.from_pretrained(checkpoint_dir, trust_remote_code=True)
    AutoProcessor.from_pretrained(checkpoint_dir, trust_remote_code=True)
    transformers serve --trust-remote-code checkpoint_dir

It imports only torch and transformers (never `phoenix`), and is the one definition of these
classes: Phoenix imports it as `phoenix.mllm.remote_code.modeling_phoenix_llava`.

Why a stem: trained from scratch on a few thousand frames, a plain ViT learns far slower than a
convolution. Early convolutions are the known cure (Xiao et al. 2021, "Early convolutions help
transformers see better"): the stem replaces the single patch-sized convolution by stride-2 3x3
convolutions with the same output grid, and everything after it -- CLS token, position
embeddings, encoder, LLaVA's feature selection -- is CLIP's, unchanged.

Config and model live in one module on purpose. `PhoenixLlavaConfig` (model type `phoenix_llava`)
builds its vision config as a `ConvStemCLIPVisionConfig` itself, whatever transformers' own
model-type mapping holds. Importing this module also registers the tower's model type with
`AutoConfig`/`AutoModel`, so that a stock `LlavaConfig`/`LlavaForConditionalGeneration` reading
the same config.json in this process builds the same tower: `transformers serve` loads a model
by the stock class named in `architectures` after it has read the config through `AutoConfig`
(which imports this module), so config.json names `LlavaForConditionalGeneration` there.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from transformers import AutoConfig, AutoModel, CLIPVisionConfig, CLIPVisionModel, LlavaConfig, LlavaForConditionalGeneration
from transformers.configuration_utils import SubConfigSpec

VISION_MODEL_TYPE = "phoenix_conv_clip_vision"
MODEL_TYPE = "phoenix_llava"


class ConvStemCLIPVisionConfig(CLIPVisionConfig):
    model_type = VISION_MODEL_TYPE

    def __init__(self, stem_channels: list[int] | tuple[int, ...] = (32, 64), **kwargs) -> None:
        super().__init__(**kwargs)
        self.stem_channels = list(stem_channels)


class PhoenixLlavaConfig(LlavaConfig):
    """A LlavaConfig whose vision config is always a `ConvStemCLIPVisionConfig`."""

    model_type = MODEL_TYPE
    sub_configs_defaults = {
        "vision_config": SubConfigSpec(config_class=ConvStemCLIPVisionConfig),
        "text_config": SubConfigSpec(config_class=AutoConfig, model_type="llama"),
    }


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


class PhoenixLlavaForConditionalGeneration(LlavaForConditionalGeneration):
    """LLaVA itself; only its config class differs (the tower comes from the vision config)."""

    config_class = PhoenixLlavaConfig
    config: PhoenixLlavaConfig


AutoConfig.register(VISION_MODEL_TYPE, ConvStemCLIPVisionConfig, exist_ok=True)
AutoModel.register(ConvStemCLIPVisionConfig, ConvStemCLIPVisionModel, exist_ok=True)
