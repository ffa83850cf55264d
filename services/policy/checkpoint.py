"""Checkpoints: safetensors for tensors, JSON for everything else. Nothing is pickled.

A checkpoint directory holds
  config.json                  model config, train config, vocabulary hash, normalisation stats
  model.safetensors            the EMA weights (what inference uses)
  training_state.safetensors   raw weights and optimizer moments (for --resume)
  training_state.json          step, optimizer hyper-parameters, loss history

Loading refuses a checkpoint whose motion vocabulary hash differs from this code's: the
codebook rows are indexed by vocabulary position, so another vocabulary would silently remap
every instruction.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from phoenix.vocabulary import VOCABULARY_SIZE, vocabulary_hash
from services.policy.configuration import ConfigError, PolicyConfig, TrainConfig
from services.policy.policy import MotionDiffusionPolicy, Normalizer

FORMAT = "phoenix-policy/1"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
STATE_FILE = "training_state.safetensors"
STATE_JSON = "training_state.json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message says which file and why."""


@dataclass
class CheckpointMeta:
    policy: PolicyConfig
    train: TrainConfig
    action_norm: Normalizer
    proprio_norm: Normalizer
    step: int = 0
    checkpoint_id: str = ""
    data: list[str] = field(default_factory=list)
    tasks: list[str] = field(default_factory=list)
    train_seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "checkpoint_id": self.checkpoint_id,
            "vocabulary_hash": vocabulary_hash(),
            "vocabulary_size": VOCABULARY_SIZE,
            "policy": self.policy.to_dict(),
            "train": self.train.to_dict(),
            "normalization": {"action": self.action_norm.to_dict(), "proprio": self.proprio_norm.to_dict()},
            "step": self.step,
            "data": self.data,
            "tasks": self.tasks,
            "train_seconds": self.train_seconds,
            "extra": self.extra,
            "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }


def _atomic_write_json(path: Path, payload: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    os.replace(tmp, path)


def _atomic_save(tensors: dict[str, torch.Tensor], path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp))
    os.replace(tmp, path)


def _weights_id(path: Path, preset: str) -> str:
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    return f"{preset}-{digest}"


def save_checkpoint(
    directory: Path,
    meta: CheckpointMeta,
    weights: dict[str, torch.Tensor],
    training_state: dict[str, torch.Tensor] | None = None,
    training_json: dict[str, Any] | None = None,
) -> str:
    """Write a checkpoint; files are replaced atomically so an interrupted save keeps the old one."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    _atomic_save(weights, directory / WEIGHTS_FILE)
    if training_state is not None:
        _atomic_save(training_state, directory / STATE_FILE)
        _atomic_write_json(directory / STATE_JSON, training_json or {})
    meta.checkpoint_id = _weights_id(directory / WEIGHTS_FILE, meta.policy.preset)
    _atomic_write_json(directory / CONFIG_FILE, meta.to_json())  # last: marks the checkpoint complete
    return meta.checkpoint_id


def read_meta(directory: Path) -> CheckpointMeta:
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint: {directory} is not a directory")
    path = directory / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"checkpoint: {path} not found (is {directory} a policy checkpoint?)")
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"checkpoint: {path} is not valid JSON ({exc})") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint: {path} has format {raw.get('format') if isinstance(raw, dict) else None!r}, expected {FORMAT!r}")
    theirs, ours = raw.get("vocabulary_hash"), vocabulary_hash()
    if theirs != ours:
        raise CheckpointError(
            f"checkpoint: {directory} was trained with motion vocabulary hash {theirs!r}, but this code's "
            f"vocabulary hash is {ours!r}; its codebook rows would mean other instructions. Retrain the "
            f"policy with this vocabulary, or run the Phoenix version it was trained with."
        )
    try:
        policy = PolicyConfig.from_dict(raw["policy"])
        norm = raw["normalization"]
        return CheckpointMeta(
            policy=policy,
            train=TrainConfig.from_dict(raw.get("train", {})),
            action_norm=Normalizer.from_dict(norm["action"], policy.action_dim, "action"),
            proprio_norm=Normalizer.from_dict(norm["proprio"], policy.proprio_dim, "proprio"),
            step=int(raw.get("step", 0)),
            checkpoint_id=str(raw.get("checkpoint_id", "")),
            data=list(raw.get("data", [])),
            tasks=list(raw.get("tasks", [])),
            train_seconds=float(raw.get("train_seconds", 0.0)),
            extra=dict(raw.get("extra", {})),
        )
    except (KeyError, TypeError, ConfigError, ValueError) as exc:
        raise CheckpointError(f"checkpoint: {path} is incomplete or invalid: {exc}") from None


def load_policy(directory: Path) -> tuple[MotionDiffusionPolicy, CheckpointMeta]:
    """The policy with its EMA weights, in eval mode."""
    directory = Path(directory)
    meta = read_meta(directory)
    path = directory / WEIGHTS_FILE
    if not path.is_file():
        raise CheckpointError(f"checkpoint: {path} not found")
    policy = MotionDiffusionPolicy(meta.policy, meta.action_norm, meta.proprio_norm)
    try:
        tensors = load_file(str(path))
        policy.net.load_state_dict(tensors, strict=True)
    except (RuntimeError, OSError, ValueError, SafetensorError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"checkpoint: {path} does not match its config.json: {first}") from None
    policy.eval()
    return policy, meta


def load_training_state(directory: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    directory = Path(directory)
    tensors_path, json_path = directory / STATE_FILE, directory / STATE_JSON
    if not tensors_path.is_file() or not json_path.is_file():
        raise CheckpointError(f"checkpoint: {directory} has no training state to resume from ({STATE_FILE}, {STATE_JSON})")
    try:
        return load_file(str(tensors_path)), json.loads(json_path.read_text())
    except (OSError, ValueError, SafetensorError) as exc:
        raise CheckpointError(f"checkpoint: training state in {directory} is unreadable: {exc}") from None


# -- optimizer state as flat tensors + JSON ------------------------------------------------------
def optimizer_to_flat(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    for idx, values in state["state"].items():
        for name, value in values.items():
            tensors[f"optim.{idx}.{name}"] = value if torch.is_tensor(value) else torch.tensor(value)
    return tensors, {"param_groups": state["param_groups"]}


def optimizer_from_flat(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], groups: dict[str, Any]) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": groups["param_groups"]})
