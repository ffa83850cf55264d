"""Supervised fine-tuning of an MLLM on (image, human turn, answer) samples: the train loop.

One loop for both presets: the `cpu` preset builds a small LLaVA (tokenizer trained on the
samples' text) and trains every weight; the `paper` preset loads a base LLaVA and trains a
LoRA adapter plus the projector at their own learning rates. The loss is on answer tokens
only. Multi-GPU runs go through accelerate (`accelerate launch -m phoenix.cli train ...`).

Resumable: every `checkpoint_every` steps and at the last `out/checkpoints/step_N/` gets the weights
(save_pretrained), the optimizer and RNG state (safetensors + JSON) and the trainer state;
the data order is a pure function of (seed, epoch), so a resumed run sees the same batches
it would have. The final model goes to `out/model/`, the loss curve to `out/loss_curve.png`.

The parts live beside it, and the names callers use are re-exported here:
  run_config       RunConfig, TrainResult, TrainingError
  batching         Sample, encode_samples, collate, epoch_order, evaluate_loss
  model_setup      new_model (small LLaVA or base + LoRA), gradient checkpointing
  optimization     param_groups, lr_factor
  run_checkpoints  step_N/ checkpoints, saved_preset, the run directory's checks
  loss_curve       plot_loss_curve
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import torch
from tqdm import tqdm

from phoenix.mllm.batching import IGNORE, EncodedData, Sample, collate, encode_samples, epoch_order, evaluate_loss
from phoenix.mllm.checkpoint import MLLM, CheckpointError, load_mllm
from phoenix.mllm.loss_curve import plot_loss_curve
from phoenix.mllm.model_setup import enable_gradient_checkpointing, new_model
from phoenix.mllm.optimization import lr_factor, param_groups
from phoenix.mllm.presets import TrainPreset
from phoenix.mllm.run_checkpoints import (
    KEEP_CHECKPOINTS,
    STATE_FILE,
    list_checkpoints,
    prepare_out,
    read_state,
    run_meta,
    save_checkpoint,
    saved_preset,
)
from phoenix.mllm.run_config import RunConfig, TrainingError, TrainResult
from phoenix.mllm.state_io import load_optimizer, load_rng
from phoenix.mllm.tower_pretraining import STATE_DIR as TOWER_STATE_DIR
from phoenix.mllm.tower_pretraining import TowerStateError, pretrain_tower
from phoenix.threads import resolve_threads

__all__ = [
    "IGNORE", "KEEP_CHECKPOINTS", "STATE_FILE", "EncodedData", "RunConfig", "Sample", "TrainPreset", "TrainResult",
    "TrainingError", "collate", "encode_samples", "epoch_order", "evaluate_loss", "list_checkpoints", "lr_factor",
    "new_model", "param_groups", "plot_loss_curve", "saved_preset", "train_mllm",
]


def _tower_samples(cfg: RunConfig, samples: Sequence[Sample]) -> Sequence[Sample]:
    if cfg.tower_answers is None:
        return samples
    return [s for s in samples if s.answer in cfg.tower_answers]


def _starting_model(
    cfg: RunConfig, checkpoints: list[Path], train: Sequence[Sample], val: Sequence[Sample]
) -> tuple[MLLM, dict, TrainPreset]:
    """The model, trainer state and effective preset a run starts from: its latest checkpoint
    (resume), an earlier model (`init_from`) or a new model, whose tower may be pretrained first."""
    preset = cfg.preset
    state = {"step": 0, "history": [], "val_history": [], "seconds": 0.0, "seed": cfg.seed}
    dtype = getattr(torch, preset.dtype)
    if checkpoints:
        latest = checkpoints[-1]
        mllm = load_mllm(latest, cfg.vocabulary_hash, dtype=dtype, trainable=True, merge_adapter=False)
        state = read_state(latest)
        if state.get("preset"):  # the tower's rate decides the optimizer's groups: keep the run's own
            preset = replace(preset, tower_lr_scale=TrainPreset.from_json(state["preset"]).tower_lr_scale)
    elif cfg.init_from is not None:
        try:
            mllm = load_mllm(cfg.init_from, cfg.vocabulary_hash, dtype=dtype, trainable=True, merge_adapter=False)
        except CheckpointError as exc:
            raise TrainingError(f"--init-from: {exc}") from None
    else:
        mllm = new_model(cfg, train)
        if preset.tower_pretrain_epochs > 0 and preset.small_model is not None:
            try:
                tower_train, tower_val = _tower_samples(cfg, train), _tower_samples(cfg, val)
                state["tower_pretraining"] = pretrain_tower(
                    mllm, tower_train, preset.tower_pretrain_epochs, cfg.seed, preset.augment_shift, cfg.progress,
                    heldout=tower_val,
                    state_dir=cfg.out / TOWER_STATE_DIR, run_meta={"preset": preset.to_json()},
                )
            except TowerStateError as exc:
                raise TrainingError(str(exc)) from None
        else:
            # A fresh, unpretrained tower has everything to learn: no reduced rate for it.
            preset = replace(preset, tower_lr_scale=1.0)
    return mllm, state, preset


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
    threads = resolve_threads(cfg.threads)
    torch.set_num_threads(threads)
    checkpoints = prepare_out(cfg)
    cfg.out.mkdir(parents=True, exist_ok=True)
    mllm, state, preset = _starting_model(cfg, checkpoints, train, val)
    mllm.model.train()
    enable_gradient_checkpointing(mllm, preset)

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

    optimizer = torch.optim.AdamW(param_groups(mllm, preset), betas=(0.9, 0.98))
    base_lrs = [g["lr"] for g in optimizer.param_groups]
    if checkpoints:
        load_optimizer(optimizer, checkpoints[-1])
        load_rng(checkpoints[-1])
    model, optimizer = accelerator.prepare(mllm.model, optimizer)

    step = int(state["step"])
    start_step = step
    started = time.perf_counter()
    seconds_before = float(state["seconds"])
    bar = tqdm(total=last_step, initial=step, desc=f"train {cfg.purpose} ({preset.name}, {threads} thread{'s' * (threads > 1)})", unit="step",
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
            # Not at every epoch's end: a run resumes mid-epoch exactly, and short epochs (a lifelong
            # stage's fine-tuning, a tiny run) would spend more time saving than training.
            if accelerator.is_main_process and (step % preset.checkpoint_every == 0 or step == last_step):
                save_checkpoint(cfg, mllm, optimizer, snapshot())
    except KeyboardInterrupt:
        if accelerator.is_main_process and step > 0:
            save_checkpoint(cfg, mllm, optimizer, snapshot())
        bar.close()
        raise
    bar.close()

    final = snapshot()
    model_dir = cfg.out / "model"
    if accelerator.is_main_process:
        shutil.rmtree(model_dir, ignore_errors=True)
        mllm.save(model_dir, run_meta(cfg, mllm, step))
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
