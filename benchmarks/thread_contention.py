"""A multi-threaded training beside one other busy process: what `--threads` costs on 2 cores.

    .venv/bin/python benchmarks/thread_contention.py --data cache/demo/corrections_.../export \\
        --init-from cache/demo/mcm_cpu_.../model [--steps 40]

`make demo` trains the MCM (stages 5 and 6) with `--threads 2`, which assumes the machine is
otherwise idle. Session 15 saw that training crawl at 0.2 steps/s instead of 3.25 beside one
single-threaded job. This measures it: the same short MCM fine-tune (`phoenix train mcm
--max-steps N`, no tower pretraining) on 1 and 2 torch threads, alone and beside a neighbour
that keeps one core busy (a one-thread torch matrix product loop, the shape of another training),
each rate from the training's own summary line. The neighbour's own progress (products per
second) is printed too, so what each side gives up is visible.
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

from benchmarks.recipe_overlap import ENV, MPM_LINE, PHOENIX, _rate  # noqa: E402

NEIGHBOUR = "import torch\ntorch.set_num_threads(1)\na = torch.randn(256, 256)\nwhile True:\n    a @ a\n"


def _train(args, out: Path, threads: int) -> subprocess.Popen:
    return subprocess.Popen([*PHOENIX, "train", "mcm", "--data", str(args.data), "--out", str(out), "--preset", "cpu",
                             "--init-from", str(args.init_from), "--max-steps", str(args.steps), "--epochs", "1",
                             "--tower-pretrain-epochs", "0", "--threads", str(threads), "--overwrite"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=ENV)


def _neighbour() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", NEIGHBOUR])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="an MCM export (`phoenix corrections export`)")
    parser.add_argument("--init-from", type=Path, required=True, help="an MCM checkpoint to fine-tune from")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--threads", default="1,2")
    args = parser.parse_args()
    for path in (args.data, args.init_from):
        if not path.exists():
            parser.error(f"{path} does not exist")
    threads = [int(t) for t in args.threads.split(",")]
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rows = []
    with tempfile.TemporaryDirectory(prefix="thread-contention-") as tmp:
        for t in threads:
            alone = _rate(_train(args, Path(tmp) / f"alone{t}", t), MPM_LINE, f"{t} threads alone")
            neighbour = _neighbour()  # runs until the training is done, so the training never runs alone
            try:
                beside = _rate(_train(args, Path(tmp) / f"beside{t}", t), MPM_LINE, f"{t} threads beside the neighbour")
            finally:
                neighbour.terminate()
                neighbour.wait()
            rows.append((t, alone, beside))
    print(f"\n{started}, {os.cpu_count()} cores; {args.steps} MCM steps a run\n")
    print("| torch threads | MCM steps/s alone | beside one busy core | slowdown |")
    print("|---|---|---|---|")
    for t, alone, beside in rows:
        print(f"| {t} | {alone:.2f} | {beside:.2f} | {alone / beside:.1f}x |")


if __name__ == "__main__":
    main()
