"""In-process implementations of the loop's interfaces: the simulator's TaskEnv, the policy
runner, an MPM checkpoint, and the scripted expert's look-ahead oracle. Same behaviour as the
HTTP ones in `orchestrator/remote.py`, without the servers."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from orchestrator.rollout import Correction, Frame, StepOutcome
from services.policy.inference import PolicyRunner
from services.simulator.environment import Observation, TaskEnv

if TYPE_CHECKING:
    from services.simulator.correction import FailureRule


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

    def step(self, actions: np.ndarray, render: bool = True) -> StepOutcome:
        """`render=False`: the cameras are skipped and the frames carry the last rendered images
        (for a robot stand-in that renders only the frames the models read)."""
        frames, done, success = [], False, False
        for action in actions:
            # `render` is passed only when off, so wrappers of the TaskEnv that predate it still work.
            obs, _, done, success = self.env.step(action) if render else self.env.step(action, render=False)
            frames.append(_frame(obs))
            if done:
                break
        return StepOutcome(frames, done, success)

    def sim_state(self) -> np.ndarray:
        return self.env.sim_state()

    def oracle_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(sim_state, gripper_command), read together: what a look-ahead starts from."""
        return self.env.sim_state(), self.env.gripper_command()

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

    @property
    def history_length(self) -> int:
        """Frames the policy reads per chunk (the realtime clock renders only those)."""
        return self.runner.config.history

    def reset(self) -> None:
        self.history.reset()

    def observe(self, frames: list[Frame]) -> None:
        for f in frames:
            self.history.push(f.images[self.camera], f.proprio)

    def act(self, instruction: int, seed: int) -> np.ndarray:
        return self.runner.act(self.history, instruction, sampler=self.sampler, steps=self.steps, seed=seed)

    def close(self) -> None:
        pass


def _load_mllm(checkpoint: Path):
    """An MLLM checkpoint of our vocabulary, in eval mode (the MPM's and the MCM's)."""
    from phoenix.mllm.checkpoint import load_mllm
    from phoenix.vocabulary import vocabulary_hash

    mllm = load_mllm(checkpoint, expected_vocabulary_hash=vocabulary_hash())
    mllm.model.eval()
    return mllm


class MPMInstructor:
    """The instruction an MPM checkpoint gives for the current frame of its camera, in this
    process: the paper's motion-conditioned row (MPM + policy, no correction). The checkpoint's
    image transform resizes the frame exactly as its training data was resized."""

    def __init__(self, checkpoint: Path, task_text: str, camera: str | None = None, decoding: str = "scored") -> None:
        """`camera` None: the one the checkpoint learned from (`MLLMMeta.camera`; agentview for
        checkpoints from before it was recorded); the environment must render it."""
        self.mllm = _load_mllm(checkpoint)
        self.task_text, self.decoding = task_text, decoding
        self.camera = camera or self.mllm.camera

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


class ScriptedCorrectorAdapter:
    """The scripted corrector (`services.simulator.correction`) as the loop's Corrector: it judges
    each proposal at the environment's privileged state, with the oracle look-ahead's fix."""

    def __init__(self, env: LocalEnvironment, task: str, threshold: float, variant: str | None = None,
                 rule=None) -> None:
        from services.simulator.correction import FailureRule, ScriptedCorrector

        self.corrector = ScriptedCorrector(task, env.model_xml(), threshold=threshold, variant=variant,
                                           rule=rule or FailureRule())

    def check(self, env, frame: Frame, proposal: int) -> Correction:
        state, command = env.oracle_state()
        v = self.corrector.verdict(state, proposal, gripper_command=command)
        return Correction(failure=v.failure, instruction=v.decided, failure_type=v.failure_type, reflection=v.reflection,
                          goal=v.goal, disagreement=v.disagreement, phase=v.phase, oracle=v.oracle)

    def close(self) -> None:
        self.corrector.close()


class JudgedCorrector:
    """An MCM (or any corrector) whose every verdict is also judged by the scripted corrector at
    the privileged state, for evaluation only: the decision stays the inner corrector's, and
    the tick carries the judge's verdict, disagreement, phase and oracle instruction, so an
    evaluation measures the MCM's recall, fixes and false alarms at the states Phoenix visits."""

    def __init__(self, inner, judge: ScriptedCorrectorAdapter) -> None:
        self.inner, self.judge = inner, judge
        self.mllm = getattr(inner, "mllm", None)  # the run log names the MCM's checkpoint through it

    def check(self, env, frame: Frame, proposal: int) -> Correction:
        from dataclasses import replace

        decision = self.inner.check(env, frame, proposal)
        verdict = self.judge.check(env, frame, proposal)
        return replace(decision, disagreement=verdict.disagreement, phase=verdict.phase, oracle=verdict.oracle,
                       judged=verdict.failure)

    def close(self) -> None:
        self.inner.close()
        self.judge.close()


