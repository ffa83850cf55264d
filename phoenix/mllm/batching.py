"""The training data of an MLLM run: (image, human turn, answer) samples, their token ids
with answer-only labels, padded batches, the per-epoch order and the held-out loss."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from phoenix.mllm.checkpoint import MLLM
from phoenix.mllm.images import random_shift

IGNORE = -100  # the label of a token the loss skips (prompt, image and padding tokens)


@dataclass(frozen=True)
class Sample:
    image: np.ndarray  # uint8 (H, W, 3), upright
    human: str  # "<image>\n{question}"
    answer: str


@dataclass
class EncodedData:
    images: torch.Tensor  # uint8 (N, S, S, 3)
    input_ids: list[list[int]]
    labels: list[list[int]]

    def __len__(self) -> int:
        return len(self.input_ids)


def encode_samples(mllm: MLLM, samples: Sequence[Sample]) -> EncodedData:
    ids, labels = [], []
    prompt_cache: dict[str, list[int]] = {}
    for s in samples:
        if s.human not in prompt_cache:
            prompt_cache[s.human] = mllm.codec.prompt_ids(s.human)
        prompt = prompt_cache[s.human]
        answer = mllm.codec.answer_ids(s.human, s.answer)
        ids.append(prompt + answer)
        labels.append([IGNORE] * len(prompt) + answer)
    return EncodedData(mllm.transform.uint8_batch([s.image for s in samples]), ids, labels)


def collate(mllm: MLLM, data: EncodedData, index: Sequence[int], shift: int = 0, generator=None) -> dict:
    pad = mllm.tokenizer.pad_token_id if mllm.tokenizer.pad_token_id is not None else 0
    length = max(len(data.input_ids[i]) for i in index)
    ids = torch.full((len(index), length), pad, dtype=torch.long)
    labels = torch.full((len(index), length), IGNORE, dtype=torch.long)
    mask = torch.zeros((len(index), length), dtype=torch.long)
    for row, i in enumerate(index):
        n = len(data.input_ids[i])
        ids[row, :n] = torch.tensor(data.input_ids[i])
        labels[row, :n] = torch.tensor(data.labels[i])
        mask[row, :n] = 1
    pixels = mllm.transform.normalise(data.images[list(index)])
    if shift and generator is not None:
        pixels = random_shift(pixels, shift, generator)
    return {"input_ids": ids, "labels": labels, "attention_mask": mask, "pixel_values": pixels}


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    """The sample order of one epoch: a pure function of (seed, epoch), so a resumed run sees
    the batches it would have seen."""
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    return torch.randperm(n, generator=g).tolist()


@torch.no_grad()
def evaluate_loss(mllm: MLLM, data: EncodedData, batch_size: int = 64) -> float:
    was_training = mllm.model.training
    mllm.model.eval()
    total, tokens = 0.0, 0
    for start in range(0, len(data), batch_size):
        batch = collate(mllm, data, range(start, min(start + batch_size, len(data))))
        batch = {k: v.to(mllm.device) for k, v in batch.items()}
        batch["pixel_values"] = batch["pixel_values"].to(mllm.dtype)
        n = int((batch["labels"][:, 1:] != IGNORE).sum())
        total += float(mllm.model(**batch).loss) * n
        tokens += n
    mllm.model.train(was_training)
    return total / max(tokens, 1)
