"""Supervised fine-tuning of an MLLM on (image, human turn, answer) samples.

One loop for both presets: the `cpu` preset builds a small LLaVA (tokenizer trained on the
samples' text) and trains every weight; the `paper` preset loads a base LLaVA and trains a
LoRA adapter plus the projector at their own learning rates. The loss is on answer tokens
only. Multi-GPU runs go through accelerate (`accelerate launch -m phoenix.cli train ...`).

Resumable: every `checkpoint_every` steps `out/checkpoints/step_N/` gets the weights
(save_pretrained), the optimizer and RNG state (safetensors + JSON) and the trainer state;
the data order is a pure function of (seed, epoch), so a resumed run sees the same batches
it would have. The final model goes to `out/model/`, the loss curve to `out/loss_curve.png`.
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from phoenix.mllm.checkpoint import MLLM, CheckpointError, MLLMMeta, load_base, load_mllm
from phoenix.mllm.images import ImageTransform, random_shift
from phoenix.mllm.lora import apply_lora, is_adapter
from phoenix.mllm.presets import TrainPreset
from phoenix.mllm.state_io import load_optimizer, load_rng, save_optimizer, save_rng
from phoenix.mllm.tower_pretraining import pretrain_tower

IGNORE = -100
STATE_FILE = "trainer_state.json"
KEEP_CHECKPOINTS = 2


class TrainingError(ValueError):
    """A training run that cannot start or continue; the message says why."""


@dataclass(frozen=True)
class Sample:
    image: np.ndarray  # uint8 (H, W, 3), upright
    human: str  # "<image>\n{question}"
    answer: str


@dataclass
class RunConfig:
    preset: TrainPreset
    out: Path
    purpose: str
    vocabulary_hash: str
    base: Path | None = None  # paper preset: the LLaVA checkpoint to adapt
    init_from: Path | None = None  # continue from an earlier checkpoint (lifelong learning)
    resume: bool = False
    overwrite: bool = False
    seed: int = 0
    max_steps: int | None = None  # stop early (tests, smoke runs); the schedule still uses epochs
    threads: int = 1
    progress: bool = True
    tokenizer_corpus: Sequence[str] = ()  # extra text for the `cpu` tokenizer (e.g. the vocabulary)
    extra_meta: dict = field(default_factory=dict)


@dataclass
class TrainResult:
    model_dir: Path
    steps: int
    total_steps: int
    final_loss: float
    val_loss: float | None
    seconds: float
    samples_per_s: float
    history: list[dict]


# ---------------------------------------------------------------------------------------------
# model setup


def _new_model(cfg: RunConfig, samples: Sequence[Sample]) -> MLLM:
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


def _param_groups(mllm: MLLM, preset: TrainPreset) -> list[dict]:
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


# ---------------------------------------------------------------------------------------------
# data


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


# ---------------------------------------------------------------------------------------------
# checkpoints


def _checkpoints(out: Path) -> list[Path]:
    root = out / "checkpoints"
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_") and (p / STATE_FILE).is_file()]
    return sorted(found, key=lambda p: int(p.name.split("_")[1]))


def saved_preset(out: Path) -> TrainPreset | None:
    """The preset the run in `out` was started with, from its latest checkpoint (None: none)."""
    checkpoints = _checkpoints(Path(out))
    if not checkpoints:
        return None
    raw = json.loads((checkpoints[-1] / STATE_FILE).read_text()).get("preset")
    return TrainPreset.from_json(raw) if raw else None


def _meta(cfg: RunConfig, mllm: MLLM, steps: int) -> MLLMMeta:
    adapter = is_adapter(mllm.model)
    base = None
    if adapter:
        base = str(Path(mllm.model.peft_config["default"].base_model_name_or_path or cfg.base or "").resolve())
    return MLLMMeta(
        purpose=cfg.purpose,
        preset=cfg.preset.name,
        vocabulary_hash=cfg.vocabulary_hash,
        base_model=base,
        adapter=adapter,
        trained_steps=steps,
        extra={**cfg.extra_meta, "init_from": str(cfg.init_from) if cfg.init_from else None},
    )


def _save_checkpoint(cfg: RunConfig, mllm: MLLM, optimizer, state: dict) -> Path:
    path = cfg.out / "checkpoints" / f"step_{state['step']:07d}"
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    mllm.save(tmp, _meta(cfg, mllm, state["step"]))
    save_optimizer(optimizer, tmp)
    save_rng(tmp)
    (tmp / STATE_FILE).write_text(json.dumps(state))
    shutil.rmtree(path, ignore_errors=True)
    tmp.rename(path)  # a checkpoint directory is complete or absent
    for old in _checkpoints(cfg.out)[:-KEEP_CHECKPOINTS]:
        shutil.rmtree(old, ignore_errors=True)
    return path


def plot_loss_curve(history: list[dict], val_history: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    if history:
        steps = np.array([h["step"] for h in history])
        loss = np.array([h["loss"] for h in history])
        ax.plot(steps, loss, color="tab:blue", alpha=0.3, lw=1, label="train (per step)")
        k = max(1, len(loss) // 30)
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1 :], smooth, color="tab:blue", lw=2, label=f"train ({k}-step mean)")
    if val_history:
        ax.plot([v["step"] for v in val_history], [v["loss"] for v in val_history], "o-", color="tab:orange", label="held-out")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("answer-token cross-entropy")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# the loop


def _prepare_out(cfg: RunConfig) -> list[Path]:
    existing = _checkpoints(cfg.out)
    if cfg.resume:
        if not existing:
            raise TrainingError(f"{cfg.out}: no checkpoints to resume from")
        return existing
    if cfg.out.exists() and any(cfg.out.iterdir()):
        if not cfg.overwrite:
            raise TrainingError(f"{cfg.out} is not empty; pass --resume to continue it or --overwrite to replace it")
        shutil.rmtree(cfg.out)
    return []


def train_mllm(
    cfg: RunConfig,
    train: Sequence[Sample],
    val: Sequence[Sample] = (),
    on_step: Callable[[int, float], None] | None = None,
) -> TrainResult:
    """Train and save to `cfg.out/model`; see the module docstring for the layout."""
    from accelerate import Accelerator

    if not train:
        raise TrainingError("no training samples")
    torch.set_num_threads(cfg.threads)
    checkpoints = _prepare_out(cfg)
    cfg.out.mkdir(parents=True, exist_ok=True)
    preset = cfg.preset
    state = {"step": 0, "history": [], "val_history": [], "seconds": 0.0, "seed": cfg.seed}

    if checkpoints:
        latest = checkpoints[-1]
        mllm = load_mllm(latest, cfg.vocabulary_hash, dtype=getattr(torch, preset.dtype), trainable=True, merge_adapter=False)
        state = json.loads((latest / STATE_FILE).read_text())
        if state.get("preset"):  # the tower's rate decides the optimizer's groups: keep the run's own
            preset = replace(preset, tower_lr_scale=TrainPreset.from_json(state["preset"]).tower_lr_scale)
    elif cfg.init_from is not None:
        try:
            mllm = load_mllm(cfg.init_from, cfg.vocabulary_hash, dtype=getattr(torch, preset.dtype), trainable=True, merge_adapter=False)
        except CheckpointError as exc:
            raise TrainingError(f"--init-from: {exc}") from None
    else:
        mllm = _new_model(cfg, train)
        if preset.tower_pretrain_epochs > 0 and preset.small_model is not None:
            state["tower_pretraining"] = pretrain_tower(
                mllm, train, preset.tower_pretrain_epochs, cfg.seed, preset.augment_shift, cfg.progress, heldout=val
            )
        else:
            # A fresh, unpretrained tower has everything to learn: no reduced rate for it.
            preset = replace(preset, tower_lr_scale=1.0)
    mllm.model.train()
    if preset.gradient_checkpointing:
        if hasattr(mllm.model, "activation_checkpointing_enable"):  # transformers >= 5.2x
            mllm.model.activation_checkpointing_enable({"use_reentrant": False})
        else:
            mllm.model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        if is_adapter(mllm.model):
            mllm.model.enable_input_require_grads()

    train_data = encode_samples(mllm, train)
    val_data = encode_samples(mllm, val) if val else None

    accelerator = Accelerator(
        mixed_precision="bf16" if preset.dtype == "bfloat16" and torch.cuda.is_available() else "no", cpu=not torch.cuda.is_available()
    )
    world = accelerator.num_processes
    micro = max(1, min(preset.micro_batch_size, preset.batch_size // world))
    accumulation = max(1, preset.batch_size // (micro * world))
    global_batch = micro * accumulation * world
    steps_per_epoch = max(1, math.ceil(len(train_data) / global_batch))
    total_steps = preset.epochs * steps_per_epoch
    last_step = min(total_steps, cfg.max_steps) if cfg.max_steps else total_steps

    optimizer = torch.optim.AdamW(_param_groups(mllm, preset), betas=(0.9, 0.98))
    base_lrs = [g["lr"] for g in optimizer.param_groups]
    if checkpoints:
        load_optimizer(optimizer, checkpoints[-1])
        load_rng(checkpoints[-1])
    model, optimizer = accelerator.prepare(mllm.model, optimizer)

    step = int(state["step"])
    start_step = step
    started = time.perf_counter()
    seconds_before = float(state["seconds"])
    bar = tqdm(total=last_step, initial=step, desc=f"train {cfg.purpose} ({preset.name})", unit="step",
               disable=not (cfg.progress and accelerator.is_main_process), dynamic_ncols=True)

    def snapshot() -> dict:
        return {**state, "step": step, "seconds": seconds_before + time.perf_counter() - started,
                "total_steps": total_steps, "preset": preset.to_json()}

    try:
        while step < last_step:
            epoch, within = divmod(step, steps_per_epoch)
            order = epoch_order(len(train_data), cfg.seed, epoch)
            batch_index = order[within * global_batch : (within + 1) * global_batch] or order[:global_batch]
            mine = batch_index[accelerator.process_index :: world]
            factor = lr_factor(step, total_steps, preset.warmup_fraction)
            for group, base_lr in zip(optimizer.param_groups, base_lrs):
                group["lr"] = base_lr * factor
            generator = torch.Generator().manual_seed(cfg.seed * 7919 + step)
            torch.manual_seed(cfg.seed * 104_729 + step)  # dropout: a pure function of the step
            chunks = [mine[i : i + micro] for i in range(0, len(mine), micro)] or [mine]
            n_tokens = sum(sum(1 for t in train_data.labels[i][1:] if t != IGNORE) for i in mine)
            step_loss = 0.0
            for j, chunk in enumerate(chunks):
                batch = collate(mllm, train_data, chunk, preset.augment_shift, generator)
                batch = {k: v.to(accelerator.device) for k, v in batch.items()}
                batch["pixel_values"] = batch["pixel_values"].to(mllm.dtype)
                chunk_tokens = int((batch["labels"][:, 1:] != IGNORE).sum())
                sync = contextlib.nullcontext() if j == len(chunks) - 1 else accelerator.no_sync(model)
                with sync:
                    loss = model(**batch).loss
                    accelerator.backward(loss * chunk_tokens / max(n_tokens, 1))
                step_loss += float(loss.detach()) * chunk_tokens / max(n_tokens, 1)
            accelerator.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            step += 1
            state["history"].append({"step": step, "loss": step_loss, "lr": base_lrs[0] * factor})
            bar.update(1)
            bar.set_postfix(loss=f"{step_loss:.4f}", lr=f"{base_lrs[0] * factor:.1e}", epoch=epoch + 1)
            if on_step is not None:
                on_step(step, step_loss)
            end_of_epoch = step % steps_per_epoch == 0 or step == last_step
            if val_data is not None and end_of_epoch:
                state["val_history"].append({"step": step, "loss": evaluate_loss(mllm, val_data)})
                bar.set_postfix(loss=f"{step_loss:.4f}", val=f"{state['val_history'][-1]['loss']:.4f}", epoch=epoch + 1)
            if accelerator.is_main_process and (step % preset.checkpoint_every == 0 or end_of_epoch):
                _save_checkpoint(cfg, mllm, optimizer, snapshot())
    except KeyboardInterrupt:
        if accelerator.is_main_process and step > 0:
            _save_checkpoint(cfg, mllm, optimizer, snapshot())
        bar.close()
        raise
    bar.close()

    final = snapshot()
    model_dir = cfg.out / "model"
    if accelerator.is_main_process:
        shutil.rmtree(model_dir, ignore_errors=True)
        mllm.save(model_dir, _meta(cfg, mllm, step))
        (cfg.out / "train_log.json").write_text(json.dumps(final, indent=1))
        plot_loss_curve(final["history"], final["val_history"], cfg.out / "loss_curve.png",
                        f"{cfg.purpose} · preset {preset.name} · {len(train_data)} samples")
    history = final["history"]
    elapsed = time.perf_counter() - started
    return TrainResult(
        model_dir=model_dir,
        steps=step,
        total_steps=total_steps,
        final_loss=history[-1]["loss"] if history else float("nan"),
        val_loss=final["val_history"][-1]["loss"] if final["val_history"] else None,
        seconds=final["seconds"],
        samples_per_s=(step - start_step) * global_batch / max(elapsed, 1e-9),
        history=history,
    )
