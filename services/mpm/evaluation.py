"""`phoenix eval mpm`: held-out accuracy of an MPM checkpoint.

Top-1 instruction accuracy, and separately the accuracy of the direction part (the set of
directions; the slight adjustment has none) and of the gripper part (over samples whose
target has a gripper state; predicting the slight adjustment there counts as wrong). Also the
majority-instruction baseline per task, per-task accuracy, and a confusion-matrix PNG.
"""

from __future__ import annotations

import json
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from phoenix.vocabulary import VOCABULARY_SIZE, decompose
from phoenix.timing import elapsed_ms
from services.mpm.data import load_split


@dataclass
class EvalReport:
    checkpoint: str
    split: str
    decoding: str
    samples: int
    top1: float
    direction_accuracy: float
    gripper_accuracy: float | None  # None when no target has a gripper state
    majority_baseline: float
    in_vocabulary_rate: float
    mean_ms: float
    per_task: dict[str, dict] = field(default_factory=dict)
    confusion: list[list[int]] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)


def part_accuracies(targets: list[int], predictions: list[int]) -> tuple[float, float]:
    """(direction-part accuracy, gripper-part accuracy) as defined in the module docstring."""
    direction_hits, gripper_hits, gripper_total = 0, 0, 0
    for t, p in zip(targets, predictions):
        (td, tg), (pd, pg) = decompose(t), decompose(p)
        direction_hits += set(td) == set(pd)
        if tg is not None:
            gripper_total += 1
            gripper_hits += tg == pg
    gripper = gripper_hits / gripper_total if gripper_total else float("nan")  # no gripper targets: undefined
    return direction_hits / max(len(targets), 1), gripper


def majority_baseline(tasks: list[str], targets: list[int], train_tasks: list[str], train_targets: list[int]) -> float:
    """Accuracy of always answering each task's most common training instruction."""
    by_task: dict[str, Counter] = defaultdict(Counter)
    for task, t in zip(train_tasks, train_targets):
        by_task[task][t] += 1
    overall = Counter(train_targets).most_common(1)[0][0] if train_targets else 0
    hits = [t == (by_task[task].most_common(1)[0][0] if by_task[task] else overall) for task, t in zip(tasks, targets)]
    return float(np.mean(hits)) if hits else 0.0


def plot_confusion(confusion: np.ndarray, path: Path, title: str) -> None:
    """The 37 x 37 instruction confusion (`phoenix.plots.plot_confusion` with vocabulary labels)."""
    from phoenix.plots import plot_confusion as plot

    plot(confusion, [_short(i) for i in range(VOCABULARY_SIZE)], path, title)


def _short(index: int) -> str:
    directions, gripper = decompose(index)
    if not directions:
        return f"{index}: slight adj."
    return f"{index}: {'+'.join(directions)} / {gripper}"


def evaluate_mpm(
    checkpoint: Path,
    data: Path,
    split: str = "heldout",
    decoding: str = "scored",
    out: Path | None = None,
    limit: int | None = None,
    threads: int = 1,
    progress: bool = True,
) -> EvalReport:
    from services.mpm.backends import LocalBackend

    backend = LocalBackend(checkpoint, decoding, threads)
    samples = load_split(data, split, limit)
    if not samples:
        raise ValueError(f"{data}: the {split} split is empty")
    train = load_split(data, "train")
    targets, predictions, tasks, in_vocab, times = [], [], [], [], []
    for s in tqdm(samples, desc=f"eval mpm ({decoding})", unit="sample", disable=not progress):
        start = time.perf_counter()
        result = backend.predict(s.image, _task_of(s), decoding)
        times.append(elapsed_ms(start))
        targets.append(s.target)
        predictions.append(result.index)
        tasks.append(s.conversation.extra.get("task", "?"))
        in_vocab.append(result.in_vocabulary)
    confusion = np.zeros((VOCABULARY_SIZE, VOCABULARY_SIZE), dtype=np.int64)
    for t, p in zip(targets, predictions):
        confusion[t, p] += 1
    direction_acc, gripper_acc = part_accuracies(targets, predictions)
    per_task = {}
    for task in sorted(set(tasks)):
        idx = [i for i, x in enumerate(tasks) if x == task]
        d, g = part_accuracies([targets[i] for i in idx], [predictions[i] for i in idx])
        per_task[task] = {"samples": len(idx), "top1": float(np.mean([targets[i] == predictions[i] for i in idx])),
                          "direction_accuracy": d, "gripper_accuracy": _defined(g)}
    report = EvalReport(
        checkpoint=str(checkpoint),
        split=split,
        decoding=decoding,
        samples=len(samples),
        top1=float(np.mean(np.array(targets) == np.array(predictions))),
        direction_accuracy=direction_acc,
        gripper_accuracy=_defined(gripper_acc),
        majority_baseline=majority_baseline(
            tasks, targets, [s.conversation.extra.get("task", "?") for s in train], [s.target for s in train]
        ),
        in_vocabulary_rate=float(np.mean(in_vocab)),
        mean_ms=float(np.mean(times)),
        per_task=per_task,
        confusion=confusion.tolist(),
    )
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / f"eval_{split}_{decoding}.json").write_text(json.dumps(report.to_json(), indent=1))
        plot_confusion(confusion, out / f"confusion_{split}_{decoding}.png",
                       f"MPM {split} · {decoding} · top-1 {report.top1:.1%} · {len(samples)} samples")
    return report


def _defined(value: float) -> float | None:
    return None if np.isnan(value) else float(value)


def _task_of(sample) -> str:
    from phoenix.mllm.motion import task_from_question

    return task_from_question(sample.conversation.human)
