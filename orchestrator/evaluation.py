"""Evaluation: trials of the episode loop (`orchestrator/rollout.py`) from fixed seeds, their
success rate with a 95% Wilson interval, a per-trial CSV and one success and one failure video.

Instructions come from the oracle (the paper's "Human Intervention (Oracle)" row: every tick,
the annotation of what the scripted expert would do next from the *current* state, by look-ahead
in a shadow environment, `services.simulator.oracle.LookaheadOracle`) or from an MPM checkpoint
(its motion-conditioned row, no correction).
"""

from __future__ import annotations

import contextlib
import csv
import functools
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from orchestrator.rollout import Episode, run_episode
from phoenix.vocabulary import VOCABULARY
from services.policy.inference import PolicyRunner

if TYPE_CHECKING:
    from services.simulator.correction import FailureRule


@dataclass
class TrialResult:
    trial: int
    seed: int
    success: bool
    steps: int
    ticks: int
    seconds: float
    instructions: str = ""  # the decided instruction of every tick, as indices joined by spaces
    proposals: str = ""  # the instructor's proposal of every tick (differs where a corrector stepped in)
    corrections: int = 0  # ticks whose proposal the corrector replaced
    end_phase: str = ""  # the scripted expert's phase at the episode's last state (where it was lost)
    # The realtime clock only (left out of a stepped run's CSV): see orchestrator/realtime.py.
    late_ticks: int = 0  # ticks whose chunk missed its deadline or fell behind the clock
    held_steps: int = 0  # steps that held still while a chunk was late
    tail_steps: int = 0  # steps that repeated the previous chunk's last action while a chunk was late
    behind_steps: int = 0  # steps that started half a period or more late


REALTIME_FIELDS = ("late_ticks", "held_steps", "tail_steps", "behind_steps")


@dataclass(frozen=True)
class CorrectorSpec:
    """A corrector for an evaluation: the scripted one (its failure rule), optionally degraded
    (recall, accuracy, false-alarm rate: see `orchestrator.local.DegradedCorrector`)."""

    kind: str = "scripted"
    rule: str = "all"  # FailureRule.parse text
    recall: float = 1.0
    accuracy: float = 1.0
    false_alarms: float = 0.0
    wrong: str = "uniform"  # how wrong fixes are drawn: uniform, or a FailureRule text of disagreement kinds

    @property
    def degraded(self) -> bool:
        return (self.recall, self.accuracy, self.false_alarms) != (1.0, 1.0, 0.0)

    @property
    def wrong_rule(self) -> FailureRule | None:
        """None: uniform wrong fixes; else the disagreement kinds they are drawn by (ValueError if unknown)."""
        from services.simulator.correction import FailureRule

        if self.wrong == "uniform":
            return None
        rule = FailureRule.parse(self.wrong)
        if not rule.kinds:
            raise ValueError("no disagreement kind given")
        return rule

    @property
    def label(self) -> str:
        text = f"{self.kind}-{self.rule.replace(',', '+')}"
        if self.degraded:
            text += f"-r{self.recall:g}-a{self.accuracy:g}-f{self.false_alarms:g}"
            if self.wrong != "uniform":
                text += f"-w{self.wrong.replace(',', '+')}"
        return text


@dataclass
class EvalSummary:
    task: str
    instructions: str  # oracle | mpm | mpm+<corrector label>
    trials: int
    successes: int
    rate: float
    low: float  # 95% Wilson interval
    high: float
    seconds: float
    csv: Path | None = None
    ticks_csv: Path | None = None
    judged: dict | None = None  # judged_scores of the run's ticks (an MCM under a privileged judge)
    abstained: int | None = None  # with mcm_fix_threshold: flagged proposals let stand, turn 2 unsure
    videos: dict[str, Path] = field(default_factory=dict)
    results: list[TrialResult] = field(default_factory=list)
    clock: str = "stepped"  # or "realtime" (at rate_hz)
    rate_hz: float | None = None

    @property
    def on_time(self) -> float:
        """The fraction of ticks on time (1 for the stepped clock, which waits for the models)."""
        ticks = sum(r.ticks for r in self.results)
        return 1.0 - sum(r.late_ticks for r in self.results) / ticks if ticks else 1.0


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval (well-behaved at 0% and 100%, unlike the normal one)."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_outcomes(before: dict[int, bool], after: dict[int, bool]) -> tuple[int, int]:
    """(won, lost): seeds that `after` succeeds on and `before` fails, and the reverse, over the
    seeds both ran. Two rows' intervals overlap far more often than their episodes differ."""
    seeds = before.keys() & after.keys()
    return (sum(after[s] and not before[s] for s in seeds), sum(before[s] and not after[s] for s in seeds))


