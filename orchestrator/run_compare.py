"""`phoenix eval compare`: rows of `phoenix eval policy` runs in one table, paired by seed.

Issue 12's table (MPM alone, the scripted corrector's ceiling, the co-trained MPM, Phoenix, the
oracle) is one `phoenix eval policy` run per row, often in halves run side by side. Reading it
means joining their per-trial CSVs: a row's success with its 95% Wilson interval, the median
length of its successes, corrections per episode, the phases its failures ended in, and each row
against a baseline row seed by seed (won / lost, exact sign test), since two rows' intervals
overlap far more often than their episodes differ. A row is `NAME=DIR[,DIR...]`: the run
directories `phoenix eval policy --out` wrote (each holds one `*_trials.csv` and its
`log.sqlite`, which names the checkpoints). Rows must share the task and the policy checkpoint
(issue 12: every row on the same policy); they are paired over the seeds both ran.
"""

from __future__ import annotations

import csv
import statistics
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from orchestrator.evaluation import paired_cell, paired_outcomes, wilson_interval


class CompareError(ValueError):
    """A row that cannot be read or compared; the message names the row and the file."""


def outcomes(trials: Iterable[dict]) -> dict[int, bool]:
    """seed -> success, from rows of a `*_trials.csv`."""
    return {int(t["seed"]): t["success"] == "True" for t in trials}


@dataclass(frozen=True)
class TrialStats:
    """What a table says of one row of trials (rows of a `*_trials.csv`)."""
    successes: int
    trials: int
    low: float  # 95% Wilson interval of the success rate
    high: float
    median_steps: float | None  # of the successes (None: no success)
    corrections: float  # per episode
    end_phases: Counter  # the expert phase each failure ended in, as recorded ('' when none was)


def trial_stats(trials: Sequence[dict]) -> TrialStats:
    wins = [t for t in trials if t["success"] == "True"]
    low, high = wilson_interval(len(wins), len(trials))
    return TrialStats(
        successes=len(wins), trials=len(trials), low=low, high=high,
        median_steps=statistics.median(int(t["steps"]) for t in wins) if wins else None,
        corrections=statistics.mean(int(t.get("corrections") or 0) for t in trials) if trials else 0.0,
        end_phases=Counter(t.get("end_phase") or "" for t in trials if t["success"] != "True"),
    )


@dataclass
class Row:
    name: str
    dirs: list[Path]
    trials: dict[int, dict] = field(default_factory=dict)  # seed -> the trials CSV's row
    task: str = ""
    method: str = ""
    policy: str = ""  # the policy checkpoint id
    mpm: str = ""  # the MPM checkpoint id ('' for the oracle)
    mcm: str = ""  # the MCM checkpoint id and its applied threshold ('' without an MCM)

    @property
    def outcomes(self) -> dict[int, bool]:
        return outcomes(self.trials.values())


def parse_row(spec: str) -> tuple[str, list[Path]]:
    """`NAME=DIR[,DIR...]` -> (name, dirs)."""
    name, sep, dirs = spec.partition("=")
    paths = [Path(d) for d in dirs.split(",") if d.strip()]
    if not sep or not name.strip() or not paths:
        raise CompareError(f"row {spec!r}: expected NAME=DIR[,DIR...], e.g. phoenix=runs/phoenix_100000,runs/phoenix_100025")
    return name.strip(), paths


def _trials_csv(directory: Path) -> Path:
    if not directory.is_dir():
        raise CompareError(f"{directory}: no such run directory")
    found = sorted(directory.glob("*_trials.csv"))
    if len(found) != 1:
        what = ", ".join(p.name for p in found) if found else "none"
        raise CompareError(f"{directory}: expected one *_trials.csv from `phoenix eval policy --out`, found {what}")
    return found[0]


def _run_record(directory: Path) -> tuple[dict, dict]:
    """The run's config and checkpoint ids from its log (`phoenix eval policy` writes one run)."""
    from orchestrator.correction_log import LogError, open_log

    try:
        log = open_log(directory)
        try:
            runs = log.runs()
        finally:
            log.close()
    except LogError as exc:
        raise CompareError(str(exc)) from None
    if not runs:
        raise CompareError(f"{directory}/log.sqlite: no run recorded")
    return runs[-1]["config"], runs[-1]["servers"]


def _checkpoint(servers: dict, key: str) -> str:
    entry = servers.get(key) or {}
    return entry.get("checkpoint_id") or ""


