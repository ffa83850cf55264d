"""The realtime clock against a robot stand-in: the share of ticks on time per control rate, and
success next to the stepped clock on the same seeds.

    python benchmarks/realtime_rate.py --policy cache/demo/policy_cpu_Stack_D0_200demos_6000steps \\
        --mpm cache/demo/mpm_cpu_Stack_D0_200demos_every_step/model --task Stack_D0 --seeds 5 --rates 5,10,15,20

(`--instructions oracle` instead of `--mpm`: the scripted expert's look-ahead, no MPM.)

The stand-in is the in-process simulator rendering the policy's camera at every step, as a
robot sends a frame per step. That is what it costs: one step (physics plus an 84x84 render,
llvmpipe here) took about 46 ms on this 2-core machine, so a 20 Hz period (50 ms) leaves
almost nothing for the models' thread, and a step slower than the period can never be on time.
The run measures env.step per step in the same run (both clocks) and prints it beside the
table. Every rate runs the same seeds; the stepped column is the same episodes with the
simulator waiting for the models. A tick is on time when its chunk was ready when the chunk
before ran out and none of its steps started half a period late (orchestrator/realtime.py);
the last line is the highest rate that keeps at least 95% of ticks on time.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np


class TimedEnv:
    """The environment, timing every env.step (seconds per executed step)."""

    def __init__(self, env) -> None:
        self._inner, self.per_step = env, []

    def step(self, actions: np.ndarray, render: bool = True):
        t = time.perf_counter()
        outcome = self._inner.step(actions, render=render)
        n = max(1, len(outcome.frames))
        self.per_step.extend([(time.perf_counter() - t) / n] * n)
        return outcome

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


def _ms(values: list[float]) -> str:
    if not values:
        return "-"
    return f"{1e3 * statistics.mean(values):.1f} / {1e3 * float(np.percentile(values, 95)):.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", type=Path, required=True, help="policy checkpoint directory")
    parser.add_argument("--mpm", type=Path, default=None, help="MPM model directory (instructions from the MPM)")
    parser.add_argument("--instructions", choices=("mpm", "oracle"), default=None,
                        help="default: mpm with --mpm, else oracle")
    parser.add_argument("--task", default="Stack_D0")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--seed", type=int, default=100_000, help="first seed")
    parser.add_argument("--rates", default="5,10,15,20", help="control rates (Hz), comma-separated")
    parser.add_argument("--late", choices=("hold", "tail"), default="hold")
    parser.add_argument("--mcm", type=Path, default=None, help="MCM model directory: Phoenix (the MCM checks every tick)")
    parser.add_argument("--render", choices=("all", "needed"), default="all",
                        help="the stand-in renders every step, or only the frames the next plan reads")
    parser.add_argument("--plan-lead", type=int, default=2,
                        help="periods the next tick is planned before the running chunk runs out (4: the whole chunk)")
    parser.add_argument("--max-steps", type=int, default=None, help="cut episodes here (smoke tests)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for the models")
    args = parser.parse_args()
    instructions = args.instructions or ("mpm" if args.mpm else "oracle")
    if instructions == "mpm" and args.mpm is None:
        parser.error("--instructions mpm needs --mpm DIR")
    rates = [float(r) for r in args.rates.split(",")]

    import torch

    from orchestrator.local import LocalEnvironment, LocalPolicyActor, MCMCorrector, MPMInstructor, checkpoint_camera, oracle_instructor
    from orchestrator.realtime import run_episode_realtime
    from orchestrator.rollout import run_episode
    from services.policy.inference import PolicyRunner

    torch.set_num_threads(args.threads)
    runner = PolicyRunner.from_checkpoint(args.policy)
    camera = runner.config.image_key.removesuffix("_image")
    cameras = tuple(dict.fromkeys((camera, *((checkpoint_camera(args.mpm),) if args.mpm else ()),
                                    *((checkpoint_camera(args.mcm),) if args.mcm else ()))))
    local = LocalEnvironment(args.task, cameras=cameras, image_size=runner.config.image_size, seed=args.seed)
    env = TimedEnv(local)
    if instructions == "mpm":
        instructor = MPMInstructor(args.mpm, local.task_text)
    else:
        instructor = oracle_instructor(local, args.task, float(runner.meta.extra.get("motion_threshold", 0.3)))
    actor = LocalPolicyActor(runner)
    corrector = MCMCorrector(args.mcm, local.task_text) if args.mcm else None
    seeds = [args.seed + i for i in range(args.seeds)]
    rows = []
    try:
        env.per_step = []
        stepped = [run_episode(env, instructor, actor, s, max_steps=args.max_steps, corrector=corrector) for s in seeds]
        stepped_step = list(env.per_step)
        plan_ms = [t.latency["instructor"] + t.latency["actor"] + t.latency.get("corrector", 0.0) for e in stepped for t in e.ticks]
        for rate in rates:
            env.per_step = []
            started = time.perf_counter()
            episodes = [run_episode_realtime(env, instructor, actor, s, rate_hz=rate, late=args.late,
                                             max_steps=args.max_steps, lead=args.plan_lead, render=args.render,
                                             corrector=corrector)
                        for s in seeds]
            ticks = sum(len(e.ticks) for e in episodes)
            late = sum(e.late_ticks for e in episodes)
            rows.append(dict(rate=rate, on_time=1 - late / ticks if ticks else 1.0, late=late, ticks=ticks,
                             held=sum(e.held_steps + e.tail_steps for e in episodes),
                             behind=sum(e.behind_steps for e in episodes), steps=sum(e.steps for e in episodes),
                             success=sum(e.success for e in episodes), step=list(env.per_step),
                             seconds=time.perf_counter() - started))
    finally:
        local.close()
        instructor.close()
    n = len(seeds)
    stepped_success = sum(e.success for e in stepped)
    print(f"{args.task}, {instructions} instructions{' + MCM (Phoenix)' if args.mcm else ''}, seeds {seeds[0]}..{seeds[-1]}, late={args.late}, plan lead={args.plan_lead}, render={args.render}, "
          f"max_steps={args.max_steps or 'horizon'}, torch threads {args.threads}")
    models = f"; models per tick (instructor + policy, stepped) median {statistics.median(plan_ms):.1f} ms" if plan_ms else ""
    size = f"{runner.config.image_size}x{runner.config.image_size}"
    rendered = "every step" if args.render == "all" else "only the frames the next plan reads (realtime rows)"
    print(f"stand-in: in-process simulator, {', '.join(cameras)} {size} rendered {rendered}; the stepped clock renders "
          f"every step: env.step per step (mean / p95 ms) stepped {_ms(stepped_step)}{models}")
    print("| rate (Hz) | period (ms) | ticks on time | late ticks | substituted steps | behind steps | "
          "env.step ms/step (mean / p95) | realtime success | stepped success | wall (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['rate']:g} | {1e3 / r['rate']:.0f} | {r['on_time']:.1%} | {r['late']}/{r['ticks']} | "
              f"{r['held']}/{r['steps']} | {r['behind']} | {_ms(r['step'])} | {r['success']}/{n} | "
              f"{stepped_success}/{n} | {r['seconds']:.0f} |")
    fine = [r["rate"] for r in rows if r["on_time"] >= 0.95]
    print(f"highest rate with >= 95% of ticks on time: {max(fine):g} Hz" if fine else
          "no rate kept 95% of ticks on time")


if __name__ == "__main__":
    main()
