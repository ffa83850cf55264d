"""The MCM's ceiling, measured before any MCM is trained (issue: "measure first").

    .venv/bin/python benchmarks/correction_ceiling.py --policy DIR --mpm DIR --task Stack_D0 --trials 20 --workers 2 --out runs/ceiling

Rows, all on the same policy, MPM and seeds (100000, ...): the MPM alone; the MPM with the
scripted corrector fixing every disagreement with the oracle; the same fixing only one
disagreement kind (slight_vs_move, gripper, opposite, missing_axis, extra_axis); the oracle
alone. With --tolerance, degraded correctors too (recall r, accuracy a, false-alarm rate f);
`--tolerance-kinds gripper` degrades the corrector of the frozen rule instead (the one an MCM
is trained to be), at the points a trained detector lands near. `--mcm DIR` adds Phoenix (the
MPM with that MCM) and `--cotrained-mpm DIR` the MPM co-trained on the correction data alone
(the paper's Table 2 control), so the section-4 table comes from one run.
Each row is one `phoenix eval policy` process; `--workers` run side by side. Prints a markdown
table: success with its 95% Wilson interval, median steps of the successes, corrections per
episode, and the expert phases the failures ended in. Rows already in OUT are reused (resume),
also by a run on fewer seeds (`--trials 20` summarises a 50-trial row on its first 20).
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.evaluation import paired_outcomes, sign_test  # noqa: E402
from orchestrator.run_compare import outcomes, trial_stats  # noqa: E402
from services.simulator.correction import DISAGREEMENTS  # noqa: E402

TOLERANCE = [(1.0, 1.0, 0.05), (1.0, 1.0, 0.2), (0.8, 1.0, 0.0), (0.6, 1.0, 0.0), (1.0, 0.8, 0.0), (1.0, 0.6, 0.0),
             (0.8, 0.8, 0.05)]
# Under the frozen rule, around where the stand-in and the MCM land (r ~0.6, a ~0.3, f ~0.1).
TOLERANCE_GRIPPER = [(0.6, 1.0, 0.0), (1.0, 0.3, 0.0), (1.0, 1.0, 0.1), (0.6, 0.3, 0.1), (0.8, 0.6, 0.05)]


def rows(tolerance: bool, kinds: str = "all", mcm: Path | None = None, cotrained: Path | None = None
         ) -> list[tuple[str, list[str]]]:
    out = [("MPM alone", ["--instructions", "mpm"]),
           ("MPM + scripted corrector (all kinds)", ["--instructions", "mpm", "--corrector", "scripted"])]
    out += [(f"MPM + scripted, {kind} only", ["--instructions", "mpm", "--corrector", "scripted", "--correct-kinds", kind])
            for kind in DISAGREEMENTS]
    out.append(("oracle", ["--instructions", "oracle"]))
    if tolerance:
        points, name = (TOLERANCE, "scripted") if kinds == "all" else (TOLERANCE_GRIPPER, f"scripted {kinds}")
        for r, a, f in points:
            out.append((f"{name}, r={r:g} a={a:g} f={f:g}",
                        ["--instructions", "mpm", "--corrector", "scripted", "--correct-kinds", kinds,
                         "--corrector-recall", str(r), "--corrector-accuracy", str(a), "--corrector-false-alarms", str(f)]))
    if cotrained is not None:
        out.append(("MPM co-trained on the corrections", ["--instructions", "mpm", "--mpm", str(cotrained)]))
    if mcm is not None:
        out.append(("Phoenix (MPM + MCM)", ["--instructions", "phoenix", "--mcm", str(mcm)]))
    return out


def run(label: str, extra: list[str], args, out: Path) -> list[dict]:
    """The row's trials on the asked seeds, run now unless OUT holds them already."""
    folder = out / label.replace(" ", "_").replace(",", "").replace("=", "").replace("+", "plus").replace("(", "").replace(")", "")
    seeds = range(args.seed, args.seed + args.trials)
    stored = stored_trials(folder, seeds)
    if stored is not None:
        return stored
    folder.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "phoenix.cli", "eval", "policy", "--checkpoint", str(args.policy), "--task", args.task,
               "--trials", str(args.trials), "--seed", str(args.seed), "--out", str(folder), "--render", args.render,
               "--no-log-frames", *extra]
    if extra[1] in ("mpm", "phoenix") and "--mpm" not in extra:
        command += ["--mpm", str(args.mpm)]
    with (folder / "log.txt").open("w") as log:
        subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, check=True, cwd=ROOT)
    return stored_trials(folder, seeds)


