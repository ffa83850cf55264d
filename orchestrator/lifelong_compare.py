"""Lifelong runs side by side (`phoenix lifelong-compare`): which rollouts teach the MPM more.

Every `phoenix lifelong` run writes its own table and curve; comparing recipes (Phoenix's
rollouts against the MPM's own, against the scripted corrector's, one labelling against another)
means reading several. This puts them in one markdown table (each run's MPM-alone success after
each stage with its 95% interval, and its last stage against its stage 0, paired by seed), a
second table pairing every two runs seed by seed at each stage count both reached, and one plot
of every curve. Runs are comparable only when their evaluations are: the same task, first seed
and trials, so the same episodes; anything else is refused with the setting named.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import combinations
from pathlib import Path

from orchestrator.evaluation import paired_cell, paired_outcomes
from orchestrator.lifelong import LifelongError, read_record, recorded_value, stage_outcomes

SAME_EVALUATION = ("task", "seed", "trials")  # what makes two runs' stage figures the same episodes


def load_runs(paths: Sequence[Path]) -> list[dict]:
    """Each run's record (`lifelong.json`), checked to share one evaluation; a run with no finished
    stage is refused (nothing to compare yet)."""
    if len(paths) < 1:
        raise LifelongError("give at least one lifelong run directory")
    records = []
    for path in paths:
        record = read_record(path)
        if not record.get("stages"):
            raise LifelongError(f"{path}: no finished stage yet")
        records.append(record)
    first = records[0]["config"]
    for path, record in zip(paths[1:], records[1:]):
        for key in SAME_EVALUATION:
            if record["config"].get(key) != first.get(key):
                raise LifelongError(f"{path}: {key} {record['config'].get(key)!r}, but {paths[0]} has {first.get(key)!r}; "
                                    "runs compare only on the same evaluation episodes")
    return records


def describe(config: dict) -> str:
    """What a run's rollouts and labels were, in a few words."""
    method = recorded_value(config, "rollout_method")
    if method == "corrector":
        method += f" ({config.get('correct_kinds') or 'frozen rule'})"
    return f"{method} rollouts, {config['labels']} labels"


def _cell(evaluation: dict) -> str:
    return f"{evaluation['successes']}/{evaluation['trials']} = {evaluation['rate']:.0%} ({evaluation['low']:.0%}-{evaluation['high']:.0%})"


def _paired(before: dict, after: dict) -> str:
    return paired_cell(*paired_outcomes(stage_outcomes(before), stage_outcomes(after)))


def compare(paths: Sequence[Path], out: Path, names: Sequence[str] | None = None, stem: str = "compare",
            xlabel: str = "cumulative rollouts") -> tuple[Path, Path]:
    """`out/{stem}.md` and `out/{stem}.png` for the runs at `paths` (named by `names`, default
    their folder names); returns both paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = load_runs(paths)
    names = list(names) if names else [Path(p).name for p in paths]
    if len(names) != len(records):
        raise LifelongError(f"--names: {len(names)} names for {len(records)} runs")
    config = records[0]["config"]
    columns = sorted({s["rollouts"] for r in records for s in r["stages"]})
    lines = [f"# Lifelong runs compared: {config['task']}", "",
             f"MPM alone (`motion`) on seeds {config['seed']}..{config['seed'] + config['trials'] - 1} after each stage, "
             "95% Wilson intervals; paired by seed (won / lost, two-sided sign test).", "",
             "| run | rollouts and labels | " + " | ".join(f"after {n}" for n in columns) + " | gain | last against stage 0 |",
             "|---" * (len(columns) + 4) + "|"]
    for name, record in zip(names, records):
        stages = record["stages"]
        at = {s["rollouts"]: s["eval"] for s in stages}
        cells = [_cell(at[n]) if n in at else "-" for n in columns]
        gain = (stages[-1]["eval"]["rate"] - stages[0]["eval"]["rate"]) * 100
        against = _paired(stages[0], stages[-1]) if len(stages) > 1 else "-"
        lines.append(f"| {name} | {describe(record['config'])} | " + " | ".join(cells) + f" | {gain:+.0f} points | {against} |")
    if len(records) > 1:
        lines += ["", "| paired by seed, after N rollouts: won / lost (p) | " + " | ".join(f"after {n}" for n in columns if n) + " |",
                  "|---" * (sum(1 for n in columns if n) + 1) + "|"]
        for (name_a, a), (name_b, b) in combinations(zip(names, records), 2):
            at_a = {s["rollouts"]: s for s in a["stages"]}
            at_b = {s["rollouts"]: s for s in b["stages"]}
            cells = [_paired(at_a[n], at_b[n]) if n in at_a and n in at_b else "-" for n in columns if n]
            lines.append(f"| {name_b} against {name_a} | " + " | ".join(cells) + " |")
    out.mkdir(parents=True, exist_ok=True)
    table = out / f"{stem}.md"
    table.write_text("\n".join(lines) + "\n")

    fig, ax = plt.subplots(figsize=(7, 4.5))
    dodge = 0.01 * (max(columns) or 1)  # runs drawn a little apart, so equal stages' intervals stay readable
    for i, (name, record) in enumerate(zip(names, records)):
        stages = record["stages"]
        x = [s["rollouts"] + (i - (len(records) - 1) / 2) * dodge for s in stages]
        rate = [s["eval"]["rate"] * 100 for s in stages]
        yerr = [[r - s["eval"]["low"] * 100 for r, s in zip(rate, stages)],
                [s["eval"]["high"] * 100 - r for r, s in zip(rate, stages)]]
        ax.errorbar(x, rate, yerr=yerr, marker="o", capsize=4, label=f"{name}: {describe(record['config'])}")
    ax.set(xlabel=xlabel, ylabel=f"MPM alone: success over {config['trials']} trials (%)", ylim=(0, 100),
           title=f"Lifelong learning on {config['task']} (95% intervals)")
    ax.set_xticks(columns)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    plot = out / f"{stem}.png"
    fig.savefig(plot, dpi=110)
    plt.close(fig)
    return table, plot