def load_row(name: str, dirs: Sequence[Path]) -> Row:
    """A row from its run directories; a seed run twice in one row, or two directories that ran
    different tasks, methods or checkpoints, are refused."""
    row = Row(name, list(dirs))
    for directory in dirs:
        path = _trials_csv(directory)
        config, servers = _run_record(directory)
        mcm = _checkpoint(servers, "mcm")
        if mcm and config.get("mcm_threshold") is not None:
            mcm += f" @ {config['mcm_threshold']:g}"
        if mcm and config.get("mcm_fix_threshold") is not None:
            mcm += f", fixes @ {config['mcm_fix_threshold']:g}"
        seen = {"task": config.get("task", ""), "method": config.get("method", ""), "policy": _checkpoint(servers, "policy"),
                "mpm": _checkpoint(servers, "mpm"), "mcm": mcm}
        for key, value in seen.items():
            if directory != dirs[0] and getattr(row, key) != value:
                raise CompareError(f"row {name}: {directory} ran {key} {value!r}, {dirs[0]} ran {getattr(row, key)!r}")
            setattr(row, key, value)
        with path.open(newline="") as f:
            for line, record in enumerate(csv.DictReader(f), start=2):
                try:
                    seed = int(record["seed"])
                    int(record["steps"])
                except (KeyError, TypeError, ValueError):
                    raise CompareError(f"{path}:{line}: not a trials row (seed and steps must be integers)") from None
                if seed in row.trials:
                    raise CompareError(f"row {name}: seed {seed} appears twice ({path})")
                row.trials[seed] = record
    if not row.trials:
        raise CompareError(f"row {name}: no trials in {', '.join(map(str, dirs))}")
    return row


def check_comparable(rows: Sequence[Row]) -> None:
    """One task and one policy checkpoint across the rows, so their differences are the instructions'."""
    first = rows[0]
    for row in rows[1:]:
        for key in ("task", "policy"):
            if getattr(row, key) != getattr(first, key):
                raise CompareError(f"row {row.name} ran {key} {getattr(row, key)!r}, row {first.name} "
                                   f"{getattr(first, key)!r}: rows compare only on the same task and policy")


def _seeds(seeds: Sequence[int]) -> str:
    seeds = sorted(seeds)
    if seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}"
    return f"{len(seeds)} seeds from {seeds[0]} to {seeds[-1]}"


def _cells(row: Row) -> list[str]:
    st = trial_stats(list(row.trials.values()))
    ends = ", ".join(f"{phase or '?'} {count}" for phase, count in st.end_phases.most_common()) or "-"
    return [f"{st.successes}/{st.trials} = {st.successes / st.trials:.0%} ({st.low:.0%}-{st.high:.0%})",
            f"{st.median_steps:g}" if st.median_steps is not None else "-", f"{st.corrections:.1f}", ends]


def compare_table(rows: Sequence[Row], against: Sequence[str]) -> str:
    """The markdown table: one line per row, a won/lost column per baseline in `against`."""
    by_name = {row.name: row for row in rows}
    missing = [a for a in against if a not in by_name]
    if missing:
        raise CompareError(f"--against {', '.join(missing)}: no such row (rows: {', '.join(by_name)})")
    check_comparable(rows)
    first = rows[0]
    head = ["row", "success (95% CI)", "median steps of successes", "corrections / episode", "failures ended in",
            *(f"against {a}: won / lost (p)" for a in against), "instructions"]
    lines = [f"{first.task}, policy {first.policy}; seeds {_seeds(list(first.trials))}"
             + ("" if all(r.trials.keys() == first.trials.keys() for r in rows) else " (rows ran different seeds: "
                "each pairing is over the seeds both ran)") + ".", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        paired = [("" if a == row.name else paired_cell(*paired_outcomes(by_name[a].outcomes, row.outcomes))) for a in against]
        source = row.method + (f", MPM {row.mpm}" if row.mpm else "") + (f", MCM {row.mcm}" if row.mcm else "")
        lines.append("| " + " | ".join([row.name, *_cells(row), *paired, source]) + " |")
    return "\n".join(lines) + "\n"


def plot_rows(rows: Sequence[Row], path: Path) -> Path:
    """Success per row with its 95% Wilson interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rates, errors = [], [[], []]
    for row in rows:
        st = trial_stats(list(row.trials.values()))
        rate = st.successes / st.trials
        rates.append(rate)
        errors[0].append(rate - st.low)
        errors[1].append(st.high - rate)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.1 * len(rows)), 3.6))
    ax.bar(range(len(rows)), rates, yerr=errors, capsize=4, color="#4a7ab0")
    ax.set_xticks(range(len(rows)), [r.name for r in rows], rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success (95% CI)")
    ax.set_title(f"{rows[0].task}, {len(rows[0].trials)} seeds", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def compare(specs: Sequence[str], against: Sequence[str], out: Path | None = None) -> tuple[str, Path | None]:
    """The table for rows `specs` (`NAME=DIR[,DIR...]`); with `out`, also `out`.md and `out`.png."""
    if not specs:
        raise CompareError("give at least one row: NAME=DIR[,DIR...]")
    parsed = [parse_row(s) for s in specs]
    names = [name for name, _ in parsed]
    if len(set(names)) != len(names):
        raise CompareError(f"row names must differ: {', '.join(n for n in names if names.count(n) > 1)} given twice")
    rows = [load_row(name, dirs) for name, dirs in parsed]
    table = compare_table(rows, against)
    plot = None
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".md").write_text(table)
        plot = plot_rows(rows, out.with_suffix(".png"))
    return table, plot
