"""LoRA adapters (peft) on a LLaVA: the `paper` preset's fine-tuning path.

LoRA goes on the language model's attention projections; the projector is trained in full
(`modules_to_save`) and saved with the adapter; the vision tower stays frozen.
`save_pretrained` on the wrapped model writes only adapter_model.safetensors + adapter_config.json.
"""

from __future__ import annotations

from phoenix.mllm.presets import LoraSettings


def apply_lora(model, settings: LoraSettings):
    """A peft model whose only trainable weights are the adapter and the projector."""
    from peft import LoraConfig, get_peft_model

    config = LoraConfig(
        r=settings.r,
        lora_alpha=settings.alpha,
        lora_dropout=settings.dropout,
        target_modules=settings.target_modules,
        modules_to_save=list(settings.modules_to_save),
    )
    return get_peft_model(model, config)


def is_adapter(model) -> bool:
    from peft import PeftModel

    return isinstance(model, PeftModel)


def trainable_parameter_count(model) -> tuple[int, int]:
    """(trainable, total) parameter counts."""
    total = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return trainable, total
