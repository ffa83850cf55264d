"""Supervised warm start of a from-scratch vision tower, before the LLaVA is trained.

A real LLaVA starts from a pretrained CLIP; the `cpu` preset's tower starts from random
weights. Trained alone as a classifier of the samples' answers (mean image token, a linear
head that is thrown away afterwards), the stemmed tower reaches the CNN reference within ten
epochs, while the full LLaVA, learning to see and to read its own image tokens at once,
lags far behind (docs/benchmarks.md). So the `cpu` preset can first train the tower this
way (`TrainPreset.tower_pretrain_epochs`), then the whole LLaVA with the tower at a fraction of
the rate (`TrainPreset.tower_lr_scale`): at the full rate the LLaVA stage undid much of the
pretraining (53.7% held-out against 69.9% at a tenth, docs/benchmarks.md).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn
from tqdm import tqdm

from phoenix.mllm.images import random_shift
from phoenix.mllm.state_io import load_optimizer, save_optimizer

TOWER_LR = 1e-3
TOWER_BATCH = 64
STATE_DIR = "tower_pretraining"  # in a run's directory: the pretraining's state after its last finished epoch


def vision_tower(model: nn.Module) -> nn.Module:
    """The vision tower of a LlavaForConditionalGeneration (or of a LlavaModel)."""
    inner = getattr(model, "model", model)
    return inner.vision_tower


def _classify(mllm, tower: nn.Module, head: nn.Module, pixels: torch.Tensor) -> torch.Tensor:
    tokens = tower(pixel_values=pixels.to(mllm.dtype)).last_hidden_state[:, 1:]  # as LLaVA sees them: no CLS
    return head(tokens.mean(1))


def _accuracy(mllm, tower: nn.Module, head: nn.Module, images: torch.Tensor, target: torch.Tensor) -> float:
    tower.eval()
    with torch.no_grad():
        hits = sum(int((_classify(mllm, tower, head, mllm.transform.normalise(images[b])).argmax(1) == target[b]).sum())
                   for b in torch.arange(len(images)).split(256))
    tower.train()
    return hits / max(len(images), 1)


class TowerStateError(ValueError):
    """A saved pretraining state that does not belong to this run."""


def _save_state(directory: Path, tower: nn.Module, head: nn.Module, optimizer, generator: torch.Generator,
                meta: dict) -> None:
    """Everything the next epoch depends on, swapped in whole: a kill mid-write leaves the last epoch's."""
    fresh = directory.with_name(directory.name + ".partial")
    shutil.rmtree(fresh, ignore_errors=True)
    fresh.mkdir(parents=True)
    tensors = {f"tower.{k}": v.detach().contiguous() for k, v in tower.state_dict().items()}
    tensors.update({f"head.{k}": v.detach().contiguous() for k, v in head.state_dict().items()})
    tensors["generator"] = generator.get_state()
    save_file(tensors, str(fresh / "weights.safetensors"))
    save_optimizer(optimizer, fresh)
    (fresh / "state.json").write_text(json.dumps(meta))
    old = directory.with_name(directory.name + ".old")
    if directory.exists():
        os.replace(directory, old)
    os.replace(fresh, directory)
    shutil.rmtree(old, ignore_errors=True)


def _load_state(directory: Path, tower: nn.Module, head: nn.Module, optimizer, generator: torch.Generator,
                answers: list[str]) -> dict | None:
    """The saved state's meta after loading it into the tower, head, optimizer and generator; None if none."""
    meta = _read_meta(directory)
    if meta is None:
        return None
    if meta.get("answers") != answers:
        raise TowerStateError(f"{directory}: the saved tower pretraining classified other answers than this run's "
                              "data; start the run again with --overwrite")
    tensors = load_file(str(directory / "weights.safetensors"))
    tower.load_state_dict({k[len("tower."):]: v for k, v in tensors.items() if k.startswith("tower.")})
    head.load_state_dict({k[len("head."):]: v for k, v in tensors.items() if k.startswith("head.")})
    generator.set_state(tensors["generator"])
    load_optimizer(optimizer, directory)
    return meta


