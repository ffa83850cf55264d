"""Demonstration collection rate: demos/min and steps/s, serial vs 2 workers, in one run.

    python benchmarks/demo_collection.py [--task Stack_D0] [--n 6] [--cameras agentview,robot0_eye_in_hand]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from services.simulator.demos import CollectConfig, collect


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="Stack_D0")
    parser.add_argument("--n", type=int, default=6)
    parser.add_argument("--cameras", default="agentview,robot0_eye_in_hand")
    parser.add_argument("--image-size", type=int, default=84)
    args = parser.parse_args()
    cameras = tuple(args.cameras.split(","))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            out = Path(tmp) / f"w{workers}.hdf5"
            s = collect(CollectConfig(task=args.task, n=args.n, out=out, workers=workers, cameras=cameras, image_size=args.image_size))
            rows.append((workers, s))
    print(f"task {args.task}, {args.n} demos, cameras {','.join(cameras)} at {args.image_size}x{args.image_size}")
    print("| workers | kept/tried | steps | seconds | demos/min | steps/s |")
    print("|---|---|---|---|---|---|")
    for workers, s in rows:
        print(f"| {workers} | {s.kept}/{s.attempted} | {s.steps} | {s.seconds:.0f} | {60 * s.kept / s.seconds:.1f} | {s.steps / s.seconds:.1f} |")


if __name__ == "__main__":
    main()
