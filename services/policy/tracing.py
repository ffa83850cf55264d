"""TorchScript copies of the policy's inference pieces: the fast path of `predict_chunk`.

On a CPU a chunk is hundreds of tiny ops. Traced and frozen, they run without Python between
them, which costs less alone and, more important in a server, holds the GIL only at the edges
of a pass: the HTTP handling and a second batch run beside it on the other core.

Each piece is traced at batch 1 and checked against eager at batches 1 and 3 (the graphs have
no batch-dependent shapes, so one trace serves every batch). A piece that fails to trace or to
match stays eager: this is an optimisation only.

- the U-Net with its FiLM parameters as one flat tuple (what `torch.jit.trace` can take), its
  "same" convolutions trimmed to the taps that reach the input: the chunk is 4 steps long and
  2 and 1 deep in the U-Net, so a 5-tap kernel there mostly multiplies zero padding;
- the frame encoder (backbone, keypoints, projection) and the observation head (proprio and
  the temporal transformer over the frames' features);
- the whole deterministic sampler: FiLM schedule, every DDIM step (diffusers' own `step`,
  traced with its step list baked in; eta 0 draws no noise) and the unnormalisation. DDPM draws
  noise at every step from the requests' generators, so it keeps the eager loop around the
  traced U-Net.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

_Inputs = Callable[[int], tuple[torch.Tensor, ...]]


def trace_checked(module: nn.Module, inputs: _Inputs) -> torch.jit.ScriptModule | None:
    """`module` traced at batch 1 and frozen, or None when tracing fails or the trace does not
    reproduce eager at batches 1 and 3."""
    module = module.eval()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the tracer warns about shape-dependent slicing: fixed chunk
            traced = torch.jit.freeze(torch.jit.trace(module, inputs(1), check_trace=False))
            for b in (1, 3):
                example = inputs(b)
                torch.testing.assert_close(traced(*example), module(*example), rtol=1e-4, atol=1e-5)
    except Exception:  # noqa: BLE001  (eager inference is always correct)
        return None
    return traced


class TapTrimmedConv1d(nn.Module):
    """A stride-1 zero-padded "same" Conv1d on inputs shorter than its reach: the taps that
    only ever see padding are dropped (exact up to float rounding). The input length is fixed
    per trace, so the trimmed kernel is a constant of the frozen graph."""

    def __init__(self, conv: nn.Conv1d) -> None:
        super().__init__()
        self.conv = conv

    @staticmethod
    def applies(conv: nn.Module) -> bool:
        return (isinstance(conv, nn.Conv1d) and conv.stride == (1,) and conv.dilation == (1,) and conv.groups == 1
                and conv.padding_mode == "zeros" and conv.padding == (conv.kernel_size[0] // 2,) and conv.kernel_size[0] % 2 == 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        reach, length = self.conv.kernel_size[0] // 2, x.shape[-1]
        if length > reach:
            return self.conv(x)
        if length == 1:  # only the centre tap: a matrix product, about 5x faster than oneDNN's tiny conv
            return F.linear(x[..., 0], self.conv.weight[:, :, reach], self.conv.bias).unsqueeze(-1)
        weight = self.conv.weight[:, :, reach - (length - 1):reach + length]
        return F.conv1d(x, weight, self.conv.bias, padding=length - 1)


def tap_trimmed(module: nn.Module) -> nn.Module:
    """A copy of `module` with every "same" Conv1d wrapped in `TapTrimmedConv1d` (the original,
    which training and the eager path use, is left as it is)."""
    module = copy.deepcopy(module)
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if TapTrimmedConv1d.applies(child):
                setattr(parent, name, TapTrimmedConv1d(child))
    return module


class FlatFilmUnet(nn.Module):
    def __init__(self, unet: nn.Module) -> None:
        super().__init__()
        self.unet = unet

    def forward(self, x: torch.Tensor, flat: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return self.unet(x, films=[(flat[i], flat[i + 1]) for i in range(0, len(flat), 2)])


class EncoderMethod(nn.Module):
    """One method of the observation encoder as a module's forward (what `torch.jit.trace`
    traces): `frame_features` or `from_frame_features`."""

    def __init__(self, encoder: nn.Module, method: str) -> None:
        super().__init__()
        self.encoder, self.method = encoder, method

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return getattr(self.encoder, self.method)(*inputs)


class DeterministicSampler(nn.Module):
    """(noise, observation feature, motion feature) -> unnormalised actions, every step inside."""

    def __init__(self, policy, scheduler, unet: nn.Module) -> None:
        super().__init__()
        self.net, self.unet, self.action, self.scheduler = policy.net, unet, policy._action, scheduler

    def forward(self, x: torch.Tensor, obs: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        films = self.net.film_schedule(self.scheduler.timesteps, obs, motion)
        for t, film in zip(self.scheduler.timesteps, films):
            x = self.scheduler.step(self.unet(x, films=film), t, x).prev_sample
        return self.action.unnormalize(x.clamp(-1.0, 1.0))


class TracedInference:
    """The traced pieces of one policy; samplers traced on first use per (sampler, steps)."""

    DETERMINISTIC = ("ddim",)

    def __init__(self, policy) -> None:
        self.policy = policy
        cfg = policy.config
        self._cfg = cfg

        def unet_inputs(b: int):
            obs, motion = self._features(b)
            film = policy.net.film_schedule(torch.tensor([1]), obs, motion)[0]
            return self._noise(b), tuple(v for pair in film for v in pair)

        self._trimmed = tap_trimmed(policy.net.unet).eval()
        self.unet = trace_checked(FlatFilmUnet(self._trimmed), unet_inputs)
        self.frames = trace_checked(EncoderMethod(policy.net.encoder, "frame_features"),
                                    lambda b: (torch.rand(b, 3, cfg.image_size, cfg.image_size, generator=_seeded(b)),))
        self.head = trace_checked(EncoderMethod(policy.net.encoder, "from_frame_features"),
                                  lambda b: (torch.randn(b, cfg.history, cfg.image_feature_dim, generator=_seeded(b)),
                                             torch.randn(b, cfg.history, cfg.proprio_dim, generator=_seeded(b + 1))))
        self._samplers: dict[tuple[str, int], torch.jit.ScriptModule | None] = {}

    def _noise(self, b: int) -> torch.Tensor:
        return torch.randn(b, self._cfg.chunk, self._cfg.action_dim, generator=_seeded(b))

    def _features(self, b: int) -> tuple[torch.Tensor, torch.Tensor]:
        obs = torch.randn(b, self._cfg.obs_feature_dim, generator=_seeded(b + 2))
        return obs, self.policy.net.codebook(torch.arange(b) % self._cfg.vocab_size)

    def sampler(self, name: str, steps: int) -> torch.jit.ScriptModule | None:
        """The traced whole sampler for a deterministic `name`, else None (run the eager loop)."""
        if name not in self.DETERMINISTIC:
            return None
        key = (name, steps)
        if key not in self._samplers:
            module = DeterministicSampler(self.policy, self.policy._sampler(name, steps), self._trimmed)
            self._samplers[key] = trace_checked(module, lambda b: (self._noise(b), *self._features(b)))
        return self._samplers[key]

    def info(self) -> dict:
        return {"unet": self.unet is not None, "frame_encoder": self.frames is not None,
                "observation_head": self.head is not None,
                "samplers": sorted(f"{name}/{steps}" for (name, steps), m in self._samplers.items() if m is not None)}


def _seeded(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)
