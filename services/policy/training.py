"""The training workspace: data, model, AdamW, EMA, checkpoints, resume and the loss curve.

Repeatability: the batch order of epoch e is a permutation drawn from (seed, e), and the noise,
timesteps and augmentation of step s come from a generator seeded with (seed, s). Nothing
random carries state from one step to the next except the weights and the optimizer, both of
which are checkpointed, so a resumed run continues exactly as an uninterrupted one would.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from phoenix.threads import resolve_threads
from services.policy.checkpoint import (
    CheckpointMeta,
    load_training_state,
    optimizer_from_flat,
    optimizer_to_flat,
    read_meta,
    save_checkpoint,
)
from services.policy.configuration import PolicyConfig, TrainConfig
from services.policy.dataset import DemoData, load_demos
from services.policy.policy import MotionDiffusionPolicy, Normalizer

LOSS_PLOT = "loss.png"


@dataclass
class TrainResult:
    out: Path
    steps: int
    final_loss: float
    seconds: float  # this run only (not earlier runs of a resumed checkpoint)
    samples_per_s: float
    checkpoint_id: str
    history: list[tuple[int, float]] = field(default_factory=list)


class EMA:
    """Exponential moving average of the weights with diffusion_policy's warm-up schedule."""

    def __init__(self, model: torch.nn.Module, power: float, max_decay: float) -> None:
        self.power, self.max_decay = power, max_decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def decay(self, step: int) -> float:
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + step) ** -self.power))

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = self.decay(step)
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.shadow[k].mul_(d).add_(v.detach(), alpha=1.0 - d)
            else:
                self.shadow[k].copy_(v)


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up, then cosine decay to zero at `cfg.steps` (a pure function of the step)."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(n)


def batch_steps(seed: int, step: int, batch_size: int, n: int) -> np.ndarray:
    """Sample rows of training step `step`: consecutive slices of per-epoch permutations."""
    per_epoch = max(1, n // batch_size)  # drop the ragged last batch of each epoch
    epoch, k = divmod(step, per_epoch)
    if n < batch_size:  # tiny data: sample with replacement, still reproducible
        return np.random.default_rng([seed, step]).integers(0, n, batch_size)
    return epoch_order(seed, epoch, n)[k * batch_size : (k + 1) * batch_size]


def step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + step)


