"""The loss curve of an MLLM run (`out/loss_curve.png`): training loss per step and its running
mean, held-out loss per epoch."""

from __future__ import annotations

from pathlib import Path

import numpy as np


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
