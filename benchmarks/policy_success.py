"""Oracle-instruction success of a trained policy on several tasks, and its instruction following.

    python benchmarks/policy_success.py --checkpoint runs/policy/cpu --tasks Lift Stack_D0 --trials 50

Prints one markdown row per task (success, 95% Wilson interval, trials, demos and training time
from the checkpoint) and the mean end-effector displacement of each single-direction command.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from orchestrator.evaluation import evaluate
from orchestrator.following import follows, instruction_following
from services.policy.inference import PolicyRunner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--tasks", nargs="+", default=["Lift"])
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--sampler", default=None)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--following-seeds", type=int, default=3, help="0 skips the instruction-following check")
    parser.add_argument("--gripper", default="closed", choices=["open", "closed"], help="gripper word of the following check")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    runner = PolicyRunner.from_checkpoint(args.checkpoint)
    meta = runner.meta
    threshold = float(meta.extra.get("motion_threshold", 0.3))
    demos = meta.extra.get("demos", {})
    rows = []
    for task in args.tasks:
        out = args.out or args.checkpoint / "eval"
        s = evaluate(runner, task, args.trials, out, seed=args.seed, sampler=args.sampler, steps=args.steps, threshold=threshold)
        rows.append((task, s))
        print(f"{task}: {s.successes}/{s.trials} ({s.rate:.0%}, 95% CI {s.low:.0%}-{s.high:.0%}) in {s.seconds:.0f} s; {s.csv}")

    cfg = runner.config
    print(f"\noracle-instruction success, checkpoint {meta.checkpoint_id} (preset {cfg.preset}, H={cfg.history}, "
          f"step {meta.step}, trained {meta.train_seconds / 60:.0f} min on {', '.join(meta.tasks)}; "
          f"demos {', '.join(f'{Path(k).name}: {v}' for k, v in demos.items())}), sampler "
          f"{args.sampler or cfg.sampler} {args.steps or cfg.inference_steps} steps, {time.strftime('%Y-%m-%d %H:%M')}")
    print("| task | success | 95% CI | trials | eval time |")
    print("|---|---|---|---|---|")
    for task, s in rows:
        print(f"| {task} | {s.rate:.0%} ({s.successes}/{s.trials}) | {s.low:.0%}-{s.high:.0%} | {s.trials} | {s.seconds / 60:.1f} min |")

    if args.following_seeds:
        task = args.tasks[0]
        moves = instruction_following(runner, task, list(range(200_000, 200_000 + args.following_seeds)), gripper=args.gripper, chunks=2)
        print(f"\ninstruction following on {task} (mean eef displacement over two chunks, gripper {args.gripper}, {args.following_seeds} start states)")
        print("| instruction | dx mm | dy mm | dz mm | follows |")
        print("|---|---|---|---|---|")
        for direction, d in moves.items():
            print(f"| move arm {direction} with gripper {args.gripper} | {1000 * d[0]:+.1f} | {1000 * d[1]:+.1f} | {1000 * d[2]:+.1f} | {'yes' if follows(direction, d) else 'no'} |")


if __name__ == "__main__":
    main()
