"""In-process implementations of the loop's interfaces: the simulator's TaskEnv, the policy
runner, an MPM checkpoint, and the scripted expert's look-ahead oracle. Same behaviour as the
HTTP ones in `orchestrator/remote.py`, without the servers."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from orchestrator.rollout import Frame, StepOutcome
from services.policy.inference import PolicyRunner
from services.simulator.environment import Observation, TaskEnv


def _frame(obs: Observation) -> Frame:
    return Frame(images=obs.images, proprio=obs.proprio, step=obs.step)


class LocalEnvironment:
    """A TaskEnv in this process. `seed` seeds its construction: robosuite draws some object
    sizes (Lift's cube, for one) when the model is built, not at reset, so two environments
    give the same episode for a reset seed only when they were built from the same seed."""

    def __init__(self, task: str, *, variant: str | None = None, cameras: tuple[str, ...] = ("agentview",),
                 image_size: int = 84, seed: int | None = None) -> None:
        self.env = TaskEnv(task, variant=variant, cameras=cameras, image_size=image_size, seed=seed)
        self.horizon = self.env.horizon
        self.task_text = self.env.spec.text(variant)

    def reset(self, seed: int) -> Frame:
        return _frame(self.env.reset(seed))

    def step(self, actions: np.ndarray) -> StepOutcome:
        frames, done, success = [], False, False
        for action in actions:
            obs, _, done, success = self.env.step(action)
            frames.append(_frame(obs))
            if done:
                break
        return StepOutcome(frames, done, success)

    def sim_state(self) -> np.ndarray:
        return self.env.sim_state()

    def model_xml(self) -> str:
        return self.env.model_xml()

    def close(self) -> None:
        self.env.close()


class LocalPolicyActor:
    """The policy runner with its own H-frame history."""

    def __init__(self, runner: PolicyRunner, *, sampler: str | None = None, steps: int | None = None) -> None:
        self.runner, self.sampler, self.steps = runner, sampler, steps
        self.camera = runner.config.image_key.removesuffix("_image")
        self.history = runner.new_history()

    def reset(self) -> None:
        self.history.reset()

    def observe(self, frames: list[Frame]) -> None:
        for f in frames:
            self.history.push(f.images[self.camera], f.proprio)

    def act(self, instruction: int, seed: int) -> np.ndarray:
        return self.runner.act(self.history, instruction, sampler=self.sampler, steps=self.steps, seed=seed)

    def close(self) -> None:
        pass


class MPMInstructor:
    """The instruction an MPM checkpoint gives for the current agentview frame, in this process:
    the paper's motion-conditioned row (MPM + policy, no correction). The checkpoint's image
    transform resizes the frame exactly as its training data was resized."""

    def __init__(self, checkpoint: Path, task_text: str, camera: str = "agentview", decoding: str = "scored") -> None:
        from phoenix.mllm.checkpoint import load_mllm
        from phoenix.vocabulary import vocabulary_hash

        self.mllm = load_mllm(checkpoint, expected_vocabulary_hash=vocabulary_hash())
        self.mllm.model.eval()
        self.task_text, self.camera, self.decoding = task_text, camera, decoding

    def next_instruction(self, env, frame: Frame) -> int:
        from phoenix.mllm.motion import predict_motion

        return predict_motion(self.mllm, frame.images[self.camera], self.task_text, self.decoding).index

    def close(self) -> None:
        pass


def oracle_instructor(env: LocalEnvironment, task: str, threshold: float, variant: str | None = None):
    """The scripted expert's own next motion from the current state (`LookaheadOracle`, which
    says why a look-ahead), in a camera-less shadow of `env`'s exact model."""
    from services.simulator.oracle import LookaheadOracle

    return LookaheadOracle(task, env.model_xml(), threshold, variant=variant)
