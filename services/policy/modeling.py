"""The networks: observation encoder, motion codebook and the conditional 1-D U-Net.

Conditioning follows the paper's argument: the motion embedding (with the diffusion step)
drives FiLM in every U-Net block, while the observation feature enters separately, in FiLM
blocks after the decoder, so the network cannot ignore the instruction in favour of the image.
`condition_mode="concat"` gives the ablation: one global condition (step + observation +
motion) in every block, with the same blocks and parameter layout otherwise.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from services.policy.configuration import PolicyConfig


# -- image backbones -----------------------------------------------------------------------------
def _norm(channels: int) -> nn.GroupNorm:
    # GroupNorm instead of BatchNorm: batch statistics interact badly with EMA weights and tiny
    # inference batches (diffusion_policy makes the same swap).
    return nn.GroupNorm(max(1, min(32, channels // 16)), channels)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _norm(c_out)
        self.skip = (
            nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _norm(c_out))
            if stride != 1 or c_in != c_out
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.skip(x))


class ResNet18(nn.Module):
    """ResNet18 without its pooling head (a feature map for the spatial softmax), GroupNorm."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), _norm(64), nn.ReLU(), nn.MaxPool2d(3, 2, 1))
        layers, c_in = [], 64
        for c_out, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            layers += [BasicBlock(c_in, c_out, stride), BasicBlock(c_out, c_out, 1)]
            c_in = c_out
        self.layers = nn.Sequential(*layers)
        self.out_channels = 512

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(self.stem(x))


