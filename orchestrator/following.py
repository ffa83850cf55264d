"""Does the policy follow instructions? From fixed start states, each single-direction command
is executed for a chunk or two and the end effector's mean displacement is compared with the
commanded direction (`phoenix eval policy-following`)."""

from __future__ import annotations

import numpy as np

from orchestrator.local import LocalEnvironment, LocalPolicyActor
from phoenix.vocabulary import DIRECTION_AXES, direction_vector, instruction_index
from services.policy.inference import PolicyRunner

SINGLE_DIRECTIONS: tuple[str, ...] = tuple(sorted(DIRECTION_AXES))


def instruction_following(
    runner: PolicyRunner, task: str, seeds: list[int], gripper: str = "open", chunks: int = 1
) -> dict[str, np.ndarray]:
    """Mean end-effector displacement (m) over `chunks` chunks for each single-direction command,
    from the reset states of `seeds` (fixed states: every direction starts from the same ones)."""
    camera = runner.config.image_key.removesuffix("_image")
    env = LocalEnvironment(task, cameras=(camera,), image_size=runner.config.image_size)
    actor = LocalPolicyActor(runner)
    moves: dict[str, list[np.ndarray]] = {d: [] for d in SINGLE_DIRECTIONS}
    try:
        for seed in seeds:
            for direction in SINGLE_DIRECTIONS:
                frame = env.reset(seed)
                actor.reset()
                actor.observe([frame])
                before = frame.proprio[:3].copy()
                index = instruction_index((direction,), gripper)
                for c in range(chunks):
                    outcome = env.step(np.clip(actor.act(index, seed * 100 + c), -1.0, 1.0))
                    actor.observe(outcome.frames)
                    frame = outcome.frames[-1]
                moves[direction].append(frame.proprio[:3] - before)
    finally:
        env.close()
    return {d: np.mean(v, axis=0) for d, v in moves.items()}


def follows(direction: str, displacement: np.ndarray) -> bool:
    """The displacement points the commanded way and that axis dominates the motion."""
    axis, sign = DIRECTION_AXES[direction]
    along = float(np.dot(displacement, np.asarray(direction_vector(instruction_index((direction,), "open")))))
    return along > 0 and abs(displacement[axis]) >= np.abs(displacement).max() - 1e-12 and sign * displacement[axis] > 0
