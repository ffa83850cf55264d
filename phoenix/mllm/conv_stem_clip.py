"""A CLIP vision tower whose patch embedding is a small convolutional stem, and the LLaVA
config/model classes that carry it (`phoenix_llava`).

Why: trained from scratch on a few thousand frames, a plain ViT learns far slower than a
convolution (`benchmarks/mpm_baselines.py`: the `cpu` MPM's own tower as a classifier stays at
the MPM's ~27% where a 3-layer CNN reaches ~60%). Early convolutions are the known cure
(Xiao et al. 2021, "Early convolutions help transformers see better"): the stem replaces the
single patch-sized convolution by stride-2 3x3 convolutions with the same output grid, and
everything after it -- CLS token, position embeddings, encoder, LLaVA's feature selection --
is CLIP's, unchanged.

The classes are defined once, in `phoenix.mllm.remote_code.modeling_phoenix_llava`: the file
copied into every checkpoint with such a tower, so stock transformers loads it with
`trust_remote_code=True` and no Phoenix installed. Importing this module (as
`phoenix.mllm.checkpoint` does) registers the tower type and `phoenix_llava` with transformers'
Auto classes in this process, so checkpoints of both layouts load here with no remote code: the
current one (top-level `phoenix_llava`) and the earlier one (a stock `llava` config whose
`vision_config` has the tower's model type).
"""

from __future__ import annotations

from transformers import AutoConfig, AutoModelForImageTextToText

from phoenix.mllm.remote_code.modeling_phoenix_llava import (  # noqa: F401  (re-exported)
    MODEL_TYPE as LLAVA_MODEL_TYPE,
    VISION_MODEL_TYPE,
    ConvStem,
    ConvStemCLIPVisionConfig,
    ConvStemCLIPVisionModel,
    PhoenixLlavaConfig,
    PhoenixLlavaForConditionalGeneration,
)

MODEL_TYPE = VISION_MODEL_TYPE  # the tower's model type (its name before `phoenix_llava` existed)

AutoConfig.register(LLAVA_MODEL_TYPE, PhoenixLlavaConfig, exist_ok=True)
AutoModelForImageTextToText.register(PhoenixLlavaConfig, PhoenixLlavaForConditionalGeneration, exist_ok=True)
