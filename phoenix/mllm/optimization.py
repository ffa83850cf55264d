"""The optimizer's parameter groups (rates and weight decay per group) and the learning-rate
schedule of an MLLM run."""

from __future__ import annotations

import math

from phoenix.mllm.checkpoint import MLLM
from phoenix.mllm.lora import is_adapter
from phoenix.mllm.presets import TrainPreset
from phoenix.mllm.run_config import TrainingError


def param_groups(mllm: MLLM, preset: TrainPreset) -> list[dict]:
    """AdamW groups of the trainable parameters. Their number and order are part of a
    checkpoint's optimizer state: a resumed run must build the same ones."""
    named = [(n, p) for n, p in mllm.model.named_parameters() if p.requires_grad]
    if not named:
        raise TrainingError("the model has no trainable parameters")
    if is_adapter(mllm.model) and preset.projector_lr is not None:
        projector = [p for n, p in named if "multi_modal_projector" in n]
        rest = [p for n, p in named if "multi_modal_projector" not in n]
        groups = [{"params": rest, "lr": preset.lr, "weight_decay": preset.weight_decay}]
        if projector:
            groups.append({"params": projector, "lr": preset.projector_lr, "weight_decay": 0.0})
        return groups
    # Full training: no decay on norms, biases and embeddings (the usual transformer recipe);
    # the vision tower at its own rate when `tower_lr_scale` says so (two groups more; with the
    # default scale the groups are the two they always were, so older checkpoints resume).
    if preset.tower_lr_scale == 1.0:
        parts = [(preset.lr, named)]
    else:
        parts = [(preset.lr, [(n, p) for n, p in named if "vision_tower" not in n]),
                 (preset.lr * preset.tower_lr_scale, [(n, p) for n, p in named if "vision_tower" in n])]
    groups = []
    for lr, part in parts:
        decay = [p for n, p in part if p.ndim >= 2 and "embed" not in n]
        no_decay = [p for n, p in part if not (p.ndim >= 2 and "embed" not in n)]
        groups += [{"params": decay, "lr": lr, "weight_decay": preset.weight_decay},
                   {"params": no_decay, "lr": lr, "weight_decay": 0.0}]
    return [g for g in groups if g["params"]]


def lr_factor(step: int, total: int, warmup_fraction: float) -> float:
    """Linear warmup, then cosine decay to 10% of the peak."""
    warmup = max(1, int(total * warmup_fraction))
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress))