class DegradedCorrector:
    """A corrector made worse on purpose, to map what an MCM must reach (tolerance): a true
    failure is flagged with probability `recall` and then fixed right with probability
    `accuracy` (else replaced by a wrong instruction); a non-failure raises a false alarm with
    probability `false_alarms` (the proposal replaced by a wrong one). Wrong instructions are
    drawn uniformly among all others, or, with `wrong`, among those that differ from the right
    one by one of its disagreement kinds (`phoenix.failures.disagreement`: e.g.
    missing_axis,opposite,extra_axis, the near misses most of an MCM's wrong fixes are); when
    no instruction differs that way (the right one is the slight adjustment), uniformly."""

    def __init__(self, inner, recall: float, accuracy: float, false_alarms: float, seed: int = 0,
                 wrong: FailureRule | None = None) -> None:
        for name, value in (("recall", recall), ("accuracy", accuracy), ("false_alarms", false_alarms)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        self.inner, self.recall, self.accuracy, self.false_alarms = inner, recall, accuracy, false_alarms
        self.wrong = wrong
        self.rng = np.random.default_rng(seed)

    def _other_than(self, index: int) -> int:
        from phoenix.failures import disagreement
        from phoenix.vocabulary import VOCABULARY_SIZE

        if self.wrong is not None:
            near = [i for i in range(VOCABULARY_SIZE) if i != index and self.wrong.is_failure(disagreement(i, index))]
            if near:
                return near[int(self.rng.integers(len(near)))]
        pick = int(self.rng.integers(VOCABULARY_SIZE - 1))
        return pick + int(pick >= index)

    def check(self, env, frame: Frame, proposal: int) -> Correction:
        truth = self.inner.check(env, frame, proposal)
        if truth.failure:
            if self.rng.random() >= self.recall:
                return replace(truth, failure=False, instruction=proposal)
            if self.rng.random() >= self.accuracy:
                return replace(truth, instruction=self._other_than(truth.instruction))
            return truth
        if self.rng.random() < self.false_alarms:
            return replace(truth, failure=True, instruction=self._other_than(proposal), failure_type="false_alarm")
        return truth

    def close(self) -> None:
        self.inner.close()


def expert_phase(env: LocalEnvironment, task: str) -> str:
    """The scripted expert's phase at the environment's state ('none' without an expert)."""
    from services.simulator.experts import EXPERT_TASKS, make_expert

    if task not in EXPERT_TASKS:
        return "none"
    return make_expert(task).phase(env.env.privileged()).name


def checkpoint_camera(checkpoint: Path) -> str:
    """The camera an MPM or MCM checkpoint learned from (`MLLMMeta.camera`), without loading it."""
    from phoenix.mllm.checkpoint import MLLMMeta, learned_camera, resolve_model_dir

    return learned_camera(MLLMMeta.load(resolve_model_dir(checkpoint)))


class MCMCorrector:
    """An MCM checkpoint in this process as the loop's Corrector (Algorithm 1's dual process):
    turn 1 on every proposal, turn 2 on a failure. It sees only the frame, the task text and
    the proposal, as the MCM server does."""

    def __init__(self, checkpoint: Path, task_text: str, camera: str | None = None, decoding: str = "scored",
                 threshold: float | None = None, fix_threshold: float | None = None) -> None:
        """`camera` None: the one the checkpoint learned from (`MLLMMeta.camera`); `threshold` None:
        the checkpoint's failure threshold (`phoenix eval mcm --calibrate`, else 0.5).
        `fix_threshold`: intervene only when turn 2's probability of its instruction (scored:
        renormalised over the vocabulary) reaches it; below, the proposal stands as if no failure
        had been flagged (counted in `abstained`): fewer fixes, more of them right
        (benchmarks/mcm_fix_confidence.py measures the trade)."""
        from phoenix.mllm.correction import failure_threshold, history_length
        from orchestrator.recent import RecentInstructions

        self.mllm = _load_mllm(checkpoint)
        self.task_text, self.decoding = task_text, decoding
        self.threshold = failure_threshold(self.mllm) if threshold is None else threshold
        self.camera = camera or self.mllm.camera
        self.recent = RecentInstructions(history_length(self.mllm))  # what its question carries
        self.fix_threshold, self.abstained = fix_threshold, 0

    def check(self, env, frame: Frame, proposal: int) -> Correction:
        from phoenix.failures import read_failure_type
        from phoenix.mllm.correction import correct

        r = correct(self.mllm, frame.images[self.camera], self.task_text, proposal, self.decoding, threshold=self.threshold,
                    previous=self.recent.before(frame.step))
        if r.failure and self.fix_threshold is not None and (r.turn2.score or 0.0) < self.fix_threshold:
            self.abstained += 1
            self.recent.ran(proposal)
            return Correction(failure=False, instruction=proposal)
        self.recent.ran(r.instruction)  # what the loop runs (rollout.decide)
        return Correction(failure=r.failure, instruction=r.instruction, reflection=r.reflection, goal=r.goal,
                          failure_type=read_failure_type(r.reflection or "") if r.failure else None)

    def close(self) -> None:
        pass
