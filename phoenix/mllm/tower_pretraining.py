"""Supervised warm start of a from-scratch vision tower, before the LLaVA is trained.

A real LLaVA starts from a pretrained CLIP; the `cpu` preset's tower starts from random
weights. Trained alone as a classifier of the samples' answers (mean image token, a linear
head that is thrown away afterwards), the stemmed tower reaches the CNN reference within ten
epochs, while the full LLaVA, learning to see and to read its own image tokens at once,
lags far behind (docs/benchmarks.md). So the `cpu` preset can first train the tower this
way (`TrainPreset.tower_pretrain_epochs`), then the whole LLaVA as usual.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

TOWER_LR = 1e-3
TOWER_BATCH = 64


def vision_tower(model: nn.Module) -> nn.Module:
    """The vision tower of a LlavaForConditionalGeneration (or of a LlavaModel)."""
    inner = getattr(model, "model", model)
    return inner.vision_tower


def pretrain_tower(mllm, samples: Sequence, epochs: int, seed: int = 0, shift: int = 0, progress: bool = True) -> dict:
    """Train `mllm`'s vision tower in place to classify each sample's answer; returns a summary
    (classes, final-epoch training accuracy)."""
    from phoenix.mllm.training import _normalise, _shift

    answers = sorted({s.answer for s in samples})
    if len(answers) < 2 or epochs <= 0:
        return {"classes": len(answers), "epochs": 0, "train_accuracy": None}
    index = {answer: i for i, answer in enumerate(answers)}
    target = torch.tensor([index[s.answer] for s in samples])
    images = torch.from_numpy(np.stack([mllm.transform.to_uint8(s.image) for s in samples]))
    tower = vision_tower(mllm.model)
    head = nn.Linear(tower.config.hidden_size, len(answers))
    params = list(tower.parameters()) + list(head.parameters())
    optimizer = torch.optim.AdamW(params, lr=TOWER_LR, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(seed * 31 + 7)
    was_training = tower.training
    tower.train()
    accuracy = 0.0
    bar = tqdm(range(epochs), desc="pretrain vision tower", unit="epoch", disable=not progress, dynamic_ncols=True)
    for _ in bar:
        hits = 0
        for batch in torch.randperm(len(samples), generator=generator).split(TOWER_BATCH):
            pixels = _shift(_normalise(mllm, images[batch]), shift, generator).to(mllm.dtype)
            tokens = tower(pixel_values=pixels).last_hidden_state[:, 1:]  # as LLaVA sees them: no CLS
            logits = head(tokens.mean(1))
            loss = F.cross_entropy(logits, target[batch])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            optimizer.step()
            hits += int((logits.argmax(1) == target[batch]).sum())
        accuracy = hits / len(samples)
        bar.set_postfix(loss=f"{float(loss.detach()):.3f}", train_acc=f"{accuracy:.3f}")
    tower.train(was_training)
    return {"classes": len(answers), "epochs": epochs, "train_accuracy": accuracy}
