"""Evaluation throughput through the servers: episodes per minute with 1 and with 2 workers.

    .venv/bin/python benchmarks/eval_throughput.py --policy DIR --mpm DIR [--mcm DIR] --task Stack_D0 --trials 6 [--render all,needed]

Starts the simulator (privileged), policy, MPM and (with --mcm) MCM servers once, then runs
`phoenix eval table` over them for the same seeds with `--workers 1` and `--workers 2`, each in
its own run directory, and prints episodes per minute and the speed-up. On 2 cores the servers
and the workers share the same cores, so 2 workers buy only what one worker leaves idle while it
waits on the servers.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from phoenix.launcher import ServiceProcess  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", type=Path, required=True)
    parser.add_argument("--mpm", type=Path, required=True)
    parser.add_argument("--mcm", type=Path, default=None)
    parser.add_argument("--task", default="Stack_D0")
    parser.add_argument("--method", default="motion", help="motion, phoenix (needs --mcm) or oracle")
    parser.add_argument("--trials", type=int, default=6)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--workers", default="1,2")
    parser.add_argument("--render", default="all", help="comma-separated: all, needed (each with every worker count)")
    args = parser.parse_args()
    if args.method == "phoenix" and args.mcm is None:
        parser.error("--method phoenix needs --mcm")
    servers = {"simulator": ServiceProcess(["serve", "simulator", "--privileged"], timeout_s=300),
               "policy": ServiceProcess(["serve", "policy", "--checkpoint", str(args.policy)], timeout_s=300),
               "mpm": ServiceProcess(["serve", "mpm", "--checkpoint", str(args.mpm)], timeout_s=300)}
    if args.mcm is not None:
        servers["mcm"] = ServiceProcess(["serve", "mcm", "--checkpoint", str(args.mcm)], timeout_s=300)
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load average {os.getloadavg()[0]:.2f}; "
          f"{args.task}, {args.method}, {args.trials} trials of at most {args.max_steps} steps")
    rates = {}
    try:
        with tempfile.TemporaryDirectory(prefix="phoenix-throughput-") as tmp:
            for render, workers in ((r, int(w)) for r in args.render.split(",") for w in args.workers.split(",")):
                command = [sys.executable, "-m", "phoenix.cli", "eval", "table", "--tasks", args.task, "--methods", args.method,
                           "--trials", str(args.trials), "--max-steps", str(args.max_steps), "--workers", str(workers),
                           "--render", render, "--out", str(Path(tmp) / f"{render}_workers{workers}")]
                for name, server in servers.items():
                    command += [f"--{name}", server.url]
                start = time.perf_counter()
                subprocess.run(command, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                minutes = (time.perf_counter() - start) / 60
                rates[render, workers] = args.trials / minutes
                print(f"| render {render} | {workers} worker(s) | {minutes * 60:.0f} s | {rates[render, workers]:.2f} episodes/min |",
                      flush=True)
    finally:
        for server in servers.values():
            server.stop()
    if len(rates) >= 2:
        first, *rest = rates
        for key in rest:
            print(f"render {key[0]}, {key[1]} workers: {rates[key] / rates[first]:.2f}x the episodes per minute of "
                  f"render {first[0]}, {first[1]} worker(s)")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
