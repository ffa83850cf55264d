"""`make demo`'s stages 2 and 3 side by side: does the policy's training beside the MPM's pay?

    .venv/bin/python benchmarks/recipe_overlap.py --demos cache/demo/Stack_D0_200_perturbed_probes.hdf5 \\
        --mpm-data cache/demo/mpm_data_Stack_D0_200demos_every_step [--policy-steps 150 --mpm-steps 60]

The MPM trains on one torch thread (its fastest setting on 2 cores); the policy, alone, on two.
Four short trainings in one sitting, each with the recipe's presets, print their own samples/s:
the policy alone on 2 threads and on 1, the MPM's LLaVA alone (no tower pretraining), and the
policy on 1 thread with the MPM at the same time. From those rates, the recipe's 6,000 policy
steps and 3,012 LLaVA steps are projected both ways (sequential: policy on 2 threads, then the
MPM; overlapped: both at once). The projection covers the LLaVA phase only; the tower pretraining
is an epoch-based phase on the same one thread.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PHOENIX = [sys.executable, "-m", "phoenix.cli"]
# The recipe's own step counts (scripts/demo.sh; the cpu MPM's 3,012 LLaVA steps on 200 demos).
RECIPE_POLICY_STEPS, RECIPE_MPM_STEPS = 6000, 3012
ENV = {**os.environ, "COLUMNS": "1000"}  # the summary lines unwrapped


def _policy(args, out: Path, threads: int) -> subprocess.Popen:
    return subprocess.Popen([*PHOENIX, "train", "policy", "--data", str(args.demos), "--out", str(out), "--preset", "cpu",
                             "--steps", str(args.policy_steps), "--threads", str(threads), "--quiet", "--overwrite"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=ENV)


def _mpm(args, out: Path) -> subprocess.Popen:
    return subprocess.Popen([*PHOENIX, "train", "mpm", "--data", str(args.mpm_data), "--out", str(out), "--preset", "cpu",
                             "--max-steps", str(args.mpm_steps), "--tower-pretrain-epochs", "0", "--overwrite"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=ENV)


def _rate(proc: subprocess.Popen, pattern: str, what: str) -> float:
    """Steps per second from the command's own summary line (its training loop only)."""
    output = proc.communicate()[0]
    if proc.returncode != 0:
        raise SystemExit(f"{what} failed ({proc.returncode}):\n{output[-2000:]}")
    found = re.search(pattern, output)
    if not found:
        raise SystemExit(f"{what}: no summary line matching {pattern!r} in:\n{output[-2000:]}")
    steps, seconds = float(found["steps"]), float(found["seconds"])
    return steps / max(seconds, 1e-9)


POLICY_LINE = r"trained to step (?P<steps>\d+): .*?, (?P<seconds>[\d.]+) s this run"
MPM_LINE = r"(?P<steps>\d+)/\d+ steps in (?P<seconds>[\d.]+) s"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", type=Path, required=True, help="the recipe's demo file (stage 1)")
    parser.add_argument("--mpm-data", type=Path, required=True, help="the recipe's MPM data (`phoenix data mpm`)")
    parser.add_argument("--policy-steps", type=int, default=150)
    parser.add_argument("--mpm-steps", type=int, default=60)
    args = parser.parse_args()
    for path in (args.demos, args.mpm_data):
        if not path.exists():
            parser.error(f"{path} does not exist")
    with tempfile.TemporaryDirectory(prefix="recipe-overlap-") as tmp:
        root = Path(tmp)
        started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        policy_2 = _rate(_policy(args, root / "p2", 2), POLICY_LINE, "policy, 2 threads")
        policy_1 = _rate(_policy(args, root / "p1", 1), POLICY_LINE, "policy, 1 thread")
        mpm_alone = _rate(_mpm(args, root / "m"), MPM_LINE, "MPM alone")
        together = (_policy(args, root / "pt", 1), _mpm(args, root / "mt"))
        policy_shared = _rate(together[0], POLICY_LINE, "policy beside the MPM")
        mpm_shared = _rate(together[1], MPM_LINE, "MPM beside the policy")
    print(f"\n{started}, {os.cpu_count()} cores; {args.policy_steps} policy steps, {args.mpm_steps} LLaVA steps per run\n")
    print("| run | policy steps/s | MPM (LLaVA) steps/s |")
    print("|---|---|---|")
    print(f"| policy alone, 2 threads | {policy_2:.2f} | |")
    print(f"| policy alone, 1 thread | {policy_1:.2f} | |")
    print(f"| MPM alone, 1 thread | | {mpm_alone:.2f} |")
    print(f"| both at once, 1 thread each | {policy_shared:.2f} | {mpm_shared:.2f} |")
    sequential = RECIPE_POLICY_STEPS / policy_2 + RECIPE_MPM_STEPS / mpm_alone
    policy_time, mpm_time = RECIPE_POLICY_STEPS / policy_shared, RECIPE_MPM_STEPS / mpm_shared
    # Whichever finishes first frees its core; the other then runs at its alone rate.
    if policy_time <= mpm_time:
        overlapped = policy_time + (RECIPE_MPM_STEPS - policy_time * mpm_shared) / mpm_alone
    else:
        overlapped = mpm_time + (RECIPE_POLICY_STEPS - mpm_time * policy_shared) / policy_2
    print(f"\nprojected, {RECIPE_POLICY_STEPS} policy + {RECIPE_MPM_STEPS} LLaVA steps: sequential {sequential / 60:.0f} min, "
          f"overlapped {overlapped / 60:.0f} min ({sequential / overlapped:.2f}x)")


if __name__ == "__main__":
    main()
