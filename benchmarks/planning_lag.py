"""The realtime clock's planning lag, without the wall clock: stepped episodes in which every tick
is planned on the frame `lag` steps before the running chunk ends, as the realtime clock with
`--plan-lead lag` plans it, next to lag 0 (the stepped clock) on the same seeds.

    python benchmarks/planning_lag.py --policy cache/demo/policy_cpu_Stack_D0_200demos_6000steps \\
        --mpm cache/demo/mpm_cpu_Stack_D0_200demos_every_step/model --task Stack_D0 --seed 100003 --seeds 5 --lags 0,1,2

The policy's history, the MPM's frame and (with --mcm) the MCM's frame all stop `lag` steps
before the chunk ends; the frames after it reach the policy at the next tick, in order, as in
the realtime clock. Nothing is late and every frame is rendered, so a drop in success against
lag 0 is the lag's alone (the realtime rows of docs/benchmarks.md mix it with lateness). The
oracle reads the live privileged state, as it does in realtime (a step or two fresher than the
frame). Deterministic: seeded policy sampler, scored MPM and MCM decoding.
"""

from __future__ import annotations

import argparse
from pathlib import Path


class LaggedActor:
    """Holds the newest `lag` frames back from the policy; `plan_frame` is the newest it got."""

    def __init__(self, inner, lag: int) -> None:
        self.inner, self.lag = inner, lag
        self.held: list = []
        self.plan_frame = None

    def reset(self) -> None:
        self.inner.reset()
        self.held, self.plan_frame = [], None

    def observe(self, frames: list) -> None:
        if self.plan_frame is None:  # the reset frame: the first tick plans on it, as in realtime
            self.inner.observe(frames)
            self.plan_frame = frames[-1]
            return
        frames = self.held + list(frames)
        cut = max(0, len(frames) - self.lag)
        if cut:
            self.inner.observe(frames[:cut])
            self.plan_frame = frames[cut - 1]
        self.held = frames[cut:]

    def act(self, instruction: int, seed: int):
        return self.inner.act(instruction, seed)

    def close(self) -> None:
        self.inner.close()


class OnPlanFrame:
    """An instructor or corrector that is shown the lagged actor's plan frame instead of the newest."""

    def __init__(self, inner, actor: LaggedActor) -> None:
        self.inner, self.actor = inner, actor
        self.mllm = getattr(inner, "mllm", None)

    def next_instruction(self, env, frame):
        return self.inner.next_instruction(env, self.actor.plan_frame or frame)

    def check(self, env, frame, proposal: int):
        return self.inner.check(env, self.actor.plan_frame or frame, proposal)

    def close(self) -> None:
        self.inner.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", type=Path, required=True)
    parser.add_argument("--mpm", type=Path, default=None, help="MPM model directory (else oracle instructions)")
    parser.add_argument("--mcm", type=Path, default=None, help="MCM model directory: Phoenix")
    parser.add_argument("--task", default="Stack_D0")
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--lags", default="0,1,2", help="steps, comma-separated (0: the stepped clock)")
    parser.add_argument("--max-steps", type=int, default=250)
    parser.add_argument("--live-instructions", action="store_true",
                        help="lag only the policy: the MPM (and MCM) see the newest frame (which of the two the lag hurts)")
    args = parser.parse_args()
    lags = [int(x) for x in args.lags.split(",")]
    if any(lag < 0 or lag > 3 for lag in lags):
        parser.error("--lags: each from 0 to 3 (a 4-step chunk)")

    import torch

    from orchestrator.local import LocalEnvironment, LocalPolicyActor, MCMCorrector, MPMInstructor, checkpoint_camera, oracle_instructor
    from orchestrator.rollout import run_episode
    from services.policy.inference import PolicyRunner

    torch.set_num_threads(1)
    runner = PolicyRunner.from_checkpoint(args.policy)
    camera = runner.config.image_key.removesuffix("_image")
    cameras = tuple(dict.fromkeys((camera, *((checkpoint_camera(args.mpm),) if args.mpm else ()),
                                    *((checkpoint_camera(args.mcm),) if args.mcm else ()))))
    env = LocalEnvironment(args.task, cameras=cameras, image_size=runner.config.image_size, seed=args.seed)
    if args.mpm is not None:
        instructor = MPMInstructor(args.mpm, env.task_text)
    else:
        instructor = oracle_instructor(env, args.task, float(runner.meta.extra.get("motion_threshold", 0.3)))
    corrector = MCMCorrector(args.mcm, env.task_text) if args.mcm else None
    seeds = [args.seed + i for i in range(args.seeds)]
    name = "Phoenix (MPM + MCM)" if args.mcm else ("MPM" if args.mpm else "oracle")
    lagged_part = "the policy only" if args.live_instructions or args.mpm is None else "the policy and the models"
    print(f"{args.task}, {name} instructions, seeds {seeds[0]}..{seeds[-1]}, max {args.max_steps} steps, lag on {lagged_part}")
    print("| planning lag (steps) | success | median steps of successes | per seed |")
    print("|---|---|---|---|")
    try:
        for lag in lags:
            actor = LaggedActor(LocalPolicyActor(runner), lag)
            lag_models = args.mpm is not None and not args.live_instructions  # the oracle reads live state
            lagged = OnPlanFrame(instructor, actor) if lag_models else instructor
            check = (OnPlanFrame(corrector, actor) if lag_models else corrector) if corrector else None
            episodes = [run_episode(env, lagged, actor, s, corrector=check, max_steps=args.max_steps) for s in seeds]
            wins = sorted(e.steps for e in episodes if e.success)
            median = wins[len(wins) // 2] if wins else "-"
            per_seed = " ".join("1" if e.success else "0" for e in episodes)
            print(f"| {lag} | {len(wins)}/{len(episodes)} | {median} | {per_seed} |", flush=True)
    finally:
        env.close()


if __name__ == "__main__":
    main()
