"""`phoenix eval policy --workers W`: the trials split into W contiguous shares of seeds, each run
by its own `phoenix eval policy` process into `OUT/parts/K/`, then merged into `OUT` as one run's
files (the per-trial and per-tick CSVs with the trials numbered as one run would number them, one
success and one failure video), so `eval compare` reads OUT like any evaluation directory.

`OUT/log.sqlite` holds every part's correction log (`OUT/parts/K/log.sqlite`, copied in with
their frames left in the parts), so the console and `eval compare` open OUT as one run. A
part whose command is the one it finished under is not run again: a rerun after an interrupted
or failed run does only what is missing (an unfinished part's files are moved aside to
parts/K.interrupted-TIME, not merged). Workers talk to the parent through their files and exit
codes only (no pickle across processes).
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
import time
import typing
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from orchestrator.evaluation import TICK_FIELDS, EvalSummary, TrialResult, judged_scores, wilson_interval
from orchestrator.seed_shares import seed_shares

PARTS = "parts"
_TICK_INTS = ("trial", "seed", "tick", "step", "proposal", "decided", "failure")
_TICK_OPTIONAL_INTS = ("judged", "oracle")  # "" where the tick had no judge or no oracle answer


class ParallelEvalError(RuntimeError):
    """A worker failed; the message names its part and ends with its log's tail."""


@dataclass(frozen=True)
class Part:
    index: int
    seed: int
    trials: int
    out: Path
    command: list[str]

    @property
    def log(self) -> Path:
        return self.out.parent / f"{self.index}.log"

    @property
    def stamp(self) -> Path:  # the command the part finished under
        return self.out.parent / f"{self.index}.done.json"

    def finished(self) -> bool:
        try:
            return json.loads(self.stamp.read_text()).get("command") == self.command
        except (OSError, ValueError):
            return False


MERGED_KEY = "merged_parts"  # in OUT/log.sqlite's meta: the parts it was built from


def _refuse_unmerged_log(out: Path) -> None:
    from orchestrator.correction_log import CorrectionLog

    if (out / "log.sqlite").is_file():
        log = CorrectionLog(out)
        try:
            merged = log.meta_value(MERGED_KEY)
        finally:
            log.close()
        if merged is None:
            raise ParallelEvalError(f"{out}/log.sqlite: a run's log that --workers did not merge; give another --out")


def plan_parts(out: Path, seed: int, trials: int, workers: int, command_for) -> list[Part]:
    """`command_for(seed, trials, out)`: the worker's command line for one share. Refuses an OUT
    whose log a single process wrote: merging replaces OUT/log.sqlite, which must not lose a run."""
    _refuse_unmerged_log(Path(out))
    parts = []
    for k, (first, n) in enumerate(seed_shares(seed, trials, workers)):
        part_out = Path(out) / PARTS / str(k)
        parts.append(Part(k, first, n, part_out, command_for(first, n, part_out)))
    return parts


def run_parts(parts: list[Part], progress: bool = True, poll_s: float = 2.0) -> None:
    """Run the unfinished parts side by side; a progress bar counts the episodes their
    correction logs have finished. Raises ParallelEvalError naming the first part that failed."""
    from tqdm import tqdm

    todo = [p for p in parts if not p.finished()]
    for p in todo:
        p.stamp.unlink(missing_ok=True)
        if p.out.exists() and any(p.out.iterdir()):  # an interrupted worker's: kept aside, not merged
            p.out.rename(p.out.with_name(f"{p.out.name}.interrupted-{time.strftime('%Y%m%d-%H%M%S')}"))
        p.out.mkdir(parents=True, exist_ok=True)
    total = sum(p.trials for p in parts)
    done_before = total - sum(p.trials for p in todo)
    procs = []
    for p in todo:
        with p.log.open("w") as log:
            procs.append(subprocess.Popen(p.command, stdout=log, stderr=subprocess.STDOUT))
    try:
        with tqdm(total=total, initial=done_before, desc="eval (workers)", unit="trial", disable=not progress) as bar:
            while any(proc.poll() is None for proc in procs):
                time.sleep(poll_s)
                bar.n = done_before + sum(_episodes_ended(p.out) for p in todo)
                bar.refresh()
            bar.n = done_before + sum(_episodes_ended(p.out) for p in todo)
            bar.refresh()
    except BaseException:  # Ctrl-C: no orphaned workers; the finished parts stay for a rerun
        for proc in procs:
            proc.terminate()
        raise
    for p, proc in zip(todo, procs):
        if proc.returncode != 0:
            tail = p.log.read_text(errors="replace")[-800:] if p.log.exists() else ""
            raise ParallelEvalError(f"worker {p.index} (seeds {p.seed}-{p.seed + p.trials - 1}) exited with "
                                    f"{proc.returncode}; its log {p.log} ends:\n{tail}")
        p.stamp.write_text(json.dumps({"command": p.command, "seed": p.seed, "trials": p.trials}))


def _episodes_ended(run_dir: Path) -> int:
    import sqlite3

    path = run_dir / "log.sqlite"
    if not path.exists():
        return 0
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=1) as db:
            return int(db.execute("SELECT COUNT(*) FROM episodes WHERE success IS NOT NULL").fetchone()[0])
    except sqlite3.Error:  # not created yet, or busy: count it next time
        return 0


