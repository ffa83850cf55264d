"""The lifelong-learning curve (issue 13, section 4), for both labelings of the steps between ticks.

First measured in session 12 (docs/benchmarks.md: tick labels, the MPM alone 62% -> 68% -> 62% -> 64%
after 0, 10, 30, 50 rollouts at a peak rate of 2e-4). With the `make demo` models of Stack_D0:

    .venv/bin/python benchmarks/lifelong_curve.py --task Stack_D0 \\
        --policy cache/demo/policy_cpu_Stack_D0_200demos_6000steps \\
        --mpm cache/demo/mpm_cpu_Stack_D0_200demos_every_step/model \\
        --mcm cache/demo/mcm_cpu_Stack_D0_200demos_80online_40phoenix_gripper_wrist/model \\
        --demos cache/demo/Stack_D0_200_perturbed_probes.hdf5 \\
        --rollouts 10,30,50 --trials 50 --workers 2 --out runs/lifelong_curve

runs `phoenix lifelong` once per labeling (`--labels tick` into OUT/tick, `--labels hindsight`
into OUT/hindsight, and with `--labelings tick,hindsight,oracle` `--labels oracle` into
OUT/oracle; the same starting MPM, seeds, mix and rollouts), one after the other so each has
the machine's cores (the later ones copy the first one's stage-0 evaluation and stage-1
rollouts, which do not depend on the labels, with `--reuse-from`), then writes OUT/curve.md (MPM-alone success after 0, 10, 30, 50
rollouts for both, with 95% Wilson intervals and the gain over stage 0) and OUT/curve.png (both
curves). Each run resumes where it stopped, so an interrupted benchmark is rerun as it was
started; `--report` only redraws the table and the plot from what OUT holds. Options after `--`
go to both `phoenix lifelong` runs (e.g. `-- --mix 0.5 --epochs 3`). The issue's target: the
MPM alone gains at least 15 points on Stack_D0 after 50 rollouts.

What it costs here (estimate from the parts' measured speeds, 2 cores shared): an evaluation of
50 Stack_D0 episodes about 25 min with 1 worker, rollouts about 30 s each, re-rendering about
0.07 s per frame, a fine-tuning a few minutes per 10k frames: 2-3 h per labeling.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.lifelong import LABELS  # noqa: E402

LABELINGS = tuple(LABELS)  # the report's order: tick, hindsight, oracle


def run(args: argparse.Namespace, labels: str, extra: list[str]) -> None:
    # The labelings share the starting MPM, so the later ones take the first one's stage-0
    # evaluation and stage-1 rollouts instead of running them again (`--reuse-from`).
    first = args.labelings[0]
    source = args.reuse_from if labels == first else args.out / first
    reuse = ["--reuse-from", str(source)] if source is not None else []
    command = [sys.executable, "-m", "phoenix.cli", "lifelong", "--task", args.task, "--policy", str(args.policy),
               "--mpm", str(args.mpm), "--mcm", str(args.mcm), "--demos", str(args.demos), "--rollouts", args.rollouts,
               "--trials", str(args.trials), "--workers", str(args.workers), "--labels", labels,
               "--out", str(args.out / labels), *reuse, *extra]
    print("+", " ".join(command), flush=True)
    subprocess.run(command, cwd=ROOT, check=True)


def report(out: Path) -> tuple[Path, Path]:
    """OUT/curve.md and OUT/curve.png: the labelings' runs side by side (`phoenix lifelong-compare`)."""
    from orchestrator.lifelong import RECORD_FILE, LifelongError, read_record
    from orchestrator.lifelong_compare import compare

    try:
        runs = [out / labels for labels in LABELINGS if (out / labels / RECORD_FILE).is_file()]
        runs = [r for r in runs if read_record(r)["stages"]]  # one just started has none yet
        if not runs:
            raise SystemExit(f"{out}: no lifelong run yet (run without --report first)")
        return compare(runs, out, names=[f"labels {r.name}" for r in runs], stem="curve",
                       xlabel="cumulative Phoenix rollouts")
    except LifelongError as exc:
        raise SystemExit(str(exc)) from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Stack_D0")
    parser.add_argument("--policy", type=Path)
    parser.add_argument("--mpm", type=Path)
    parser.add_argument("--mcm", type=Path)
    parser.add_argument("--demos", type=Path)
    parser.add_argument("--rollouts", default="10,30,50")
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/lifelong_curve"))
    parser.add_argument("--reuse-from", type=Path, default=None,
                        help="a lifelong run (e.g. another curve's OUT/tick) whose stage-0 evaluation and stage-1 "
                             "rollouts the first labeling copies: a rerun with other fine-tuning options (-- --lr ...)")
    parser.add_argument("--labelings", default="tick,hindsight",
                        help="comma-separated, run in this order: tick, hindsight, oracle (the expert's look-ahead "
                             "labels, the ceiling of what perfect corrections teach)")
    parser.add_argument("--report", action="store_true", help="only redraw curve.md and curve.png from OUT")
    args, extra = parser.parse_known_args()
    args.labelings = [x for x in args.labelings.split(",") if x]
    unknown = [x for x in args.labelings if x not in LABELINGS]
    if unknown or not args.labelings:
        parser.error(f"--labelings: each one of {', '.join(LABELINGS)}, got {args.labelings}")
    extra = [a for a in extra if a != "--"]
    if not args.report:
        missing = [name for name in ("policy", "mpm", "mcm", "demos") if getattr(args, name) is None]
        if missing:
            parser.error(f"--{missing[0]} is required (or --report)")
        for labels in args.labelings:
            run(args, labels, extra)
    table, plot = report(args.out)
    print(table.read_text())
    print(f"plot: {plot}")


if __name__ == "__main__":
    main()
