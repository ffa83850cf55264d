"""Policy rollouts with oracle instructions (the paper's "Human Intervention (Oracle)" row) or
with an MPM checkpoint's instructions (its motion-conditioned row, no correction).

Every instruction tick (4 control steps) the oracle instruction is the annotation of what the
scripted expert would do next from the *current* state, by simulated look-ahead in a shadow
environment (`services.simulator.oracle.LookaheadOracle`, which says why a look-ahead).
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from phoenix.vocabulary import DIRECTION_AXES, VOCABULARY, direction_vector, instruction_index
from services.policy.inference import PolicyRunner
from services.simulator.oracle import LookaheadOracle


@dataclass
class TrialResult:
    trial: int
    seed: int
    success: bool
    steps: int
    ticks: int
    seconds: float
    instructions: str = ""  # the tick instructions, as indices joined by spaces


@dataclass
class EvalSummary:
    task: str
    instructions: str  # oracle | mpm
    trials: int
    successes: int
    rate: float
    low: float  # 95% Wilson interval
    high: float
    seconds: float
    csv: Path | None = None
    videos: dict[str, Path] = field(default_factory=dict)
    results: list[TrialResult] = field(default_factory=list)


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval (well-behaved at 0% and 100%, unlike the normal one)."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


class MPMInstructor:
    """The instruction a motion prediction module checkpoint gives for the current agentview
    image: the paper's motion-conditioned row (MPM + policy, no correction).

    The checkpoint runs in this process through the shared MLLM library; its image transform
    resizes the simulator's frame exactly as the MPM's training data was resized.
    """

    def __init__(self, checkpoint: Path, task_text: str, camera: str = "agentview", decoding: str = "scored") -> None:
        from phoenix.mllm.checkpoint import load_mllm
        from phoenix.vocabulary import vocabulary_hash

        self.mllm = load_mllm(checkpoint, expected_vocabulary_hash=vocabulary_hash())
        self.mllm.model.eval()
        self.task_text, self.camera, self.decoding = task_text, camera, decoding

    def next_instruction(self, env, obs) -> int:
        from phoenix.mllm.motion import predict_motion

        return predict_motion(self.mllm, obs.images[self.camera], self.task_text, self.decoding).index

    def close(self) -> None:
        pass


def _label(frame: np.ndarray, text: str, scale: int = 3) -> np.ndarray:
    """Upscale a frame (nearest) and print the instruction under it, for the videos."""
    from PIL import Image, ImageDraw

    big = Image.fromarray(frame).resize((frame.shape[1] * scale, frame.shape[0] * scale), Image.NEAREST)
    canvas = Image.new("RGB", (big.width, big.height + 28), (0, 0, 0))
    canvas.paste(big, (0, 0))
    draw = ImageDraw.Draw(canvas)
    short = text.replace("I need to ", "").rstrip(".")
    draw.text((4, big.height + 2), short[:48], fill=(255, 255, 255))
    draw.text((4, big.height + 14), short[48:96], fill=(255, 255, 255))
    return np.asarray(canvas)


def write_video(frames: list[np.ndarray], path: Path, fps: int = 20) -> Path:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps, codec="libx264", macro_block_size=4, quality=7)
    return path


def run_trial(
    runner: PolicyRunner,
    env,
    instructor,
    seed: int,
    *,
    sampler: str | None = None,
    steps: int | None = None,
    record: bool = False,
    max_steps: int | None = None,
) -> tuple[TrialResult, list[np.ndarray]]:
    camera = runner.config.image_key.removesuffix("_image")
    start = time.perf_counter()
    obs = env.reset(seed)
    history = runner.new_history()
    history.push(obs.images[camera], obs.proprio)
    frames: list[np.ndarray] = []
    ticks, success, done, instructions = 0, False, False, []
    limit = min(env.horizon, max_steps or env.horizon)
    while not done and env.step_count < limit:
        index = instructor.next_instruction(env, obs)
        instructions.append(index)
        chunk = runner.act(history, index, sampler=sampler, steps=steps, seed=seed * 10_000 + ticks)
        ticks += 1
        for action in chunk:
            if record:
                frames.append(_label(obs.images[camera], VOCABULARY[index]))
            obs, _, done, success = env.step(np.clip(action, -1.0, 1.0))
            history.push(obs.images[camera], obs.proprio)
            if done or env.step_count >= limit:
                break
    if record:
        frames.append(_label(obs.images[camera], "success" if success else "failure"))
    result = TrialResult(
        trial=0, seed=seed, success=bool(success), steps=env.step_count, ticks=ticks,
        seconds=time.perf_counter() - start, instructions=" ".join(map(str, instructions)),
    )
    return result, frames


def evaluate(
    runner: PolicyRunner,
    task: str,
    trials: int,
    out: Path,
    *,
    seed: int = 100_000,
    sampler: str | None = None,
    steps: int | None = None,
    video: str = "mp4",
    threshold: float = 0.3,
    max_steps: int | None = None,
    progress: bool = True,
    mpm: Path | None = None,
    mpm_decoding: str = "scored",
    variant: str | None = None,
) -> EvalSummary:
    """`trials` episodes from seeds seed, seed+1, ...; CSV and one success/failure video in `out`.

    Instructions come from the scripted expert's look-ahead (oracle), or from the MPM
    checkpoint `mpm` when given. The default seeds start at 100000, far from the demo
    collector's 0, 1, 2, ... so the evaluated initial states are not the training ones.
    `max_steps` cuts episodes short of the task's horizon (quick checks only: a cut episode
    counts as a failure).
    """
    from tqdm import tqdm

    from services.simulator.environment import TaskEnv

    cfg = runner.config
    camera = cfg.image_key.removesuffix("_image")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = TaskEnv(task, variant=variant, cameras=(camera,), image_size=cfg.image_size)
    if mpm is not None:
        instructor = MPMInstructor(mpm, env.spec.text(env.variant), camera, mpm_decoding)
    else:
        instructor = LookaheadOracle(task, env.model_xml(), threshold, variant=variant)
    label = f"{task}-{variant}" if variant else task  # names the output files
    summary = EvalSummary(
        task=label, instructions="mpm" if mpm is not None else "oracle",
        trials=trials, successes=0, rate=0.0, low=0.0, high=1.0, seconds=0.0,
    )
    start = time.perf_counter()
    try:
        with tqdm(total=trials, desc=f"eval {task}", unit="trial", disable=not progress) as bar:
            for i in range(trials):
                need = {"success", "failure"} - set(summary.videos)
                result, frames = run_trial(
                    runner, env, instructor, seed + i, sampler=sampler, steps=steps, record=bool(need), max_steps=max_steps
                )
                result.trial = i
                summary.results.append(result)
                summary.successes += int(result.success)
                kind = "success" if result.success else "failure"
                if kind in need and frames:
                    name = f"{label}_{summary.instructions}_{kind}_seed{result.seed}.{video}"
                    summary.videos[kind] = write_video(frames, out / name)
                bar.update(1)
                bar.set_postfix(success=f"{summary.successes}/{i + 1}")
    finally:
        env.close()
        instructor.close()
    summary.seconds = time.perf_counter() - start
    done = len(summary.results)
    summary.trials = done
    summary.rate = summary.successes / done if done else 0.0
    summary.low, summary.high = wilson_interval(summary.successes, done)
    summary.csv = out / f"{label}_{summary.instructions}_trials.csv"
    with summary.csv.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(asdict(summary.results[0]).keys()) if summary.results else ["trial"])
        writer.writeheader()
        for r in summary.results:
            writer.writerow(asdict(r))
    return summary


# -- instruction following -----------------------------------------------------------------------
SINGLE_DIRECTIONS: tuple[str, ...] = tuple(sorted(DIRECTION_AXES))


def instruction_following(
    runner: PolicyRunner, task: str, seeds: list[int], gripper: str = "open", chunks: int = 1
) -> dict[str, np.ndarray]:
    """Mean end-effector displacement (m) over `chunks` chunks for each single-direction command,
    from the reset states of `seeds` (fixed states: every direction starts from the same ones)."""
    from services.simulator.environment import TaskEnv

    camera = runner.config.image_key.removesuffix("_image")
    env = TaskEnv(task, cameras=(camera,), image_size=runner.config.image_size)
    moves: dict[str, list[np.ndarray]] = {d: [] for d in SINGLE_DIRECTIONS}
    try:
        for seed in seeds:
            for direction in SINGLE_DIRECTIONS:
                obs = env.reset(seed)
                history = runner.new_history()
                history.push(obs.images[camera], obs.proprio)
                before = obs.eef_pos.copy()
                index = instruction_index((direction,), gripper)
                for c in range(chunks):
                    for action in runner.act(history, index, seed=seed * 100 + c):
                        obs, *_ = env.step(np.clip(action, -1.0, 1.0))
                        history.push(obs.images[camera], obs.proprio)
                moves[direction].append(obs.eef_pos - before)
    finally:
        env.close()
    return {d: np.mean(v, axis=0) for d, v in moves.items()}


def follows(direction: str, displacement: np.ndarray) -> bool:
    """The displacement points the commanded way and that axis dominates the motion."""
    axis, sign = DIRECTION_AXES[direction]
    along = float(np.dot(displacement, np.asarray(direction_vector(instruction_index((direction,), "open")))))
    return along > 0 and abs(displacement[axis]) >= np.abs(displacement).max() - 1e-12 and sign * displacement[axis] > 0
