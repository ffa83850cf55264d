"""`phoenix eval compare`: eval-policy runs as rows of one table, paired by seed."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from typer.testing import CliRunner

from orchestrator.correction_log import CorrectionLog
from orchestrator.evaluation import sign_test
from orchestrator.run_compare import CompareError, compare
from phoenix.cli import app

cli = CliRunner()
FIELDS = ["trial", "seed", "success", "steps", "ticks", "seconds", "instructions", "proposals", "corrections", "end_phase"]


def _run(directory: Path, outcomes: dict[int, tuple[bool, int, int, str]], *, method: str = "mpm", policy: str = "cpu-aaa",
         mcm: str | None = None, threshold: float | None = None, task: str = "Stack_D0",
         fix_threshold: float | None = None) -> Path:
    """A run directory as `phoenix eval policy` leaves it: its trials CSV and its log's run record.
    `outcomes`: seed -> (success, steps, corrections, end phase)."""
    directory.mkdir(parents=True)
    log = CorrectionLog(directory)
    fix = {"mcm_fix_threshold": fix_threshold} if fix_threshold is not None else {}
    log.start_run({"task": task, "method": method, "mcm_threshold": threshold, **fix},
                  {"policy": {"checkpoint_id": policy}, "mpm": {"checkpoint_id": "mpm-1"},
                   "mcm": {"checkpoint_id": mcm} if mcm else None})
    log.close()
    with (directory / f"{task}_{method}_trials.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        for i, (seed, (success, steps, corrections, phase)) in enumerate(sorted(outcomes.items())):
            writer.writerow({"trial": i, "seed": seed, "success": success, "steps": steps, "ticks": steps // 4,
                             "seconds": 1.0, "instructions": "", "proposals": "", "corrections": corrections,
                             "end_phase": "" if success else phase})
    return directory


@pytest.fixture
def rows(tmp_path: Path) -> dict[str, str]:
    """A baseline in two halves (seeds 0-3 and 4-5) and a Phoenix row over the same six seeds."""
    base_a = _run(tmp_path / "mpm_a", {0: (True, 100, 0, ""), 1: (False, 400, 0, "carry"), 2: (False, 400, 0, "carry"),
                                       3: (True, 120, 0, "")})
    base_b = _run(tmp_path / "mpm_b", {4: (False, 400, 0, "approach"), 5: (True, 140, 0, "")})
    phoenix = _run(tmp_path / "phx", {0: (True, 90, 2, ""), 1: (True, 150, 4, ""), 2: (True, 130, 3, ""),
                                      3: (False, 400, 9, "release"), 4: (True, 110, 2, ""), 5: (True, 170, 4, "")},
                   method="phoenix", mcm="mcm-7", threshold=0.45)
    return {"mpm": f"MPM alone={base_a},{base_b}", "phoenix": f"Phoenix={phoenix}"}


def test_the_table_joins_halves_and_pairs_rows_by_seed(rows, tmp_path):
    table, plot = compare([rows["mpm"], rows["phoenix"]], ["MPM alone"], tmp_path / "cmp" / "table")
    lines = {line.split(" | ")[0].lstrip("| "): line for line in table.splitlines() if line.startswith("| ")}
    # MPM alone: 3 of 6 (seeds 0, 3, 5), median steps of successes 120, failures carry 2 and approach 1.
    assert "| 3/6 = 50% (19%-81%) | 120 | 0.0 | carry 2, approach 1 |" in lines["MPM alone"]
    # Phoenix: 5 of 6, median of 90, 110, 130, 150, 170 = 130, (2+4+3+9+2+4)/6 = 4.0 corrections;
    # against the baseline it wins seeds 1, 2, 4 and loses seed 3.
    assert "| 5/6 = 83% (44%-97%) | 130 | 4.0 | release 1 | 3 / 1 (p = 0.62) |" in lines["Phoenix"]
    assert sign_test(3, 1) == pytest.approx(0.625)
    assert "MCM mcm-7 @ 0.45" in lines["Phoenix"]
    assert table.startswith("Stack_D0, policy cpu-aaa; seeds 0-5.")
    assert (tmp_path / "cmp" / "table.md").read_text() == table
    assert plot == tmp_path / "cmp" / "table.png" and plot.stat().st_size > 0


def test_a_row_that_intervened_only_on_sure_fixes_says_so(rows, tmp_path):
    picky = _run(tmp_path / "picky", {0: (True, 90, 1, ""), 1: (False, 400, 0, "carry")}, method="phoenix",
                 mcm="mcm-7", threshold=0.45, fix_threshold=0.6)
    table, _ = compare([rows["mpm"], f"picky={picky}"], ["MPM alone"])
    assert "MCM mcm-7 @ 0.45, fixes @ 0.6" in next(line for line in table.splitlines() if line.startswith("| picky"))


def test_rows_over_different_seeds_are_paired_over_the_common_ones(rows, tmp_path):
    short = _run(tmp_path / "short", {0: (False, 400, 0, "lift"), 1: (True, 100, 0, "")}, method="oracle")
    table, _ = compare([rows["mpm"], f"oracle={short}"], ["MPM alone"])
    assert "rows ran different seeds" in table
    oracle = next(line for line in table.splitlines() if line.startswith("| oracle"))
    assert "| 1 / 1 (p = 1.00) |" in oracle  # seed 1 won, seed 0 lost; seeds 2-5 not run by it


@pytest.mark.parametrize("case, message", [
    ("no_equals", "expected NAME=DIR"),
    ("missing_dir", "no such run directory"),
    ("two_csvs", "expected one *_trials.csv"),
    ("duplicate_seed", "seed 0 appears twice"),
    ("other_policy", "rows compare only on the same task and policy"),
    ("unknown_against", "--against nobody: no such row"),
    ("same_name", "given twice"),
    ("bad_csv", "not a trials row"),
    ("no_log", "no log.sqlite"),
])
def test_what_cannot_be_compared_is_refused_by_name(rows, tmp_path, case, message):
    against = ["MPM alone"]
    specs = [rows["mpm"]]
    if case == "no_equals":
        specs = [str(tmp_path / "phx")]
    elif case == "missing_dir":
        specs.append(f"x={tmp_path / 'nowhere'}")
    elif case == "two_csvs":
        (tmp_path / "phx" / "Stack_D0_mpm_trials.csv").write_text("trial,seed\n")
        specs.append(rows["phoenix"])
    elif case == "duplicate_seed":
        specs = [f"twice={tmp_path / 'mpm_a'},{tmp_path / 'mpm_a'}"]
        against = []
    elif case == "other_policy":
        specs.append(f"other={_run(tmp_path / 'other', {0: (True, 90, 0, '')}, policy='cpu-bbb')}")
    elif case == "unknown_against":
        against = ["nobody"]
    elif case == "same_name":
        specs.append(rows["mpm"])
    elif case == "bad_csv":
        bad = _run(tmp_path / "bad", {0: (True, 90, 0, "")})
        (bad / "Stack_D0_mpm_trials.csv").write_text("trial,seed,success,steps\n0,zero,True,90\n")
        specs.append(f"bad={bad}")
    elif case == "no_log":
        (tmp_path / "phx" / "log.sqlite").unlink()
        specs.append(rows["phoenix"])
    with pytest.raises(CompareError, match=message.replace("*", r"\*")):
        compare(specs, against)


def test_the_command_prints_the_table_and_names_a_bad_row(rows, tmp_path):
    result = cli.invoke(app, ["eval", "compare", rows["mpm"], rows["phoenix"], "--against", "MPM alone",
                              "--out", str(tmp_path / "t")])
    assert result.exit_code == 0, result.output
    assert "| Phoenix | 5/6 = 83%" in result.output and (tmp_path / "t.png").is_file()
    refused = cli.invoke(app, ["eval", "compare", rows["mpm"], f"gone={tmp_path / 'gone'}"])
    assert refused.exit_code == 2 and "no such run directory" in refused.output