class SmallConv(nn.Module):
    """A few 3x3 convolutions with GroupNorm: cheap enough to train on 2 CPU cores."""

    def __init__(self, channels: tuple[int, ...], strides: tuple[int, ...]) -> None:
        super().__init__()
        layers, c_in = [], 3
        for c_out, stride in zip(channels, strides):
            layers += [nn.Conv2d(c_in, c_out, 3, stride, 1), _norm(c_out), nn.ReLU()]
            c_in = c_out
        self.net = nn.Sequential(*layers)
        self.out_channels = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class SpatialSoftmax(nn.Module):
    """Feature map -> K expected (x, y) keypoint coordinates in [-1, 1] (robomimic's design)."""

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(channels, keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        logits = self.proj(x).flatten(2)  # (B, K, h*w)
        attn = logits.softmax(-1)
        ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        ex = (attn * grid_x.reshape(1, 1, -1)).sum(-1)
        ey = (attn * grid_y.reshape(1, 1, -1)).sum(-1)
        return torch.cat([ex, ey], dim=-1).reshape(b, -1)


# -- observation encoder ------------------------------------------------------------------------
class ObservationEncoder(nn.Module):
    """(B, H, 3, S, S) images in [0, 1] and (B, H, 9) normalised proprio -> (B, obs_feature_dim).

    Each frame: backbone -> spatial softmax -> linear, concatenated with a proprio MLP. A small
    transformer attends over the H frames (learned positions); the newest frame's token is the
    observation feature.
    """

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.backbone = ResNet18() if config.encoder == "resnet18" else SmallConv(config.conv_channels, config.conv_strides)
        self.keypoints = SpatialSoftmax(self.backbone.out_channels, config.keypoints)
        self.image_proj = nn.Sequential(nn.Linear(2 * config.keypoints, config.image_feature_dim), nn.Mish())
        self.proprio = nn.Sequential(
            nn.Linear(config.proprio_dim, config.proprio_feature_dim), nn.Mish(),
            nn.Linear(config.proprio_feature_dim, config.proprio_feature_dim),
        )
        d = config.obs_feature_dim
        self.frame_proj = nn.Linear(config.image_feature_dim + config.proprio_feature_dim, d)
        self.positions = nn.Parameter(torch.zeros(1, config.history, d))
        layer = nn.TransformerEncoderLayer(
            d, config.temporal_heads, dim_feedforward=2 * d, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.temporal = nn.TransformerEncoder(layer, config.temporal_layers, enable_nested_tensor=False)
        self.out_norm = nn.LayerNorm(d)
        # ImageNet-like statistics would be a guess for our renders; a fixed 0.5 centring suffices.
        self.register_buffer("pixel_mean", torch.full((1, 3, 1, 1), 0.5), persistent=False)

    def forward(self, images: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        b, h = images.shape[:2]
        image_feat = self.frame_features(images.reshape(b * h, *images.shape[2:])).reshape(b, h, -1)
        return self.from_frame_features(image_feat, proprio)

    def frame_features(self, frames: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) frames in [0, 1] -> (N, image_feature_dim). Each frame on its own (no
        batch statistics), so inference can compute a frame once and reuse it while it stays in
        the history."""
        return self.image_proj(self.keypoints(self.backbone(frames - self.pixel_mean)))

    def from_frame_features(self, image_feat: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """(B, H, image_feature_dim) frame features and (B, H, 9) proprio -> (B, obs_feature_dim)."""
        tokens = self.frame_proj(torch.cat([image_feat, self.proprio(proprio)], dim=-1)) + self.positions[:, :image_feat.shape[1]]
        return self.out_norm(self.temporal(tokens)[:, -1])


# -- conditional U-Net --------------------------------------------------------------------------
class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / max(half - 1, 1))
        args = t.float()[:, None] * freqs[None]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the condition gives a per-channel scale and bias between them (FiLM)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def film_params(self, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(1 + scale, bias), each (N, C, 1): separate so sampling can compute them ahead."""
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        return 1 + scale, bias

    def forward(self, x: torch.Tensor, film: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        scale, bias = film
        y = torch.addcmul(bias, self.block1(x), scale)
        return self.block2(y) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Noisy action chunk (B, T, A) + step + conditions -> predicted noise (B, T, A).

    `block_cond_dim` conditions every encoder/decoder block; `post_cond_dim` the FiLM blocks
    after the decoder. The policy decides what goes into each (see module docstring).
    """

    def __init__(self, config: PolicyConfig, block_cond_dim: int, post_cond_dim: int) -> None:
        super().__init__()
        dims = [config.action_dim, *config.down_dims]
        k, g = config.kernel_size, config.n_groups
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(dims) - 2
            self.down.append(nn.ModuleList([
                FiLMResidualBlock(c_in, c_out, block_cond_dim, k, g),
                FiLMResidualBlock(c_out, c_out, block_cond_dim, k, g),
                nn.Conv1d(c_out, c_out, 3, 2, 1) if not last else nn.Identity(),
            ]))
        mid = dims[-1]
        self.mid = nn.ModuleList([FiLMResidualBlock(mid, mid, block_cond_dim, k, g) for _ in range(2)])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(list(zip(dims[1:-1], dims[2:]))):
            self.up.append(nn.ModuleList([
                FiLMResidualBlock(2 * c_out, c_in, block_cond_dim, k, g),
                FiLMResidualBlock(c_in, c_in, block_cond_dim, k, g),
                nn.ConvTranspose1d(c_in, c_in, 4, 2, 1),
            ]))
        start = dims[1]
        self.post = nn.ModuleList([FiLMResidualBlock(start, start, post_cond_dim, k, g) for _ in range(config.obs_blocks)])
        self.final = nn.Sequential(Conv1dBlock(start, start, k, g), nn.Conv1d(start, config.action_dim, 1))
        # Every FiLM block in the order forward() uses them, flagged True for the post blocks.
        # (A plain list: the modules stay registered once, under down/mid/up/post.)
        order = [b for level in self.down for b in level[:2]] + list(self.mid) + [b for level in self.up for b in level[:2]]
        self._order = [(b, False) for b in order] + [(b, True) for b in self.post]

    def film_params(self, block_cond: torch.Tensor, post_cond: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [block.film_params(post_cond if post else block_cond) for block, post in self._order]

    def forward(
        self,
        x: torch.Tensor,
        block_cond: torch.Tensor | None = None,
        post_cond: torch.Tensor | None = None,
        films: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> torch.Tensor:
        """Either the conditions or their precomputed FiLM parameters (`film_params`)."""
        film = iter(films if films is not None else self.film_params(block_cond, post_cond))
        x = x.transpose(1, 2)  # (B, A, T): channels are the action dimensions
        length = x.shape[-1]
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, next(film)), next(film))
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, next(film))
        # As in diffusion_policy, the shallowest skip is not used: the decoder has one level less.
        for res1, res2, upsample in self.up:
            skip = skips.pop()
            x = torch.cat([x[..., : skip.shape[-1]], skip], dim=1)  # odd lengths overshoot by one
            x = upsample(res2(res1(x, next(film)), next(film)))
        x = x[..., :length]
        for block in self.post:
            x = block(x, next(film))
        return self.final(x).transpose(1, 2)


class MotionDiffusionNet(nn.Module):
    """Everything with weights: encoder, codebook, step embedding and U-Net."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ObservationEncoder(config)
        self.codebook = nn.Embedding(config.vocab_size, config.motion_dim)
        d = config.step_embed_dim
        self.step_embed = nn.Sequential(SinusoidalEmbedding(d), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        if config.condition_mode == "separate":
            block_dim = d + config.motion_dim
            post_dim = d + config.obs_feature_dim
        else:
            block_dim = post_dim = d + config.obs_feature_dim + config.motion_dim
        self.unet = ConditionalUnet1D(config, block_dim, post_dim)

    def encode(self, images: torch.Tensor, proprio: torch.Tensor, motion: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The step-independent conditions, computed once per chunk and reused at every step."""
        return self.encoder(images, proprio), self.codebook(motion)

    def conditions(self, step: torch.Tensor, obs: torch.Tensor, motion: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(block condition, post-decoder condition) from step embedding, observation, motion."""
        if self.config.condition_mode == "separate":
            return torch.cat([step, motion], dim=-1), torch.cat([step, obs], dim=-1)
        both = torch.cat([step, obs, motion], dim=-1)
        return both, both

    def denoise(self, noisy: torch.Tensor, timesteps: torch.Tensor, obs: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        step = self.step_embed(timesteps.expand(noisy.shape[0]) if timesteps.ndim == 0 else timesteps)
        return self.unet(noisy, *self.conditions(step, obs, motion))

    def film_schedule(self, timesteps: torch.Tensor, obs: torch.Tensor, motion: torch.Tensor) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
        """FiLM parameters of every block for every sampling step, in one batched pass.

        The conditions of a chunk are known before sampling starts (observation, instruction
        and the step list), so the step embeddings and FiLM projections are computed once for
        all S steps instead of S times: on a CPU the U-Net's cost is mostly per-op overhead.
        """
        steps, b = len(timesteps), obs.shape[0]
        step = self.step_embed(timesteps.reshape(-1)).repeat_interleave(b, dim=0)  # (S*B, d), step-major
        block_cond, post_cond = self.conditions(step, obs.repeat(steps, 1), motion.repeat(steps, 1))
        per_block = [(scale.chunk(steps), bias.chunk(steps)) for scale, bias in self.unet.film_params(block_cond, post_cond)]
        return [[(scale[s], bias[s]) for scale, bias in per_block] for s in range(steps)]

    def forward(self, noisy, timesteps, images, proprio, motion):  # type: ignore[override]
        obs, motion_feat = self.encode(images, proprio, motion)
        return self.denoise(noisy, timesteps, obs, motion_feat)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
