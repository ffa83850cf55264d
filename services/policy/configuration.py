"""Configuration of the motion-conditioned diffusion policy, with the `paper` and `cpu` presets.

One dataclass describes the whole model and its sampler, so a checkpoint's JSON is enough to
rebuild it (no pickle, no downloaded weights). Training settings sit beside it in `TrainConfig`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

ConditionMode = Literal["separate", "concat"]
Sampler = Literal["ddpm", "ddim"]
Encoder = Literal["resnet18", "conv"]

CONDITION_MODES: tuple[str, ...] = ("separate", "concat")
SAMPLERS: tuple[str, ...] = ("ddpm", "ddim")


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the field."""


@dataclass
class PolicyConfig:
    preset: str = "cpu"
    # -- inputs and outputs
    image_key: str = "agentview_image"  # robomimic obs key of the camera the policy sees
    image_size: int = 84
    proprio_dim: int = 9  # eef pos 3, eef quat 4 (xyzw), gripper qpos 2
    action_dim: int = 7
    history: int = 2  # H observation frames, oldest first, the newest is "now"
    chunk: int = 4  # actions per instruction tick (20 Hz actions, 5 Hz instructions)
    vocab_size: int = 37
    # -- observation encoder
    encoder: Encoder = "conv"
    conv_channels: tuple[int, ...] = (16, 32, 64)  # the `conv` encoder's 3x3 layers
    # 84 -> 42 -> 21 -> 11: robomimic's ResNet18 ends at 3x3 on 84x84 images and spatial softmax
    # still localises well; the stride-2 third layer halves the encoder's cost on 2 cores.
    conv_strides: tuple[int, ...] = (2, 2, 2)
    keypoints: int = 32  # spatial-softmax keypoints (2 coordinates each)
    image_feature_dim: int = 64
    proprio_feature_dim: int = 32
    obs_feature_dim: int = 128
    temporal_layers: int = 1
    temporal_heads: int = 4
    random_shift: int = 4  # train-time image augmentation: random shift of up to this many pixels
    # -- motion codebook
    motion_dim: int = 128
    # -- conditional 1-D U-Net
    down_dims: tuple[int, ...] = (32, 64, 128)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 64
    obs_blocks: int = 2  # FiLM blocks after the decoder conditioned on the observation
    condition_mode: ConditionMode = "separate"  # "concat": both into one global condition (ablation)
    # -- diffusion
    train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    sampler: Sampler = "ddim"
    inference_steps: int = 5

    def validate(self) -> "PolicyConfig":
        def need(ok: bool, name: str, why: str) -> None:
            if not ok:
                raise ConfigError(f"{name}: {why} (got {getattr(self, name)!r})")

        need(self.history >= 1, "history", "must be >= 1")
        need(self.chunk >= 1, "chunk", "must be >= 1")
        need(self.image_size >= 16, "image_size", "must be >= 16")
        need(self.encoder in ("resnet18", "conv"), "encoder", "must be 'resnet18' or 'conv'")
        need(self.condition_mode in CONDITION_MODES, "condition_mode", f"must be one of {CONDITION_MODES}")
        need(self.sampler in SAMPLERS, "sampler", f"must be one of {SAMPLERS}")
        need(1 <= self.inference_steps <= self.train_timesteps, "inference_steps", f"must be in 1..{self.train_timesteps}")
        need(len(self.down_dims) >= 1, "down_dims", "needs at least one level")
        need(all(d % self.n_groups == 0 for d in self.down_dims), "down_dims", f"each must be divisible by n_groups={self.n_groups}")
        need(self.obs_feature_dim % self.temporal_heads == 0, "obs_feature_dim", "must be divisible by temporal_heads")
        need(self.kernel_size % 2 == 1, "kernel_size", "must be odd")
        need(len(self.conv_strides) == len(self.conv_channels), "conv_strides", "needs one stride per conv_channels entry")
        need(0 <= self.random_shift < self.image_size // 4, "random_shift", "must be in 0..image_size/4")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> "PolicyConfig":
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(raw) - set(known))
        if unknown:
            raise ConfigError(f"unknown policy config field(s): {', '.join(unknown)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
        return cls(**values).validate()


@dataclass
class TrainConfig:
    """How to train; saved in the checkpoint too so a resumed run keeps going the same way."""

    steps: int = 6000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 200
    ema_power: float = 0.75  # diffusion_policy's EMA warm-up: decay = 1 - (1 + step) ** -power
    ema_max_decay: float = 0.999
    seed: int = 0
    checkpoint_every: int = 1000
    log_every: int = 10
    threads: int = 0  # 0: auto (the cores idle at the start; `phoenix.threads.resolve_threads`)
    max_demos_per_file: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in raw.items() if k in known})


def _paper() -> tuple[PolicyConfig, TrainConfig]:
    """The released configuration: ResNet18 (GroupNorm) + spatial softmax -> 512, 5 frames."""
    model = PolicyConfig(
        preset="paper",
        history=5,
        encoder="resnet18",
        keypoints=32,
        image_feature_dim=512,
        proprio_feature_dim=64,
        obs_feature_dim=512,
        temporal_layers=2,
        temporal_heads=8,
        motion_dim=512,
        down_dims=(64, 128, 256),
        step_embed_dim=128,
        sampler="ddpm",
        random_shift=4,
    )
    train = TrainConfig(steps=200_000, batch_size=256, lr=1e-4, ema_max_decay=0.9999, checkpoint_every=10_000)
    return model, train


def _cpu() -> tuple[PolicyConfig, TrainConfig]:
    """Small enough to train on 2 CPU cores in minutes and to run a chunk in a few ms.

    A higher learning rate than the paper's 1e-4: a small net and a short budget of steps.
    """
    return PolicyConfig(preset="cpu"), TrainConfig(lr=1e-3, warmup_steps=200)


PRESETS = {"paper": _paper, "cpu": _cpu}


def preset(name: str) -> tuple[PolicyConfig, TrainConfig]:
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown preset {name!r}; known: {', '.join(PRESETS)}")
    model, train = PRESETS[name]()
    return model.validate(), train


__all__ = ["ConfigError", "PolicyConfig", "TrainConfig", "preset", "PRESETS"]