class TrainingWorkspace:
    def __init__(
        self,
        policy_config: PolicyConfig,
        train_config: TrainConfig,
        data: list[Path],
        out: Path,
        *,
        resume: bool = False,
        progress: bool = True,
    ) -> None:
        self.out = Path(out)
        self.data_paths = [str(p) for p in data]
        self.progress = progress
        self.start_step = 0
        self.history: list[tuple[int, float]] = []
        self.previous_seconds = 0.0
        resumed: CheckpointMeta | None = None
        if resume:
            resumed = read_meta(self.out)
            policy_config = resumed.policy  # the architecture is the checkpoint's, not the CLI's
            # The run's semantics are the checkpoint's; steps (to extend it) and threads are this run's.
            train_config = TrainConfig.from_dict(
                {**resumed.train.to_dict(), "steps": train_config.steps, "threads": train_config.threads}
            )
        self.cfg, self.tcfg = policy_config.validate(), train_config
        self.tcfg.threads = resolve_threads(self.tcfg.threads)
        torch.set_num_threads(self.tcfg.threads)
        self.demos: DemoData = load_demos(
            data, self.cfg.image_key, self.cfg.image_size, self.tcfg.max_demos_per_file
        )
        if resumed is not None:
            action_norm, proprio_norm = resumed.action_norm, resumed.proprio_norm
        else:
            actions = np.concatenate([self.demos.actions, self.demos.probe_actions.reshape(-1, 7)])
            action_norm, proprio_norm = Normalizer.fit(actions), Normalizer.fit(self.demos.proprio)
        torch.manual_seed(self.tcfg.seed)  # the initial weights
        self.policy = MotionDiffusionPolicy(self.cfg, action_norm, proprio_norm)
        self.optimizer = torch.optim.AdamW(
            self.policy.net.parameters(), lr=self.tcfg.lr, weight_decay=self.tcfg.weight_decay, betas=(0.95, 0.999)
        )
        self.ema = EMA(self.policy.net, self.tcfg.ema_power, self.tcfg.ema_max_decay)
        if resumed is not None:
            self._restore(resumed)

    # -- state ----------------------------------------------------------------------------------
    def _restore(self, meta: CheckpointMeta) -> None:
        from safetensors.torch import load_file

        tensors, state = load_training_state(self.out)
        self.policy.net.load_state_dict({k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")})
        optimizer_from_flat(self.optimizer, tensors, state["optimizer"])
        ema = load_file(str(self.out / "model.safetensors"))
        self.ema.shadow = {k: v.clone() for k, v in ema.items()}
        self.start_step = int(state["step"])
        self.history = [tuple(h) for h in state.get("history", [])]  # type: ignore[misc]
        self.previous_seconds = float(meta.train_seconds)

    def _meta(self, step: int, seconds: float) -> CheckpointMeta:
        return CheckpointMeta(
            policy=self.cfg,
            train=self.tcfg,
            action_norm=self.policy.action_norm,
            proprio_norm=self.policy.proprio_norm,
            step=step,
            data=self.data_paths,
            tasks=self.demos.tasks,
            train_seconds=self.previous_seconds + seconds,
            extra={
                "samples": len(self.demos),
                "probe_samples": len(self.demos.probe_step),
                "demos": {s.path: s.demos for s in self.demos.sources},
                "motion_histogram": self.demos.motion_histogram().tolist(),
                "motion_threshold": self.demos.sources[0].threshold,
            },
        )

    def save(self, step: int, seconds: float) -> str:
        tensors = {f"model.{k}": v for k, v in self.policy.net.state_dict().items()}
        optim_tensors, optim_json = optimizer_to_flat(self.optimizer)
        tensors.update(optim_tensors)
        state = {"step": step, "optimizer": optim_json, "history": self.history}
        meta = self._meta(step, seconds)
        checkpoint_id = save_checkpoint(self.out, meta, self.ema.shadow, tensors, state)
        if step % self.tcfg.checkpoint_every == 0 and step != self.tcfg.steps:
            # A periodic, inference-only copy (EMA weights + config) to compare steps later.
            save_checkpoint(self.out / "checkpoints" / f"step_{step:07d}", self._meta(step, seconds), self.ema.shadow)
        return checkpoint_id

    # -- loop -----------------------------------------------------------------------------------
    def run(self) -> TrainResult:
        cfg, tcfg, n = self.cfg, self.tcfg, len(self.demos)
        self.policy.train()
        bar = tqdm(
            total=tcfg.steps, initial=self.start_step, desc="train policy", unit="step",
            disable=not self.progress, dynamic_ncols=True,
        )
        start = time.perf_counter()
        running, window, smoothed, checkpoint_id = 0.0, 0, float("nan"), ""
        step = self.start_step
        try:
            while step < tcfg.steps:
                rows = batch_steps(tcfg.seed, step, tcfg.batch_size, n)
                batch = self.demos.batch(rows, cfg.history, cfg.chunk)
                for group in self.optimizer.param_groups:
                    group["lr"] = learning_rate(tcfg, step)
                loss = self.policy.loss(batch, step_generator(tcfg.seed, step))
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                step += 1
                self.ema.update(self.policy.net, step)
                value = loss.item()
                running, window = running + value, window + 1
                smoothed = value if math.isnan(smoothed) else 0.95 * smoothed + 0.05 * value
                if step % tcfg.log_every == 0 or step == tcfg.steps:
                    self.history.append((step, running / window))
                    running, window = 0.0, 0
                bar.update(1)
                bar.set_postfix(loss=f"{smoothed:.4f}", lr=f"{learning_rate(tcfg, step - 1):.1e}")
                if step % tcfg.checkpoint_every == 0 and step < tcfg.steps:
                    self.save(step, time.perf_counter() - start)
        except KeyboardInterrupt:
            # Keep what was learned; `--resume` continues from here.
            self.save(step, time.perf_counter() - start)
            bar.close()
            raise
        bar.close()
        seconds = time.perf_counter() - start
        checkpoint_id = self.save(step, seconds)
        plot_loss(self.history, self.out / LOSS_PLOT)
        done = step - self.start_step
        return TrainResult(
            out=self.out,
            steps=step,
            final_loss=self.history[-1][1] if self.history else float("nan"),
            seconds=seconds,
            samples_per_s=done * tcfg.batch_size / seconds if seconds > 0 and done else 0.0,
            checkpoint_id=checkpoint_id,
            history=self.history,
        )


def plot_loss(history: list[tuple[int, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if history:
        steps, losses = zip(*history)
        ax.plot(steps, losses, lw=1)
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("noise-prediction MSE")
    ax.set_title("policy training loss")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
