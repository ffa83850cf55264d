"""Saving and loading MLLM checkpoints: a full model directory or a LoRA adapter on a base.

A Phoenix checkpoint is what `save_pretrained` writes (config.json, generation_config.json,
model.safetensors or adapter_model.safetensors, tokenizer files, preprocessor_config.json) plus
`phoenix_mllm.json`: the purpose, preset, prompt format and the motion vocabulary hash. A full
model also gets what stock tooling needs (`phoenix.mllm.hf_export`): a LlavaProcessor with our
chat template (processor_config.json, chat_template.jinja) and, for the conv-stem tower, the
model code (modeling_phoenix_llava.py) with config.json's `auto_map`, so plain transformers and
`transformers serve` load it with `trust_remote_code=True`. A checkpoint trained on another
vocabulary is refused: its indices would mean other motions. Nothing is fetched from a hub;
paths must be local directories. Checkpoints saved before the stock files existed (a `llava`
config.json naming the tower's model type) still load here.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before transformers reads it

import torch

import phoenix.mllm.conv_stem_clip  # noqa: F401  (registers the conv-stem tower with the Auto classes)
from phoenix.mllm.images import ImageTransform
from phoenix.mllm.prompting import DEFAULT_PROMPT_FORMAT, PromptCodec

META_FILE = "phoenix_mllm.json"
META_FORMAT = "phoenix-mllm/1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message says why."""


@dataclass
class MLLMMeta:
    purpose: str  # "mpm", "mcm", ...
    preset: str
    vocabulary_hash: str
    prompt_format: str = DEFAULT_PROMPT_FORMAT
    base_model: str | None = None  # for a LoRA adapter: the base model directory
    adapter: bool = False
    trained_steps: int = 0
    created: float = field(default_factory=time.time)
    extra: dict = field(default_factory=dict)
    format: str = META_FORMAT

    @property
    def camera(self) -> str:
        """The camera the checkpoint learned from, the one it must be shown (its training data's;
        agentview for checkpoints from before the camera was recorded)."""
        return self.extra.get("camera") or "agentview"

    @property
    def checkpoint_id(self) -> str:
        """Names this checkpoint in logs and correction records: purpose, preset, steps, creation."""
        return f"{self.purpose}-{self.preset}-{self.trained_steps}-{int(self.created)}"

    def save(self, directory: Path) -> None:
        """Atomically: a calibration rewrites the meta of a checkpoint a server may be reading."""
        path = Path(directory) / META_FILE
        tmp = path.with_name(f".{META_FILE}.{os.getpid()}")
        tmp.write_text(json.dumps(asdict(self), indent=2))
        os.replace(tmp, path)

    @classmethod
    def load(cls, directory: Path) -> "MLLMMeta | None":
        path = Path(directory) / META_FILE
        if not path.is_file():
            return None
        try:
            raw = json.loads(path.read_text())
            known = {k: raw[k] for k in cls.__dataclass_fields__ if k in raw}
            return cls(**known)
        except (json.JSONDecodeError, TypeError) as exc:
            raise CheckpointError(f"{path}: unreadable ({exc})") from None