def sign_test(won: int, lost: int) -> float:
    """Two-sided exact sign test of paired outcomes: the chance of a split at least this uneven if
    each discordant seed were a coin flip (seeds both rows won or both lost say nothing)."""
    n = won + lost
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(won, lost) + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired_cell(won: int, lost: int) -> str:
    """`won / lost (p = ...)` for a table: a p under 0.01 in scientific notation, never `0.00`."""
    p = sign_test(won, lost)
    return f"{won} / {lost} (p = {p:.2f})" if p >= 0.01 else f"{won} / {lost} (p = {p:.1e})"


def _label(frame: np.ndarray, text: str, scale: int = 3, corrected: bool = False) -> np.ndarray:
    """Upscale a frame (nearest) and print the instruction under it, for the videos; a tick whose
    proposal the corrector replaced shows its instruction on orange."""
    from PIL import Image, ImageDraw

    big = Image.fromarray(frame).resize((frame.shape[1] * scale, frame.shape[0] * scale), Image.NEAREST)
    canvas = Image.new("RGB", (big.width, big.height + 28), (200, 90, 0) if corrected else (0, 0, 0))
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


def video_frames(episode: Episode) -> list[np.ndarray]:
    """Every recorded frame labelled with the instruction it ran under, the outcome last."""
    final = "success" if episode.success else "failure"
    return [_label(image, ("corrected: " if fixed else "") + VOCABULARY[index] if index is not None else final, corrected=fixed)
            for image, index, fixed in episode.frames]


def _mllm_ids(component) -> dict | None:
    """Checkpoint id, vocabulary hash and (for an MCM) the MPM it learned from, of an in-process
    MLLM part (the MPM instructor, the MCM corrector); None for the scripted parts."""
    mllm = getattr(component, "mllm", None)
    if mllm is None or mllm.meta is None:
        return None
    return {"checkpoint_id": mllm.meta.checkpoint_id, "vocabulary_hash": mllm.meta.vocabulary_hash,
            "trained_against_mpm": mllm.meta.extra.get("mpm")}


def trial_result(trial: int, episode: Episode, end_phase: str = "") -> TrialResult:
    return TrialResult(
        trial=trial, seed=episode.seed, success=episode.success, steps=episode.steps, ticks=len(episode.ticks),
        seconds=episode.seconds, instructions=" ".join(map(str, episode.instructions)),
        proposals=" ".join(str(t.proposal) for t in episode.ticks),
        corrections=sum(t.decided != t.proposal for t in episode.ticks), end_phase=end_phase,
        late_ticks=episode.late_ticks, held_steps=episode.held_steps, tail_steps=episode.tail_steps,
        behind_steps=episode.behind_steps,
    )


TICK_FIELDS = ("trial", "seed", "tick", "step", "proposal", "decided", "failure", "disagreement", "failure_type", "phase",
               "judged", "oracle")


def tick_rows(trial: int, episode: Episode) -> list[dict]:
    rows = []
    for t in episode.ticks:
        c = t.correction
        rows.append(dict(trial=trial, seed=episode.seed, tick=t.tick, step=t.step, proposal=t.proposal, decided=t.decided,
                         failure=int(bool(c and c.failure)), disagreement=(c.disagreement or "") if c else "",
                         failure_type=(c.failure_type or "") if c else "", phase=(c.phase or "") if c else "",
                         judged="" if c is None or c.judged is None else int(c.judged),
                         oracle="" if c is None or c.oracle is None else c.oracle))
    return rows


def judged_scores(ticks: list[dict], rule: str | None = None) -> dict[str, float | int] | None:
    """The corrector against the privileged judge over the ticks of a run: r (a failure the
    judge sees is flagged), a (a flagged one is replaced by the oracle's instruction), f (a
    proposal the judge accepts is flagged); with the judge's `rule`, a_rule (a flagged one is
    replaced by an instruction that is no failure under the rule: for `gripper`, the right
    gripper state whatever the direction); None without judged ticks."""
    judged = [t for t in ticks if t["judged"] != ""]
    if not judged:
        return None
    failures = [t for t in judged if t["judged"] == 1]
    caught = [t for t in failures if t["failure"]]
    right = [t for t in judged if t["judged"] == 0]
    scores = {"ticks": len(judged), "failures": len(failures),
              "r": len(caught) / len(failures) if failures else float("nan"),
              "a": sum(t["decided"] == t["oracle"] for t in caught) / len(caught) if caught else float("nan"),
              "f": sum(t["failure"] for t in right) / len(right) if right else float("nan")}
    if rule is not None:
        from services.simulator.correction import FailureRule, disagreement

        parsed = FailureRule.parse(rule)
        fine = sum(not parsed.is_failure(disagreement(int(t["decided"]), int(t["oracle"]))) for t in caught)
        scores["a_rule"] = fine / len(caught) if caught else float("nan")
    return scores