def _read_meta(directory: Path) -> dict | None:
    path = directory / "state.json"
    return json.loads(path.read_text()) if path.is_file() else None


def saved_state_meta(run_dir: Path) -> dict | None:
    """The meta of the pretraining state a run saved (None: none)."""
    return _read_meta(Path(run_dir) / STATE_DIR)


def pretrain_tower(
    mllm, samples: Sequence, epochs: int, seed: int = 0, shift: int = 0, progress: bool = True, heldout: Sequence = (),
    state_dir: Path | None = None, run_meta: dict | None = None,
) -> dict:
    """Train `mllm`'s vision tower in place to classify each sample's answer; returns a summary
    (classes, final-epoch training accuracy and, given `heldout` samples, held-out accuracy per
    epoch: the tower's own level, before the LLaVA learns to read it).

    With `state_dir` the state is saved there after every epoch, and a state found there is
    continued from (an interrupted run's epochs are not trained again): the same weights as an
    uninterrupted run, since the model it starts from is built from the run's seed. `run_meta`
    is stored beside it (the run's preset, so a resume keeps the run's own schedule)."""
    answers = sorted({s.answer for s in samples})
    if len(answers) < 2 or epochs <= 0:
        return {"classes": len(answers), "epochs": 0, "train_accuracy": None}
    index = {answer: i for i, answer in enumerate(answers)}
    target = torch.tensor([index[s.answer] for s in samples])
    images = mllm.transform.uint8_batch([s.image for s in samples])
    # Held-out answers the training set never shows cannot be right; they count as misses (-1).
    val_target = torch.tensor([index.get(s.answer, -1) for s in heldout], dtype=torch.long)
    val_images = mllm.transform.uint8_batch([s.image for s in heldout]) if heldout else None
    tower = vision_tower(mllm.model)
    head = nn.Linear(tower.config.hidden_size, len(answers))
    params = list(tower.parameters()) + list(head.parameters())
    optimizer = torch.optim.AdamW(params, lr=TOWER_LR, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(seed * 31 + 7)
    was_training = tower.training
    tower.train()
    accuracy, heldout_history, done = 0.0, [], 0
    saved = _load_state(Path(state_dir), tower, head, optimizer, generator, answers) if state_dir else None
    if saved is not None:
        done, accuracy, heldout_history = saved["epochs_done"], saved["train_accuracy"], saved["heldout_accuracy"]
    bar = tqdm(range(done, epochs), desc="pretrain vision tower", unit="epoch", disable=not progress,
               dynamic_ncols=True, initial=done, total=epochs)
    for epoch in bar:
        hits = 0
        for batch in torch.randperm(len(samples), generator=generator).split(TOWER_BATCH):
            pixels = random_shift(mllm.transform.normalise(images[batch]), shift, generator)
            logits = _classify(mllm, tower, head, pixels)
            loss = F.cross_entropy(logits, target[batch])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            optimizer.step()
            hits += int((logits.argmax(1) == target[batch]).sum())
        accuracy = hits / len(samples)
        shown = {"loss": f"{float(loss.detach()):.3f}", "train_acc": f"{accuracy:.3f}"}
        if val_images is not None:
            heldout_history.append(_accuracy(mllm, tower, head, val_images, val_target))
            shown["heldout_acc"] = f"{heldout_history[-1]:.3f}"
        bar.set_postfix(shown)
        if state_dir:
            _save_state(Path(state_dir), tower, head, optimizer, generator,
                        {**(run_meta or {}), "answers": answers, "epochs_done": epoch + 1,
                         "train_accuracy": accuracy, "heldout_accuracy": heldout_history})
    tower.train(was_training)
    summary = {"classes": len(answers), "epochs": epochs, "train_accuracy": accuracy}
    if heldout_history:
        summary["heldout_accuracy"] = heldout_history
    return summary
