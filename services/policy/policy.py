"""The policy around the network: normalisation, the noise schedules and `predict_chunk`.

Actions and proprio are scaled to [-1, 1] with per-dimension min/max from the training data
(saved beside the weights). Training uses diffusers' DDPM forward process; sampling runs DDPM
or DDIM from diffusers with a configurable number of steps (5 by default, as the released code).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from services.policy.configuration import PolicyConfig, SAMPLERS
from services.policy.modeling import MotionDiffusionNet

_MIN_RANGE = 1e-4  # a dimension that never varies (e.g. an unused rotation) is only centred


@dataclass
class Normalizer:
    """Per-dimension affine map of [min, max] onto [-1, 1]."""

    low: np.ndarray
    high: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray) -> "Normalizer":
        data = np.asarray(data, dtype=np.float64).reshape(-1, data.shape[-1])
        return cls(data.min(axis=0), data.max(axis=0))

    def _scale_offset(self) -> tuple[np.ndarray, np.ndarray]:
        span = self.high - self.low
        scale = np.where(span > _MIN_RANGE, 2.0 / np.maximum(span, _MIN_RANGE), 1.0)
        offset = -1.0 - self.low * scale
        offset = np.where(span > _MIN_RANGE, offset, -(self.high + self.low) / 2.0)
        return scale, offset

    def torch_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        scale, offset = self._scale_offset()
        return torch.as_tensor(scale, dtype=torch.float32), torch.as_tensor(offset, dtype=torch.float32)

    def to_dict(self) -> dict:
        return {"low": self.low.tolist(), "high": self.high.tolist()}

    @classmethod
    def from_dict(cls, raw: dict, dim: int, name: str) -> "Normalizer":
        low, high = np.asarray(raw["low"], dtype=np.float64), np.asarray(raw["high"], dtype=np.float64)
        if low.shape != (dim,) or high.shape != (dim,) or not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(f"normalization.{name}: expected {dim} finite low/high values")
        return cls(low, high)


class _Affine(nn.Module):
    """A normaliser as buffers, so it moves with the model and runs inside torch."""

    def __init__(self, norm: Normalizer) -> None:
        super().__init__()
        scale, offset = norm.torch_params()
        self.register_buffer("scale", scale, persistent=False)
        self.register_buffer("offset", offset, persistent=False)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.offset) / self.scale


def make_scheduler(config: PolicyConfig, sampler: str):
    from diffusers import DDIMScheduler, DDPMScheduler

    kwargs = dict(
        num_train_timesteps=config.train_timesteps,
        beta_schedule=config.beta_schedule,
        clip_sample=config.clip_sample,
        prediction_type="epsilon",
    )
    if sampler == "ddpm":
        return DDPMScheduler(variance_type="fixed_small", **kwargs)
    if sampler == "ddim":
        return DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **kwargs)
    raise ValueError(f"sampler: must be one of {SAMPLERS}, got {sampler!r}")


class MotionDiffusionPolicy(nn.Module):
    def __init__(self, config: PolicyConfig, action_norm: Normalizer, proprio_norm: Normalizer) -> None:
        super().__init__()
        self.config = config.validate()
        self.net = MotionDiffusionNet(config)
        self.action_norm, self.proprio_norm = action_norm, proprio_norm
        self._action = _Affine(action_norm)
        self._proprio = _Affine(proprio_norm)
        self.train_scheduler = make_scheduler(config, "ddpm")

    # -- inputs ---------------------------------------------------------------------------------
    def prepare(self, images: torch.Tensor, proprio: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 (B, H, S, S, 3) images and raw (B, H, 9) proprio -> network inputs."""
        x = images.permute(0, 1, 4, 2, 3).float() / 255.0
        return x, self._proprio.normalize(proprio.float())

    # -- training -------------------------------------------------------------------------------
    def loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """The paper's Eq. 1: MSE between the added noise and the predicted noise."""
        images, proprio = self.prepare(batch["images"], batch["proprio"])
        if self.training and self.config.random_shift > 0:
            images = random_shift(images, self.config.random_shift, generator)
        actions = self._action.normalize(batch["actions"].float())
        noise = torch.randn(actions.shape, generator=generator)
        t = torch.randint(0, self.config.train_timesteps, (actions.shape[0],), generator=generator)
        noisy = self.train_scheduler.add_noise(actions, noise, t)
        pred = self.net(noisy, t, images, proprio, batch["motion"].long())
        return F.mse_loss(pred, noise)

    # -- inference ------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_chunk(
        self,
        images: torch.Tensor,
        proprio: torch.Tensor,
        motion: torch.Tensor,
        *,
        sampler: str | None = None,
        steps: int | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        frame_features: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, H, S, S, 3) uint8, (B, H, 9), (B,) indices -> (B, chunk, 7) actions, unnormalised.
        A list of B generators gives every sample its own noise, so a request's chunk does not
        depend on which other requests it was batched with. `frame_features` (B, H, F), from
        `encode_frames`, stands in for `images` (pass None): frames already seen are not encoded again."""
        from diffusers.utils.torch_utils import randn_tensor

        sampler = sampler or self.config.sampler
        steps = steps or self.config.inference_steps
        if not 1 <= steps <= self.config.train_timesteps:
            raise ValueError(f"steps: must be in 1..{self.config.train_timesteps}, got {steps}")
        scheduler = self._sampler(sampler, steps)
        fast = None if self.training else self.__dict__.get("_fast")
        if frame_features is None and fast is not None:
            b, h = images.shape[:2]
            frame_features = self.encode_frames(images.reshape(b * h, *images.shape[2:])).reshape(b, h, -1)
        if frame_features is None:
            x_img, x_prop = self.prepare(images, proprio)
            obs = self.net.encoder(x_img, x_prop)
        else:
            head = fast.head if fast is not None and fast.head is not None else self.net.encoder.from_frame_features
            obs = head(frame_features, self._proprio.normalize(proprio.float()))
        motion_feat = self.net.codebook(motion.long())
        x = randn_tensor((obs.shape[0], self.config.chunk, self.config.action_dim), generator=generator)
        whole = fast.sampler(sampler, steps) if fast is not None else None
        if whole is not None:
            return whole(x, obs, motion_feat)
        films = self.net.film_schedule(scheduler.timesteps, obs, motion_feat)
        unet = fast.unet if fast is not None else None
        for t, film in zip(scheduler.timesteps, films):
            eps = unet(x, tuple(v for pair in film for v in pair)) if unet is not None else self.net.unet(x, films=film)
            x = scheduler.step(eps, t, x, generator=generator).prev_sample
        return self._action.unnormalize(x.clamp(-1.0, 1.0))

    @torch.no_grad()
    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (N, S, S, 3) frames -> (N, image_feature_dim) features for `predict_chunk`."""
        fast = None if self.training else self.__dict__.get("_fast")
        encode = fast.frames if fast is not None and fast.frames is not None else self.net.encoder.frame_features
        return encode(frames.permute(0, 3, 1, 2).float() / 255.0)

    @torch.no_grad()
    def enable_fast_inference(self) -> bool:
        """Trace and freeze the inference pieces (services/policy/tracing.py): about 30% less CPU
        per chunk alone and, in a server, a pass that holds the GIL only at its edges. Weights are
        frozen in, so call it only after loading; False when nothing traced (eager stays)."""
        from services.policy.tracing import TracedInference

        self.eval()
        fast = TracedInference(self)
        if fast.sampler(self.config.sampler, self.config.inference_steps) is None and fast.unet is None:
            return False
        self.__dict__["_fast"] = fast
        return True

    def fast_inference_info(self) -> dict | None:
        fast = self.__dict__.get("_fast")
        return fast.info() if fast is not None else None

    def _sampler(self, sampler: str, steps: int):
        # Schedulers hold the step list; one per (sampler, steps), built once and reused.
        cache = self.__dict__.setdefault("_samplers", {})
        key = (sampler, steps)
        if key not in cache:
            scheduler = make_scheduler(self.config, sampler)
            scheduler.set_timesteps(steps)
            cache[key] = scheduler
        return cache[key]


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None) -> torch.Tensor:
    """Shift each frame stack by up to `pad` pixels (replicate padding, then a random crop).

    The same shift for all H frames of a sample, so motion between frames is not faked.
    """
    b, h, c, s, _ = images.shape
    padded = F.pad(images.reshape(b, h * c, s, s), (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator)
    out = torch.empty_like(images.reshape(b, h * c, s, s))
    for i in range(b):
        dy, dx = int(offsets[i, 0]), int(offsets[i, 1])
        out[i] = padded[i, :, dy : dy + s, dx : dx + s]
    return out.reshape(b, h, c, s, s)
