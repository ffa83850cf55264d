"""Successful episodes' length and what the corrections put in place, from a table's per-tick CSVs.

    .venv/bin/python benchmarks/correction_lengths.py runs/table50_s15 [--base MPM_alone]

For each row directory of `benchmarks/correction_ceiling.py --out DIR` (each holds one
`*_trials.csv` and one `*_ticks.csv` of `phoenix eval policy`): on the seeds the row and the
base row both won, the median steps of each and the corrections an episode; then, over the
row's corrected ticks (decided != proposal), how often the decided instruction has the oracle's
gripper state and the oracle's directions, and how often the proposal had the oracle's directions.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phoenix.vocabulary import decompose  # noqa: E402


def _one(directory: Path, pattern: str) -> Path:
    found = sorted(directory.glob(pattern))
    if len(found) != 1:
        raise SystemExit(f"{directory}: expected one {pattern}, found {len(found)}")
    return found[0]


def trials(directory: Path) -> dict[int, tuple[bool, int, int]]:
    """seed -> (success, steps, corrections)."""
    with _one(directory, "*_trials.csv").open() as f:
        return {int(r["seed"]): (r["success"] == "True", int(r["steps"]), int(r["corrections"] or 0)) for r in csv.DictReader(f)}


def corrected_ticks(directory: Path) -> dict[str, int]:
    counts = dict.fromkeys(("corrections", "gripper_right", "directions_right", "proposal_directions_right"), 0)
    with _one(directory, "*_ticks.csv").open() as f:
        for r in csv.DictReader(f):
            if not r["oracle"] or r["proposal"] == r["decided"]:  # not judged, or not corrected
                continue
            proposal, decided, oracle = int(r["proposal"]), int(r["decided"]), int(r["oracle"])
            (dp, _), (dd, gd), (do, go) = decompose(proposal), decompose(decided), decompose(oracle)
            counts["corrections"] += 1
            counts["gripper_right"] += gd == go
            counts["directions_right"] += set(dd) == set(do)
            counts["proposal_directions_right"] += set(dp) == set(do)
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("table", type=Path, help="a correction_ceiling.py --out directory")
    parser.add_argument("--base", default="MPM_alone", help="the row the others are compared with")
    args = parser.parse_args()
    base = trials(args.table / args.base)
    print(f"| row | seeds both won | {args.base}, median steps | row, median steps | corrections / episode | "
          "corrected ticks | right gripper | oracle's directions | proposal had them |")
    print("|---|---|---|---|---|---|---|---|---|")
    for row in sorted(p for p in args.table.iterdir() if p.is_dir() and p.name != args.base):
        mine = trials(row)
        both = [s for s in base if base[s][0] and s in mine and mine[s][0]]
        if not both:
            continue
        c = corrected_ticks(row)
        n = c["corrections"] or 1
        print(f"| {row.name} | {len(both)} | {statistics.median(base[s][1] for s in both)} | "
              f"{statistics.median(mine[s][1] for s in both)} | {statistics.mean(mine[s][2] for s in both):.1f} | "
              f"{c['corrections']} | {c['gripper_right'] / n:.0%} | {c['directions_right'] / n:.0%} | "
              f"{c['proposal_directions_right'] / n:.0%} |")


if __name__ == "__main__":
    main()