def stored_trials(folder: Path, seeds: range) -> list[dict] | None:
    """A row's stored trials on `seeds` (a row run on more seeds is summarised on these: the
    episodes are deterministic), None if the folder holds no finished row. A stored row without
    all of them is refused rather than summarised on fewer trials than asked."""
    done = sorted(folder.glob("*_trials.csv"))
    if not done:
        return None
    with done[0].open(newline="") as f:
        by_seed = {int(t["seed"]): t for t in csv.DictReader(f)}
    missing = [s for s in seeds if s not in by_seed]
    if missing:
        raise SystemExit(f"{done[0]} holds {len(by_seed)} trials, not seeds {missing[0]}..{missing[-1]}: "
                         "run with another --out or fewer --trials")
    return [by_seed[s] for s in seeds]


def summarise(label: str, trials: list[dict], reference: list[dict] | None = None) -> str:
    """One table row; with `reference` (the first row's trials) also the seeds won and lost against it."""
    st = trial_stats(trials)
    steps = st.median_steps if st.median_steps is not None else float("nan")
    lost = ", ".join(f"{p} {n}" for p, n in st.end_phases.most_common()) or "-"
    paired = "-"
    if reference is not None:
        won_seeds, lost_seeds = paired_outcomes(outcomes(reference), outcomes(trials))
        paired = f"{won_seeds} / {lost_seeds} (p = {sign_test(won_seeds, lost_seeds):.2g})"
    return (f"| {label} | {st.successes}/{st.trials} = {st.successes / st.trials:.0%} ({st.low:.0%}-{st.high:.0%}) | "
            f"{steps:.0f} | {st.corrections:.1f} | {lost} | {paired} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", type=Path, required=True)
    parser.add_argument("--mpm", type=Path, required=True)
    parser.add_argument("--task", default="Stack_D0")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/ceiling"))
    parser.add_argument("--tolerance", action="store_true", help="add the degraded-corrector rows")
    parser.add_argument("--tolerance-kinds", default="all", help="the rule of the degraded rows: all, or e.g. gripper")
    parser.add_argument("--mcm", type=Path, default=None, help="add the Phoenix row with this MCM")
    parser.add_argument("--cotrained-mpm", type=Path, default=None, help="add the row of an MPM co-trained on the corrections")
    parser.add_argument("--only", default=None, help="comma-separated row numbers to run (default all)")
    parser.add_argument("--render", default="needed", choices=("all", "needed"),
                        help="eval policy --render: 'needed' renders only the frames a model reads (same episodes)")
    args = parser.parse_args()
    todo = rows(args.tolerance, args.tolerance_kinds, args.mcm, args.cotrained_mpm)
    if args.only:
        keep = {int(i) for i in args.only.split(",")}
        if not keep <= set(range(len(todo))):
            parser.error(f"--only: rows are 0..{len(todo) - 1} with these flags: "
                         + "; ".join(f"{i} {label}" for i, (label, _) in enumerate(todo)))
        todo = [r for i, r in enumerate(todo) if i in keep]
    with ThreadPoolExecutor(args.workers) as pool:
        results = list(pool.map(lambda r: run(r[0], r[1], args, args.out), todo))
    print(f"{args.task}, policy {args.policy}, MPM {args.mpm}, seeds {args.seed}..{args.seed + args.trials - 1}")
    print("| row | success (95% CI) | median steps of successes | corrections / episode | failures ended in | "
          f"against {todo[0][0]}: won / lost (sign test p) |")
    print("|---|---|---|---|---|---|")
    for i, ((label, _), trials) in enumerate(zip(todo, results)):
        print(summarise(label, trials, results[0] if i else None))


if __name__ == "__main__":
    main()
