"""The model a fresh run starts from: the `cpu` preset's small LLaVA built here (its
tokenizer trained on the samples' text), or the `paper` preset's base LLaVA with a LoRA
adapter; and gradient checkpointing when the preset asks for it."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from phoenix.mllm.batching import Sample
from phoenix.mllm.checkpoint import MLLM, load_base
from phoenix.mllm.images import ImageTransform
from phoenix.mllm.lora import apply_lora, is_adapter
from phoenix.mllm.presets import TrainPreset
from phoenix.mllm.run_config import RunConfig, TrainingError


def new_model(cfg: RunConfig, samples: Sequence[Sample]) -> MLLM:
    preset = cfg.preset
    if preset.small_model is not None:
        from phoenix.mllm.small_llava import build_small_llava
        from phoenix.mllm.tokenizer import train_tokenizer
        from phoenix.mllm.prompting import DEFAULT_PROMPT_FORMAT

        size = preset.small_model
        corpus = [DEFAULT_PROMPT_FORMAT.format(prompt=s.human) + " " + s.answer for s in samples]
        tokenizer = train_tokenizer(list(dict.fromkeys(corpus)) + list(cfg.tokenizer_corpus), size.tokenizer_vocab)
        model = build_small_llava(size, tokenizer, seed=cfg.seed)
        return MLLM(model, tokenizer, ImageTransform(size.image_size), None)
    if cfg.base is None:
        raise TrainingError(f"preset {preset.name!r} adapts a base LLaVA checkpoint: pass --base DIR")
    dtype = getattr(torch, preset.dtype)
    model, tokenizer, transform = load_base(cfg.base, dtype=dtype)
    assert preset.lora is not None, f"preset {preset.name} has neither small_model nor lora"
    model = apply_lora(model, preset.lora)
    return MLLM(model, tokenizer, transform, None)


def enable_gradient_checkpointing(mllm: MLLM, preset: TrainPreset) -> None:
    """Recompute activations in the backward pass when `preset.gradient_checkpointing` says so."""
    if not preset.gradient_checkpointing:
        return
    if hasattr(mllm.model, "activation_checkpointing_enable"):  # transformers >= 5.2x
        mllm.model.activation_checkpointing_enable({"use_reentrant": False})
    else:
        mllm.model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    if is_adapter(mllm.model):
        mllm.model.enable_input_require_grads()
