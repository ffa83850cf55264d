"""A run directory's resumable checkpoints: `out/checkpoints/step_N/` holds the weights
(save_pretrained), the optimizer and RNG state (safetensors + JSON, `phoenix.mllm.state_io`)
and the trainer state (`trainer_state.json`: step, loss history, seconds, the preset). A
checkpoint directory is complete or absent; the latest `KEEP_CHECKPOINTS` are kept."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from phoenix.mllm.checkpoint import MLLM, MLLMMeta
from phoenix.mllm.lora import is_adapter
from phoenix.mllm.presets import TrainPreset
from phoenix.mllm.run_config import RunConfig, TrainingError
from phoenix.mllm.state_io import save_optimizer, save_rng
from phoenix.mllm.tower_pretraining import saved_state_meta

STATE_FILE = "trainer_state.json"
KEEP_CHECKPOINTS = 2


def list_checkpoints(out: Path) -> list[Path]:
    """The complete checkpoints of the run in `out`, oldest first."""
    root = out / "checkpoints"
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_") and (p / STATE_FILE).is_file()]
    return sorted(found, key=lambda p: int(p.name.split("_")[1]))


def read_state(checkpoint: Path) -> dict:
    """The trainer state a checkpoint was saved with."""
    return json.loads((checkpoint / STATE_FILE).read_text())


def saved_preset(out: Path) -> TrainPreset | None:
    """The preset the run in `out` was started with, from its latest checkpoint, or from its
    tower pretraining's state if it stopped before one (None: neither)."""
    checkpoints = list_checkpoints(Path(out))
    if checkpoints:
        raw = read_state(checkpoints[-1]).get("preset")
    else:
        raw = (saved_state_meta(out) or {}).get("preset")
    return TrainPreset.from_json(raw) if raw else None


def prepare_out(cfg: RunConfig) -> list[Path]:
    """The checkpoints to resume from (`cfg.resume`), or [] after making sure `cfg.out` may be
    written (empty, or emptied with `cfg.overwrite`)."""
    existing = list_checkpoints(cfg.out)
    if cfg.resume:
        if not existing and saved_state_meta(cfg.out) is None:  # a run stopped in its tower pretraining resumes there
            raise TrainingError(f"{cfg.out}: no checkpoints to resume from")
        return existing
    if cfg.out.exists() and any(cfg.out.iterdir()):
        if not cfg.overwrite:
            raise TrainingError(f"{cfg.out} is not empty; pass --resume to continue it or --overwrite to replace it")
        shutil.rmtree(cfg.out)
    return []


def run_meta(cfg: RunConfig, mllm: MLLM, steps: int) -> MLLMMeta:
    """The `phoenix_mllm.json` of a checkpoint or the final model of the run."""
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


def save_checkpoint(cfg: RunConfig, mllm: MLLM, optimizer, state: dict) -> Path:
    path = cfg.out / "checkpoints" / f"step_{state['step']:07d}"
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    mllm.save(tmp, run_meta(cfg, mllm, state["step"]))
    save_optimizer(optimizer, tmp)
    save_rng(tmp)
    (tmp / STATE_FILE).write_text(json.dumps(state))
    shutil.rmtree(path, ignore_errors=True)
    tmp.rename(path)  # a checkpoint directory is complete or absent
    for old in list_checkpoints(cfg.out)[:-KEEP_CHECKPOINTS]:
        shutil.rmtree(old, ignore_errors=True)
    return path
