"""Training throughput (samples/s) of the cpu and paper presets on this machine, side by side.

    python benchmarks/policy_train_throughput.py [--data FILE.hdf5] [--steps 20] [--batch-size 64]

Runs the real training step (random shift, DDPM noising, U-Net, AdamW, EMA) through the
workspace, for each preset and each torch thread count, on the same data. Without --data a
synthetic 84x84 robomimic file is written to a temporary folder.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

from services.policy.configuration import preset
from services.policy.training import TrainingWorkspace

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the synthetic data writer of the tests
from support.policy_data import write_synthetic_dataset  # noqa: E402


def measure(name: str, data: Path, out: Path, steps: int, batch: int, threads: int) -> tuple[float, float]:
    """(samples/s of wall time, samples per CPU-second of this process) over `steps` steps.

    The workspace times its loop without the final save; the CPU figure is what the run would
    reach with its cores to itself (this machine is shared, so wall time also holds others' work).
    """
    model, train = preset(name)
    train.batch_size, train.threads, train.checkpoint_every, train.warmup_steps = batch, threads, 10**9, 1
    train.steps = 2  # warm-up run in this process: first-call allocations, oneDNN kernel choice
    TrainingWorkspace(model, train, [data], out / "warm", progress=False).run()
    train.steps = steps
    workspace = TrainingWorkspace(model, train, [data], out / "timed", progress=False)
    start_cpu = time.process_time()
    result = workspace.run()
    cpu = time.process_time() - start_cpu  # includes the final save: a small overestimate
    return result.samples_per_s, steps * batch / cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--paper-steps", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or write_synthetic_dataset(Path(tmp) / "synthetic.hdf5", demos=8, steps=40)
        for threads in args.threads:
            for name, steps in (("cpu", args.steps), ("paper", args.paper_steps)):
                rate, per_cpu = measure(name, data, Path(tmp) / f"{name}_{threads}", steps, args.batch_size, threads)
                rows.append((name, threads, steps, rate, per_cpu))
    print(f"\npolicy training throughput, batch {args.batch_size}, load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M')}, data {'synthetic 84x84' if args.data is None else args.data}")
    print("| preset | torch threads | timed steps | samples/s (wall) | samples per CPU-second |")
    print("|---|---|---|---|---|")
    for name, threads, steps, rate, per_cpu in rows:
        print(f"| {name} | {threads} | {steps} | {rate:.1f} | {per_cpu:.1f} |")
    torch.set_num_threads(1)


if __name__ == "__main__":
    main()
