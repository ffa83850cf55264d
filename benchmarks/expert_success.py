"""Success rate of the scripted experts, from reset or taking over after random actions.

    python benchmarks/expert_success.py --tasks all --seeds 50
    python benchmarks/expert_success.py --tasks Stack_D0,Lift --seeds 10 --takeover
    python benchmarks/expert_success.py --tasks Coffee_D0 --variant position --seeds 50

Each episode runs on `TaskEnv(task, cameras=())` from `reset(seed)` for seeds 0..N-1 and stops
at the task's own success check or at its horizon. With --takeover, every episode first plays
40-80 uniformly random actions (seeded by the episode's seed) and then hands over to the expert,
within the same horizon counted from the handover. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from services.simulator.environment import TaskEnv  # noqa: E402
from services.simulator.experts import EXPERT_TASKS, make_expert  # noqa: E402

import robosuite  # noqa: E402, F401  (imported first: it sets up the logger silenced below)

logging.getLogger("robosuite_logs").setLevel(logging.ERROR)  # per-env controller warnings


@dataclass
class TaskResult:
    task: str
    episodes: int = 0
    successes: int = 0
    steps_to_success: list[int] = field(default_factory=list)
    failures: list[tuple[int, str]] = field(default_factory=list)  # (seed, phase at the end)
    wall_s: float = 0.0

    @property
    def rate(self) -> float:
        return self.successes / max(self.episodes, 1)


def run_episode(env: TaskEnv, task: str, seed: int, takeover: bool) -> tuple[bool, int, str]:
    """One episode; returns (success, expert steps taken, the expert's phase at the end)."""
    expert = make_expert(task)
    env.reset(seed)
    if takeover:
        rng = np.random.default_rng(10_000 + seed)
        for _ in range(int(rng.integers(40, 81))):
            env.step(rng.uniform(-1.0, 1.0, 7))
        if env.success():  # the random actions did it by chance: count the expert's 0 steps
            return True, 0, "done"
    for t in range(1, env.horizon + 1):
        _, _, _, success = env.step(expert.act(env.privileged()))
        if success:
            return True, t, "done"
    return False, env.horizon, expert.phase(env.privileged()).name


def benchmark(tasks: list[str], seeds: int, takeover: bool, variant: str | None = None) -> list[TaskResult]:
    results = []
    for task in tasks:
        result = TaskResult(f"{task} --variant {variant}" if variant else task)
        start = time.perf_counter()
        env = TaskEnv(task, variant=variant, cameras=())
        for seed in tqdm(range(seeds), desc=task, leave=False):
            success, steps, phase = run_episode(env, task, seed, takeover)
            result.episodes += 1
            if success:
                result.successes += 1
                result.steps_to_success.append(steps)
            else:
                result.failures.append((seed, phase))
        env.close()
        result.wall_s = time.perf_counter() - start
        results.append(result)
        tqdm.write(f"{task}: {result.successes}/{result.episodes} in {result.wall_s:.0f} s", file=sys.stderr)
    return results


def table(results: list[TaskResult], takeover: bool) -> str:
    mode = "takeover after 40-80 random actions" if takeover else "from reset"
    lines = [
        f"Scripted experts, {mode}:",
        "",
        "| task | successes | success rate | mean steps to success | wall time (s) |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        steps = f"{np.mean(r.steps_to_success):.1f}" if r.steps_to_success else "-"
        lines.append(f"| {r.task} | {r.successes}/{r.episodes} | {100 * r.rate:.0f}% | {steps} | {r.wall_s:.0f} |")
    failed = [r for r in results if r.failures]
    if failed:
        lines += ["", "Failures (seed: phase at the horizon):"]
        for r in failed:
            counts = Counter(phase for _, phase in r.failures)
            seeds = ", ".join(f"{s}:{p}" for s, p in r.failures)
            lines.append(f"- {r.task}: {dict(counts)} -- {seeds}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="all", help=f"'all' or a comma list of: {', '.join(EXPERT_TASKS)}")
    parser.add_argument("--seeds", type=int, default=50, help="episodes per task: seeds 0..N-1")
    parser.add_argument("--takeover", action="store_true", help="random actions first, then the expert")
    parser.add_argument("--variant", default=None, help="a disruption variant every listed task has (e.g. color)")
    args = parser.parse_args(argv)
    tasks = list(EXPERT_TASKS) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in EXPERT_TASKS]
    if unknown:
        parser.error(f"unknown task(s) {unknown}; known: {', '.join(EXPERT_TASKS)}")
    if args.variant:
        from services.simulator.tasks import get_task

        missing = [t for t in tasks if args.variant not in get_task(t).variants]
        if missing:
            parser.error(f"task(s) {missing} have no variant {args.variant!r}")
    print(table(benchmark(tasks, args.seeds, args.takeover, args.variant), args.takeover))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
