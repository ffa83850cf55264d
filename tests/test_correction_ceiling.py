"""benchmarks/correction_ceiling.py reuses a stored row on the seeds asked, never on fewer."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from support.scripts import load_script


def _module():
    return load_script("benchmarks/correction_ceiling.py")


def _row(folder: Path, seeds: range, wins: set[int]) -> None:
    folder.mkdir(parents=True)
    with (folder / "Coffee_D0_trials.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["trial", "seed", "success", "steps", "corrections", "end_phase"])
        writer.writeheader()
        for i, seed in enumerate(seeds):
            writer.writerow({"trial": i, "seed": seed, "success": seed in wins, "steps": 100 + i,
                             "corrections": i, "end_phase": "-" if seed in wins else "insert"})


def test_a_longer_row_is_summarised_on_the_first_seeds(tmp_path):
    ceiling = _module()
    _row(tmp_path / "oracle", range(100_000, 100_050), wins={100_000, 100_001, 100_030})
    trials = ceiling.stored_trials(tmp_path / "oracle", range(100_000, 100_020))
    assert [int(t["seed"]) for t in trials] == list(range(100_000, 100_020))
    line = ceiling.summarise("oracle", trials)
    assert line.startswith("| oracle | 2/20 = 10% (") and line.endswith("| insert 18 | - |")


def test_a_row_is_paired_seed_by_seed_with_the_first(tmp_path):
    ceiling = _module()
    seeds = range(100_000, 100_010)
    _row(tmp_path / "mpm", seeds, wins={100_000, 100_001})
    _row(tmp_path / "phoenix", seeds, wins={100_001, 100_002, 100_003, 100_004, 100_005, 100_006})
    mpm, phoenix = (ceiling.stored_trials(tmp_path / name, seeds) for name in ("mpm", "phoenix"))
    # won 5 (100002..100006), lost 1 (100000): p = 2 * (1 + 6) / 64
    assert ceiling.summarise("phoenix", phoenix, mpm).endswith("| 5 / 1 (p = 0.22) |")


def test_a_shorter_row_is_refused_and_an_empty_folder_is_run(tmp_path):
    ceiling = _module()
    _row(tmp_path / "oracle", range(100_000, 100_020), wins=set())
    with pytest.raises(SystemExit, match="holds 20 trials, not seeds 100020..100049"):
        ceiling.stored_trials(tmp_path / "oracle", range(100_000, 100_050))
    assert ceiling.stored_trials(tmp_path / "nothing_yet", range(100_000, 100_020)) is None
