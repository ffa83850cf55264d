"""Does the MCM know when its fix is wrong? Turn 2's probability against its accuracy.

On the held-out records of an exported correction dataset (`phoenix corrections export`), run
the MCM as the closed loop does (scored, its checkpoint's threshold). For every flagged record,
keep turn 2's probability of its instruction (renormalised over the 37). Then, for a fix
threshold t, an MCM that lets the proposal stand when that probability is under t would keep
this share of its true-failure fixes at this accuracy, and this share of its false alarms:
the recall/accuracy trade the closed loop's `--mcm-fix-threshold` makes.

    .venv/bin/python benchmarks/mcm_fix_confidence.py --mcm MCM_DIR --data EXPORT_DIR
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phoenix.mllm.checkpoint import load_mllm  # noqa: E402
from phoenix.mllm.correction import correct  # noqa: E402
from phoenix.vocabulary import vocabulary_hash  # noqa: E402
from services.mcm.data import load_items  # noqa: E402

THRESHOLDS = (0.0, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def flagged_fixes(mllm, items) -> tuple[int, list[tuple[float, bool]], list[float]]:
    """(true failures, [(turn-2 probability, right) per flagged true failure], [turn-2
    probability per flagged non-failure]), the MCM deciding as the closed loop does."""
    fixes: list[tuple[float, bool]] = []
    alarms: list[float] = []
    for item in tqdm(items, desc="mcm fixes", unit="record", mininterval=10):
        result = correct(mllm, item.image, item.task_text, item.proposal, "scored", previous=item.previous)
        if not result.failure:
            continue
        p = float(result.turn2.score) if result.turn2 and result.turn2.score is not None else 0.0
        if item.failure:
            fixes.append((p, result.instruction == item.corrected))
        else:
            alarms.append(p)
    return sum(it.failure for it in items), fixes, alarms


def trade_table(failures: int, fixes: list[tuple[float, bool]], alarms: list[float],
                thresholds: tuple[float, ...] = THRESHOLDS) -> str:
    """Markdown: per fix threshold, the recall kept, the accuracy of the kept fixes, the false alarms kept."""
    lines = ["| fix threshold | r (kept fixes / true failures) | a (right among kept) | false alarms kept |",
             "|---|---|---|---|"]
    probs = np.array([p for p, _ in fixes], dtype=np.float64)
    right = np.array([r for _, r in fixes], dtype=bool)
    for t in thresholds:
        kept = probs >= t
        a = f"{right[kept].mean():.2f}" if kept.any() else "-"
        lines.append(f"| {t:g} | {kept.sum() / max(failures, 1):.2f} ({kept.sum()}) | {a} | "
                     f"{sum(p >= t for p in alarms)} / {len(alarms)} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mcm", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="heldout")
    parser.add_argument("--limit", type=int, default=None)
    args = parser.parse_args()

    mllm = load_mllm(args.mcm, expected_vocabulary_hash=vocabulary_hash())
    mllm.model.eval()
    items = load_items(args.data, args.split)[: args.limit]
    failures, fixes, alarms = flagged_fixes(mllm, items)
    print(f"{args.data} ({args.split}): {len(items)} records, {failures} true failures; the MCM flags "
          f"{len(fixes)} of them (r {len(fixes) / max(failures, 1):.2f}) and {len(alarms)} non-failures")
    print(trade_table(failures, fixes, alarms))


if __name__ == "__main__":
    main()
