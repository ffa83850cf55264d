"""Plots the evaluations share (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_confusion(confusion: np.ndarray, labels: list[str], path: Path, title: str,
                   xlabel: str = "predicted", ylabel: str = "target (held-out count)") -> Path:
    """Row-normalised confusion matrix with the counts written in the cells."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    confusion = np.asarray(confusion)
    rows = confusion.sum(axis=1, keepdims=True)
    normalised = np.divide(confusion, rows, out=np.zeros_like(confusion, dtype=float), where=rows > 0)
    n = len(labels)
    side = max(5.0, 0.3 * n + 2)
    fig, ax = plt.subplots(figsize=(side + 1, side))
    im = ax.imshow(normalised, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(n), labels, rotation=90, fontsize=7)
    ax.set_yticks(range(n), [f"{label} ({int(k)})" for label, k in zip(labels, rows[:, 0])], fontsize=7)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    for i, j in zip(*np.nonzero(confusion)):
        ax.text(j, i, str(confusion[i, j]), ha="center", va="center", fontsize=5,
                color="white" if normalised[i, j] > 0.5 else "black")
    fig.colorbar(im, ax=ax, fraction=0.03, label="fraction of the target row")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_threshold_curve(points: list[dict], used: float, path: Path, title: str) -> Path:
    """Precision, recall and F1 (`points`: dicts with threshold and the three, None where
    undefined) against a decision threshold, with the threshold in use drawn as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    x = [p["threshold"] for p in points]
    for key in ("precision", "recall", "f1"):
        y = [np.nan if p[key] is None else p[key] for p in points]
        ax.plot(x, y, marker="o", markersize=3, label=key)
    ax.axvline(used, color="grey", linestyle="--", label=f"threshold used ({used:g})")
    ax.set_xlabel("threshold")
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