def resolve_model_dir(path: Path | str) -> Path:
    """A checkpoint directory, or a training run directory holding one in `model/`."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint directory")
    if not path.is_dir():
        raise CheckpointError(f"{path}: not a directory (a checkpoint is a save_pretrained directory)")
    if (path / "model").is_dir() and not (path / "config.json").is_file() and not (path / "adapter_config.json").is_file():
        path = path / "model"
    if not (path / "config.json").is_file() and not (path / "adapter_config.json").is_file():
        raise CheckpointError(f"{path}: no config.json or adapter_config.json; not a model checkpoint")
    return path


def learned_camera(meta: MLLMMeta | None) -> str:
    """The camera a checkpoint learned from (`MLLMMeta.camera`); agentview without a meta file."""
    return meta.camera if meta else "agentview"


class MLLM:
    """A loaded LLaVA with its tokenizer, image transform, prompt codec and metadata."""

    def __init__(self, model, tokenizer, transform: ImageTransform, meta: MLLMMeta | None, path: Path | None = None):
        self.model = model
        self.tokenizer = tokenizer
        self.transform = transform
        self.meta = meta
        self.path = path
        config = self.llava_config
        self.codec = PromptCodec(
            tokenizer=tokenizer,
            image_token_id=int(config.image_token_index),
            image_tokens=image_token_count(config),
            prompt_format=meta.prompt_format if meta else DEFAULT_PROMPT_FORMAT,
        )

    @property
    def camera(self) -> str:
        """The camera it learned from, the one to show it (`learned_camera`)."""
        return learned_camera(self.meta)

    @property
    def llava_config(self):
        return self.model.config

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.model.parameters()).dtype

    def pixel_values(self, images) -> torch.Tensor:
        return self.transform(images).to(self.device, self.dtype)

    def save(self, directory: Path, meta: MLLMMeta) -> None:
        """save_pretrained of the model (or only the adapter of a LoRA model) + tokenizer + meta;
        for a full model also the processor and model code stock tooling loads it with."""
        from phoenix.mllm.hf_export import write_stock_files
        from phoenix.mllm.lora import is_adapter

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.model.save_pretrained(directory)
        self.tokenizer.save_pretrained(directory)
        self.transform.save(directory)
        if not is_adapter(self.model):
            write_stock_files(directory, self.llava_config, self.tokenizer, self.transform, answers_in_context(meta))
        meta.save(directory)
        self.meta = meta


def image_token_count(config) -> int:
    vision = config.vision_config
    n = (vision.image_size // vision.patch_size) ** 2
    return n + (1 if config.vision_feature_select_strategy == "full" else 0)


def check_vocabulary(meta: MLLMMeta | None, path: Path, expected_hash: str | None) -> None:
    if expected_hash is None:
        return
    if meta is None:
        raise CheckpointError(f"{path}: no {META_FILE}; not a Phoenix checkpoint, so its vocabulary is unknown")
    if meta.vocabulary_hash != expected_hash:
        raise CheckpointError(
            f"{path}: trained on motion vocabulary {meta.vocabulary_hash}, this Phoenix has {expected_hash}; "
            "its instruction indices would mean other motions. Retrain it on data built with this vocabulary."
        )


def load_base(path: Path | str, dtype: torch.dtype | None = None):
    """(model, tokenizer, transform) of a full LLaVA directory (ours or a downloaded LLaVA-1.5).
    Our own classes load a `phoenix_llava` checkpoint: the code it ships is never executed here."""
    from transformers import AutoTokenizer, LlavaForConditionalGeneration

    path = resolve_model_dir(path)
    if not (path / "config.json").is_file():
        raise CheckpointError(f"{path}: a LoRA adapter, not a base model")
    model_class = LlavaForConditionalGeneration
    if _model_type(path) == phoenix.mllm.conv_stem_clip.LLAVA_MODEL_TYPE:
        model_class = phoenix.mllm.conv_stem_clip.PhoenixLlavaForConditionalGeneration
    try:
        model = model_class.from_pretrained(path, dtype=dtype, local_files_only=True)
        tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: cannot load as a LLaVA checkpoint ({exc})") from None
    transform = ImageTransform.from_directory(path, model.config.vision_config.image_size)
    return model, tokenizer, transform


def _model_type(path: Path) -> str | None:
    try:
        return json.loads((path / "config.json").read_text()).get("model_type")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None  # from_pretrained says what is wrong with it


def load_mllm(
    path: Path | str,
    expected_vocabulary_hash: str | None = None,
    dtype: torch.dtype | None = None,
    device: str | torch.device = "cpu",
    merge_adapter: bool = True,
    trainable: bool = False,
) -> MLLM:
    """Load a full checkpoint or a LoRA adapter (with its base); refuse another vocabulary.

    merge_adapter folds LoRA into the base weights for serving (no adapter overhead per call);
    trainable keeps a LoRA adapter as a PeftModel whose adapter weights can be trained on.
    """
    path = resolve_model_dir(path)
    meta = MLLMMeta.load(path)
    check_vocabulary(meta, path, expected_vocabulary_hash)
    if (path / "adapter_config.json").is_file():
        from peft import PeftModel

        base_dir = _adapter_base(path, meta)
        model, tokenizer, transform = load_base(base_dir, dtype)
        try:
            model = PeftModel.from_pretrained(model, path, is_trainable=trainable)
        except (OSError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{path}: cannot apply the LoRA adapter to {base_dir} ({exc})") from None
        if merge_adapter and not trainable:
            model = model.merge_and_unload()
    else:
        model, tokenizer, transform = load_base(path, dtype)
    model.to(device)
    model.train(trainable)
    return MLLM(model, tokenizer, transform, meta, path)


def export_stock_files(path: Path | str) -> list[str]:
    """Write what stock tooling needs (phoenix.mllm.hf_export) into an existing full checkpoint,
    e.g. one saved before those files existed; the weights are not rewritten. Returns the names
    written or changed."""
    from phoenix.mllm.hf_export import write_stock_files

    directory = resolve_model_dir(path)
    if not (directory / "config.json").is_file():
        raise CheckpointError(f"{directory}: a LoRA adapter; the base model it adapts carries the stock files")
    mllm = load_mllm(directory)
    return write_stock_files(directory, mllm.llava_config, mllm.tokenizer, mllm.transform, answers_in_context(mllm.meta))


def answers_in_context(meta: MLLMMeta | None) -> bool:
    """Whether a checkpoint answers a question after earlier turns (an MCM trained with
    `--turn2-context`), so its chat template must render them."""
    return bool(meta and meta.extra.get("turn2_context", False))


def _adapter_base(path: Path, meta: MLLMMeta | None) -> Path:
    base = meta.base_model if meta and meta.base_model else None
    if base is None:
        config = json.loads((path / "adapter_config.json").read_text())
        base = config.get("base_model_name_or_path")
    if not base:
        raise CheckpointError(f"{path}: a LoRA adapter that does not say which base model it adapts")
    base_path = Path(base)
    if not base_path.is_absolute():
        base_path = (path / base_path).resolve()
    if not base_path.is_dir():
        raise CheckpointError(f"{path}: its base model {base} is not a local directory (nothing is downloaded)")
    return base_path
