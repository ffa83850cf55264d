"""Build the `cpu` preset's small LLaVA from configs: a small CLIP vision tower at the MLLM
image size, a two-layer projector and a few-layer Llama, with a tokenizer trained here.
Random weights: it is trained from scratch.

With a convolutional stem (the preset's default) the model is a `PhoenixLlavaForConditionalGeneration`
with a `PhoenixLlavaConfig` (model type `phoenix_llava`, phoenix.mllm.conv_stem_clip): LLaVA's own
classes, with the tower's config built by the config class itself, so the checkpoint can ship them
for stock transformers. Without one it is a stock LLaVA."""

from __future__ import annotations

import torch
from transformers import CLIPVisionConfig, LlamaConfig, LlavaConfig, LlavaForConditionalGeneration

from phoenix.mllm.presets import SmallModelSize
from phoenix.mllm.tokenizer import IMAGE_TOKEN


def small_llava_config(size: SmallModelSize, tokenizer) -> LlavaConfig:
    if size.image_size % size.patch_size:
        raise ValueError(f"image_size {size.image_size} is not a multiple of patch_size {size.patch_size}")
    tower = dict(
        hidden_size=size.vision_hidden,
        intermediate_size=size.vision_intermediate,
        num_hidden_layers=size.vision_layers,
        num_attention_heads=size.vision_heads,
        image_size=size.image_size,
        patch_size=size.patch_size,
        projection_dim=size.vision_hidden,
    )
    config_class = LlavaConfig
    if size.conv_stem:
        from phoenix.mllm.conv_stem_clip import ConvStemCLIPVisionConfig, PhoenixLlavaConfig

        vision = ConvStemCLIPVisionConfig(stem_channels=size.conv_stem, **tower)
        config_class = PhoenixLlavaConfig
    else:
        vision = CLIPVisionConfig(**tower)
    text = LlamaConfig(
        vocab_size=len(tokenizer),
        hidden_size=size.text_hidden,
        intermediate_size=size.text_intermediate,
        num_hidden_layers=size.text_layers,
        num_attention_heads=size.text_heads,
        num_key_value_heads=size.text_heads,
        max_position_embeddings=size.max_positions,
        pad_token_id=tokenizer.pad_token_id,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        tie_word_embeddings=False,
    )
    return config_class(
        vision_config=vision,
        text_config=text,
        image_token_index=tokenizer.convert_tokens_to_ids(IMAGE_TOKEN),
        image_seq_length=size.image_tokens,
        # The last layer: with 3 layers, LLaVA's penultimate-layer default wastes a third.
        vision_feature_layer=-1,
        vision_feature_select_strategy="default",
        pad_token_id=tokenizer.pad_token_id,
    )


def build_small_llava(size: SmallModelSize, tokenizer, seed: int = 0) -> LlavaForConditionalGeneration:
    torch.manual_seed(seed)
    config = small_llava_config(size, tokenizer)
    model = model_class_for(config)(config)
    model.generation_config.pad_token_id = tokenizer.pad_token_id
    model.generation_config.eos_token_id = tokenizer.eos_token_id
    model.generation_config.bos_token_id = tokenizer.bos_token_id
    return model


def model_class_for(config) -> type[LlavaForConditionalGeneration]:
    """The LLaVA class of a config: Phoenix's for `phoenix_llava`, else the stock one."""
    from phoenix.mllm.conv_stem_clip import PhoenixLlavaConfig, PhoenixLlavaForConditionalGeneration

    return PhoenixLlavaForConditionalGeneration if isinstance(config, PhoenixLlavaConfig) else LlavaForConditionalGeneration