class ModelCheckpointError(ValueError):
    """An MPM or MCM checkpoint the evaluation cannot use; `flag` says which one (--mpm, --mcm)."""

    def __init__(self, flag: str, message: str) -> None:
        super().__init__(message)
        self.flag = flag


@contextlib.contextmanager
def _checkpoint(flag: str):
    """Name the checkpoint a load error came from."""
    from phoenix.mllm.checkpoint import CheckpointError

    try:
        yield
    except CheckpointError as exc:
        raise ModelCheckpointError(flag, str(exc)) from None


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
    corrector: CorrectorSpec | None = None,
    mcm: Path | None = None,
    mcm_decoding: str = "scored",
    log_frames: bool = True,
    judge: str | None = None,
    mcm_threshold: float | None = None,  # None: the MCM checkpoint's (calibrated, else 0.5)
    mcm_fix_threshold: float | None = None,  # intervene only when turn 2 is this sure (MCMCorrector)
    clock: str = "stepped",
    rate_hz: float = 20.0,
    late: str = "hold",
    plan_lead: int = 2,
    render: str = "all",
    build_seed: int | None = None,
) -> EvalSummary:
    """`trials` episodes from seeds seed, seed+1, ...; CSV and one success/failure video in `out`.

    Instructions come from the scripted expert's look-ahead (oracle), or from the MPM
    checkpoint `mpm` when given. The default seeds start at 100000, far from the demo
    collector's 0, 1, 2, ... so the evaluated initial states are not the training ones.
    `max_steps` cuts episodes short of the task's horizon (quick checks only: a cut episode
    counts as a failure). With `corrector`, every proposal is checked and may be replaced
    (Algorithm 1 with a scripted MCM); with `mcm` (and `mpm`), an MCM checkpoint checks them
    (Phoenix). A per-tick CSV records proposal, verdict and decision, and every tick goes to the
    correction log `out/log.sqlite` (with its frame unless `log_frames` is off). `clock`
    "realtime" runs every episode on the wall clock at `rate_hz` (`late`: what runs while a
    chunk is late; orchestrator/realtime.py), and its files are named for it. The simulator is
    built from `build_seed` (default: `seed`): a share of a run's seeds built from the run's own
    first seed plays the episodes that run would (`orchestrator.parallel_eval`).
    """
    if clock not in ("stepped", "realtime"):
        raise ValueError(f"clock: must be 'stepped' or 'realtime', got {clock!r}")
    from tqdm import tqdm

    from orchestrator.local import (
        DegradedCorrector,
        LocalEnvironment,
        LocalPolicyActor,
        MCMCorrector,
        MPMInstructor,
        ScriptedCorrectorAdapter,
        JudgedCorrector,
        expert_phase,
        checkpoint_camera,
        oracle_instructor,
    )
    from services.simulator.correction import FailureRule

    cfg = runner.config
    camera = cfg.image_key.removesuffix("_image")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # Built from the first trial's seed, so the same command gives the same episodes (robosuite
    # draws some object sizes when a model is built).
    # The MPM and the MCM may each look through another camera than the policy's (the one their
    # training data came from: `data mpm --camera`, `corrections collect --view`).
    with _checkpoint("--mpm"):
        mpm_view = checkpoint_camera(mpm) if mpm is not None else camera
    with _checkpoint("--mcm"):
        mcm_view = checkpoint_camera(mcm) if mcm is not None else camera
    cameras = tuple(dict.fromkeys((camera, mpm_view, mcm_view)))
    env = LocalEnvironment(task, variant=variant, cameras=cameras, image_size=cfg.image_size,
                           seed=seed if build_seed is None else build_seed)
    try:
        with _checkpoint("--mpm"):
            instructor = (MPMInstructor(mpm, env.task_text, mpm_view, mpm_decoding) if mpm is not None
                          else oracle_instructor(env, task, threshold, variant))
        with _checkpoint("--mcm"):
            checker = (MCMCorrector(mcm, env.task_text, mcm_view, mcm_decoding, mcm_threshold, mcm_fix_threshold)
                       if mcm is not None else None)
    except ModelCheckpointError:
        env.close()
        raise
    actor = LocalPolicyActor(runner, sampler=sampler, steps=steps)
    applied_threshold = checker.threshold if mcm is not None else None  # the run log says which
    mcm_checker = checker if mcm is not None else None  # before a judge wraps it
    if mcm is not None:
        if judge is not None:  # the MCM's verdicts scored against the scripted corrector's, under rule `judge`
            checker = JudgedCorrector(checker, ScriptedCorrectorAdapter(env, task, threshold, variant, FailureRule.parse(judge)))
    elif corrector is not None:
        checker = ScriptedCorrectorAdapter(env, task, threshold, variant, FailureRule.parse(corrector.rule))
        if corrector.degraded:
            checker = DegradedCorrector(checker, corrector.recall, corrector.accuracy, corrector.false_alarms, seed=seed,
                                        wrong=corrector.wrong_rule)
    label = f"{task}-{variant}" if variant else task  # names the output files
    method = "mpm" if mpm is not None else "oracle"
    if mcm is not None:
        method = "phoenix"
    elif corrector is not None:
        method += f"+{corrector.label}"
    ticks: list[dict] = []
    from orchestrator.correction_log import CorrectionLog, TickLogger

    log = CorrectionLog(out)
    run_id = log.start_run(
        {"task": task, "task_text": env.task_text, "variant": variant, "method": method, "trials": trials, "seed": seed,
         **({"build_seed": build_seed} if build_seed is not None and build_seed != seed else {}), "sampler": sampler,
         "steps": steps, "max_steps": max_steps, "threshold": threshold, "corrector": corrector.label if corrector else None,
         "mcm_threshold": applied_threshold, **({"mcm_fix_threshold": mcm_fix_threshold} if mcm_fix_threshold is not None else {}),
         "clock": clock, "render": render,
         **({"rate_hz": rate_hz, "late": late, "plan_lead": plan_lead} if clock == "realtime" else {})},
        {"policy": {"checkpoint_id": runner.meta.checkpoint_id, "tasks": runner.meta.tasks},
         "mpm": _mllm_ids(instructor), "mcm": _mllm_ids(checker)},
    )
    summary = EvalSummary(
        task=label, instructions=method,
        trials=trials, successes=0, rate=0.0, low=0.0, high=1.0, seconds=0.0,
        clock=clock, rate_hz=rate_hz if clock == "realtime" else None,
    )
    name = f"{label}_{method}" if clock == "stepped" else f"{label}_{method}_realtime{rate_hz:g}hz"  # of the files
    run = functools.partial(run_episode, render=render)
    if clock == "realtime":
        from orchestrator.realtime import run_episode_realtime

        run = functools.partial(run_episode_realtime, rate_hz=rate_hz, late=late, lead=plan_lead, render=render)
    start = time.perf_counter()
    try:
        with tqdm(total=trials, desc=f"eval {task}", unit="trial", disable=not progress) as bar:
            for i in range(trials):
                need = {"success", "failure"} - set(summary.videos)
                episode_id = log.start_episode(run_id, task, seed + i, method, variant)
                episode = run(env, instructor, actor, seed + i, max_steps=max_steps, corrector=checker,
                              record_camera=camera if need else None,
                              on_tick=TickLogger(log, episode_id, camera, log_frames, realtime=clock == "realtime"))
                result = trial_result(i, episode, "" if episode.success else expert_phase(env, task))
                log.end_episode(episode_id, episode.success, episode.steps, episode.reason, result.end_phase or None)
                ticks.extend(tick_rows(i, episode))
                summary.results.append(result)
                summary.successes += int(result.success)
                kind = "success" if result.success else "failure"
                if kind in need and episode.frames:
                    path = out / f"{name}_{kind}_seed{result.seed}.{video}"
                    summary.videos[kind] = write_video(video_frames(episode), path)
                bar.update(1)
                bar.set_postfix(success=f"{summary.successes}/{i + 1}")
    finally:
        env.close()
        instructor.close()
        actor.close()
        if checker is not None:
            checker.close()
        log.close()
    summary.seconds = time.perf_counter() - start
    done = len(summary.results)
    summary.trials = done
    summary.rate = summary.successes / done if done else 0.0
    summary.low, summary.high = wilson_interval(summary.successes, done)
    summary.csv = out / f"{name}_trials.csv"
    rows = [asdict(r) for r in summary.results]
    if clock == "stepped":  # the realtime counts are all 0
        rows = [{k: v for k, v in row.items() if k not in REALTIME_FIELDS} for row in rows]
    with summary.csv.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["trial"])
        writer.writeheader()
        writer.writerows(rows)
    summary.judged = judged_scores(ticks, judge)
    if mcm_checker is not None and mcm_fix_threshold is not None:
        summary.abstained = mcm_checker.abstained
    summary.ticks_csv = out / f"{name}_ticks.csv"
    with summary.ticks_csv.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(TICK_FIELDS))
        writer.writeheader()
        writer.writerows(ticks)
    return summary