def _one(directory: Path, pattern: str) -> Path:
    found = sorted(directory.glob(pattern))
    if len(found) != 1:
        raise ParallelEvalError(f"{directory}: expected one {pattern} from its worker, found {len(found)}")
    return found[0]


_TRIAL_TYPES = typing.get_type_hints(TrialResult)


def _trial(row: dict) -> TrialResult:
    values = {}
    for f in fields(TrialResult):
        if f.name not in row:
            continue  # a stepped run's CSV leaves out the realtime counts: their defaults
        text, kind = row[f.name], _TRIAL_TYPES[f.name]
        values[f.name] = text == "True" if kind is bool else kind(text)
    return TrialResult(**values)


def _tick(row: dict, offset: int) -> dict:
    tick = dict(row)
    for name in _TICK_INTS:
        tick[name] = int(tick[name])
    for name in _TICK_OPTIONAL_INTS:
        tick[name] = int(tick[name]) if tick[name] != "" else ""
    tick["trial"] += offset
    return tick


def merge_parts(parts: list[Part], out: Path, judge: str | None = None) -> EvalSummary:
    """One run's files in `out` from its finished parts (in seed order), and its summary."""
    out = Path(out)
    trials_csvs = [_one(p.out, "*_trials.csv") for p in parts]
    name = trials_csvs[0].name.removesuffix("_trials.csv")
    if any(c.name != trials_csvs[0].name for c in trials_csvs):
        raise ParallelEvalError(f"{out}: the parts evaluated different methods: {sorted({c.name for c in trials_csvs})}")
    results, ticks, header, offset = [], [], None, 0
    for part, path in zip(parts, trials_csvs):
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            header = header or reader.fieldnames
            rows = list(reader)
        if len(rows) != part.trials:
            raise ParallelEvalError(f"{path}: {len(rows)} trials, its worker was given {part.trials}")
        results += [_trial({**r, "trial": str(int(r["trial"]) + offset)}) for r in rows]
        with (part.out / f"{name}_ticks.csv").open(newline="") as f:
            ticks += [_tick(r, offset) for r in csv.DictReader(f)]
        offset += part.trials
    summary = EvalSummary(task="", instructions="", trials=len(results), successes=sum(r.success for r in results),
                          rate=0.0, low=0.0, high=1.0, seconds=0.0, results=results)
    summary.rate = summary.successes / len(results) if results else 0.0
    summary.low, summary.high = wilson_interval(summary.successes, len(results))
    summary.seconds = _wall_seconds(parts)
    summary.csv = out / f"{name}_trials.csv"
    with summary.csv.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(header))
        writer.writeheader()
        writer.writerows([{k: v for k, v in asdict(r).items() if k in header} for r in results])
    summary.ticks_csv = out / f"{name}_ticks.csv"
    with summary.ticks_csv.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(TICK_FIELDS))
        writer.writeheader()
        writer.writerows(ticks)
    summary.judged = judged_scores(ticks, judge)
    summary.videos = _first_videos(parts, out, name)
    _merge_logs(parts, out)
    return summary


def _merge_logs(parts: list[Part], out: Path) -> None:
    """OUT/log.sqlite built afresh from the parts' logs (a rerun rebuilds it: it holds nothing else)."""
    from orchestrator.correction_log import CorrectionLog

    _refuse_unmerged_log(out)
    for suffix in ("", "-wal", "-shm"):
        (out / f"log.sqlite{suffix}").unlink(missing_ok=True)
    log = CorrectionLog(out)
    try:
        for part in parts:
            log.absorb(part.out, part.out.relative_to(out).as_posix())
        log.set_meta_value(MERGED_KEY, json.dumps([part.out.relative_to(out).as_posix() for part in parts]))
    finally:
        log.close()


def _wall_seconds(parts: list[Part]) -> float:
    """From the first episode's start to the last one's end, over the parts' correction logs."""
    from orchestrator.correction_log import open_log

    starts, ends = [], []
    for part in parts:
        log = open_log(part.out)
        try:
            episodes = log.episodes()
        finally:
            log.close()
        starts += [e["started"] for e in episodes]
        ends += [e["ended"] for e in episodes if e["ended"] is not None]
    return max(ends) - min(starts) if starts and ends else 0.0


def _first_videos(parts: list[Part], out: Path, name: str) -> dict[str, Path]:
    """The first success and the first failure video of the parts, in seed order, copied to `out`."""
    videos: dict[str, Path] = {}
    for part in parts:
        for kind in ("success", "failure"):
            if kind in videos:
                continue
            found = sorted(part.out.glob(f"{name}_{kind}_seed*.*"))
            if found:
                videos[kind] = Path(shutil.copy2(found[0], out / found[0].name))
    return videos


def worker_command(params: list, values: dict, overrides: dict) -> list[str]:
    """A `phoenix eval policy` command line that repeats this command's options (`params`: its
    click options, `values`: what they were given) with `overrides` (option name -> value)."""
    args = [sys.executable, "-m", "phoenix.cli", "eval", "policy"]
    for param in params:
        if not getattr(param, "opts", None) or param.name not in values:
            continue
        value = overrides.get(param.name, values[param.name])
        if value is None:
            continue
        if getattr(param, "is_flag", False):
            if param.secondary_opts:
                args.append(param.opts[0] if value else param.secondary_opts[0])
            elif value:
                args.append(param.opts[0])
            continue
        args += [param.opts[0], str(getattr(value, "value", value))]
    return args
