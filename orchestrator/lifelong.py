"""Lifelong learning (`phoenix lifelong`): the MPM learns from the system's own corrected runs.

Stage by stage (the paper's section 3.4; issue 13, section 4):

1. `phoenix` rollouts (MPM + MCM + policy, in this process or `--workers` processes), seeded
   from `rollout_seed` (300000, ...: apart from the demos' 0, 1, ..., the evaluations' 100000, ...
   and the correction collections' 200000, ...). Every rollout keeps every control step's
   simulator state, proprio and executed action, its ticks (proposal, decision) and the model
   XML (`stage_k/rollouts/seed_N.hdf5`, a robomimic demo group), and every tick goes to the
   correction log (`stage_k/rollouts/log.sqlite`). `rollout_method="motion"` rolls out the MPM
   alone instead: the self-training control, what the same stages learn without the MCM; and
   `rollout_method="corrector"` has the scripted corrector (the paper's human, in simulation)
   check every proposal under the frozen failure rule of the task and the MPM's camera (or
   `correct_kinds`; `all` corrects every disagreement with the oracle): the human-in-the-loop
   ceiling, what a perfect MCM's rollouts would teach.
2. The kept rollouts (successful ones; `keep="all"` keeps every one) of this stage and, with
   `replay`, of the stages before, get their frames re-rendered from the stored states at every
   control step (`stage_k/train_rollouts.hdf5`), and each step a label (`labels`):
     tick       the instruction decided at the tick the step was executed under (what the MCM
                made of the MPM's proposal), the same for the 4 steps of a chunk;
     hindsight  the annotator's instruction of what was executed: the 4-step xyz sum of the
                executed actions from that step on, over the demos' threshold (`phoenix annotate`);
     oracle     the expert's look-ahead from the stored state (`phoenix demos relabel`'s label):
                not Phoenix's own signal, but the ceiling of what perfect corrections teach.
3. The MPM is co-fine-tuned from its previous stage's checkpoint (`init="base"`: from the
   starting MPM every stage, so with `replay` a stage's MPM depends only on the data so far and
   errors do not compound from stage to stage) on those frames mixed with the
   expert demonstrations (`mix` demo frames per rollout frame, a seeded choice of the demos'
   training frames: the paper's recipe against forgetting), at a tenth of the MPM preset's
   learning rate by default (`lr_scale`; the preset's own rate, made for training from scratch,
   cost the Stack_D0 MPM 16 points). The dataset is `phoenix data mpm`'s
   (`stage_k/data`, held-out: the demos' usual held-out ticks); the run `phoenix train mpm
   --init-from`'s (`stage_k/mpm`).
4. The new MPM is evaluated alone (the `motion` method: `phoenix eval policy --instructions mpm`)
   on the same fixed seeds as the starting MPM (`stage_0`), and, with `mpm_url`, a running MPM
   server is told to serve it (`POST /v1/admin/reload`).

OUT keeps it all: `lifelong.json` (the configuration and every stage's numbers), `lifelong.md`
(the table), `lifelong.png` (MPM-alone success against cumulative rollouts, 95% Wilson
intervals), and per stage its rollouts, data, checkpoint, evaluation and `stage.json`. A stage
with `stage.json` is finished and never redone; an unfinished one goes on from its rollouts,
dataset and training checkpoints. `--rollouts` may be extended on a rerun (10,30 -> 10,30,50).

With W workers the rollouts are split among W processes (each builds its environment from
`rollout_seed`, so the rollouts do not depend on W), and so are the evaluation's trials (each
worker's environment is built from its first seed, as `phoenix eval policy` builds it, so W is
part of the configuration a rerun must keep).

Stack_D0 with the `make demo` models (not run here; hours on 2 cores: 4 evaluations of 50
episodes and 50 rollouts, about 30 s each, plus 3 fine-tunings):

    phoenix lifelong --task Stack_D0 \\
        --policy cache/demo/policy_cpu_Stack_D0_200demos_6000steps \\
        --mpm cache/demo/mpm_cpu_Stack_D0_200demos_every_step/model \\
        --mcm cache/views/mcm_agentview/model \\
        --demos cache/demo/Stack_D0_200_perturbed_probes.hdf5 \\
        --rollouts 10,30,50 --trials 50 --labels tick --workers 2 --out runs/lifelong/Stack_D0_tick

`benchmarks/lifelong_curve.py` runs it for both labelings and puts the curves side by side.
`--reuse-from` another run that differs only in fine-tuning settings (labels, mix, epochs, ...)
copies its stage-0 evaluation and stage-1 rollouts, which those settings cannot change, instead
of running them again (an hour of a Stack_D0 curve on 2 cores); one that differs in who rolls
out too (`--rollout-method`, `--mcm`, `--rollout-seed`) gives its stage-0 evaluation only.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from orchestrator.rollout import Episode
from phoenix.json_files import read_json

DEFAULT_ROLLOUT_SEED = 300_000
# label mode -> rollout file dataset; "oracle" is written before a stage trains (oracle_label_rollouts)
LABELS = {"tick": "motion_index_tick", "hindsight": "motion_index", "oracle": "motion_index_oracle"}
KEEP = ("success", "all")
# Who runs the rollouts: Phoenix (MPM + MCM, the paper's); the MPM alone (`motion`): the control
# that tells what the MCM's corrections add over the MPM's own successes (self-training); or the
# MPM checked by the scripted corrector under the frozen rule (`corrector`): a perfect MCM, the
# human-in-the-loop ceiling of what corrected rollouts teach.
ROLLOUT_METHODS = ("phoenix", "motion", "corrector")
INIT = ("previous", "base")  # what each stage fine-tunes from
RECORD_FILE = "lifelong.json"
STAGE_FILE = "stage.json"
PART_FILE = "summary.json"
FORMAT = "phoenix-lifelong/1"


class LifelongError(ValueError):
    """Bad input or an output directory that belongs to another run; the message says which."""


class WorkerFailed(RuntimeError):
    """A rollout or evaluation worker process failed; the message holds the end of its log."""


@dataclass(frozen=True)
class LifelongConfig:
    task: str
    policy: Path
    mpm: Path  # the MPM of stage 0
    mcm: Path | None  # the MCM of the rollouts (None: --rollout-method motion or corrector)
    demos: Path  # the expert demonstrations mixed in (robomimic HDF5, annotated)
    rollouts: tuple[int, ...]  # cumulative rollouts after each stage, e.g. (10, 30, 50)
    out: Path
    mix: float = 1.0  # demo frames per rollout frame
    trials: int = 50
    seed: int = 100_000  # the evaluation's first seed
    rollout_seed: int = DEFAULT_ROLLOUT_SEED
    labels: str = "tick"  # tick | hindsight | oracle: the label of the steps between ticks
    keep: str = "success"  # success | all: which rollouts the MPM learns from
    rollout_method: str = "phoenix"  # phoenix | motion (the MPM alone) | corrector (the scripted corrector)
    correct_kinds: str | None = None  # corrector: its failure rule (None: the frozen rule of the task and MPM camera)
    replay: bool = True  # each stage learns from every kept rollout so far (False: its own only)
    init: str = "previous"  # previous | base: the checkpoint each stage fine-tunes from
    demo_labels: str = "motion_index"  # the demos' label dataset (motion_index_oracle after relabel)
    train_stride: int = 1  # 1: a frame at every control step; 4: ticks only
    heldout_fraction: float = 0.2
    epochs: int = 2
    train_steps: int | None = None  # cap on optimizer steps per stage (quick checks)
    lr: float | None = None  # the fine-tuning's peak rate; None: `lr_scale` x the MPM preset's
    # The preset's rate trains an MPM from scratch; fine-tuning at it on a few thousand frames cost
    # the Stack_D0 MPM 16 points after 10 rollouts; at a tenth of it, it gained 6, within the interval
    # (docs/benchmarks.md, session 12).
    lr_scale: float = 0.1
    batch_size: int | None = None
    max_steps: int | None = None  # cut episodes short (quick checks: a cut episode fails)
    workers: int = 1
    threads: int = 1
    video: str = "mp4"
    mpm_url: str | None = None  # a running MPM server to reload after each stage
    mpm_token: str | None = field(default=None, repr=False)
    progress: bool = True
    reuse_from: Path | None = None  # another run whose stage-0 evaluation and stage-1 rollouts are this run's too

    def recorded(self) -> dict:
        """What a rerun into the same OUT must repeat (all but the stage list, the server, speed)."""
        skip = {"rollouts", "out", "mpm_url", "mpm_token", "progress", "threads", "video", "reuse_from"}
        recorded = {k: str(v) if isinstance(v, Path) else v for k, v in asdict(self).items() if k not in skip}
        if self.lr is not None:
            recorded["lr_scale"] = None  # an explicit rate: the scale plays no part
        return recorded


def differences(config: dict, cfg: "LifelongConfig", ignore: frozenset[str] = frozenset()) -> list[tuple[str, object, object]]:
    """(setting, recorded, this call's) for every setting of `cfg.recorded()` but `ignore` that a
    recorded configuration holds otherwise."""
    return [(k, recorded_value(config, k), v) for k, v in cfg.recorded().items()
            if k not in ignore and recorded_value(config, k) != v]


def recorded_value(config: dict, key: str):
    """A recorded setting; a record written before `lr_scale` existed fine-tuned at the preset's
    own rate (scale 1.0) unless it named a rate."""
    if key == "lr_scale" and key not in config:
        return None if config.get("lr") is not None else 1.0
    if key == "init" and key not in config:
        return "previous"  # recorded before `init` existed: every stage chained on the one before
    if key == "rollout_method" and key not in config:
        return "phoenix"  # recorded before the motion control existed
    return config.get(key)


@dataclass
class LifelongResult:
    out: Path
    stages: list[dict]
    table: Path
    plot: Path
    ran: list[int]  # stages finished by this call (the others were already finished)


# -- labels -------------------------------------------------------------------------------------
def tick_labels(tick_steps: Sequence[int], decided: Sequence[int], length: int) -> np.ndarray:
    """Each step's label under the `tick` mode: the instruction decided at the tick whose chunk
    executed it (ticks start at `tick_steps`, each running until the next)."""
    if len(tick_steps) != len(decided) or (len(tick_steps) and tick_steps[0] != 0):
        raise ValueError("ticks must start at step 0, one decision each")
    labels = np.zeros(length, np.int64)
    ends = [*tick_steps[1:], length]
    for start, end, instruction in zip(tick_steps, ends, decided):
        labels[start:end] = instruction
    return labels


# -- recording rollouts -------------------------------------------------------------------------
class StepRecorder:
    """Stands in for a LocalEnvironment's TaskEnv and keeps, for every control step, the
    simulator state it started from, the proprio there and the executed action: enough to
    re-render the step's frame (with the model XML) and to label it. Everything else is the
    TaskEnv's own."""

    def __init__(self, task_env) -> None:
        self.inner = task_env
        self.states: list[np.ndarray] = []
        self.proprio: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []

    def reset(self, seed: int | None = None):
        self.states, self.proprio, self.actions = [], [], []
        return self.inner.reset(seed)

    def step(self, action: np.ndarray, render: bool = True):
        self.states.append(self.inner.sim_state())
        self.proprio.append(np.asarray(self.inner.observation().proprio, np.float64))
        self.actions.append(np.asarray(action, np.float64))
        return self.inner.step(action, render=render)

    def __getattr__(self, name: str):
        return getattr(self.inner, name)


def recording(env) -> StepRecorder:
    """Make a LocalEnvironment record its steps; the recorder it now steps through."""
    env.env = StepRecorder(env.env)
    return env.env


def write_rollout(path: Path, episode: Episode, steps_of: StepRecorder, threshold: float, attrs: dict) -> None:
    """One rollout as a robomimic demo group `demo` (states, actions, proprio, `motion_index` =
    the hindsight labels, the model XML) plus its ticks and `motion_index_tick`; written to a
    temporary file and renamed, so a file that exists is whole."""
    import h5py

    from phoenix.annotation import DEFAULT_WINDOW
    from services.simulator.demos.episode import Episode as DemoEpisode
    from services.simulator.demos.writer import write_episode

    length = len(steps_of.actions)
    proprio = np.asarray(steps_of.proprio).reshape(length, 9)
    steps = [t.step for t in episode.ticks]
    goals = [""] * length
    for t, end in zip(episode.ticks, [*steps[1:], length]):
        if t.correction is not None and t.correction.failure and t.correction.goal:
            goals[t.step:end] = [t.correction.goal] * (end - t.step)
    demo = DemoEpisode(
        seed=episode.seed, success=episode.success, states=np.asarray(steps_of.states), actions=np.asarray(steps_of.actions),
        rewards=np.zeros(length), images={}, subgoals=goals,
        proprio={"robot0_eef_pos": proprio[:, :3], "robot0_eef_quat": proprio[:, 3:7], "robot0_gripper_qpos": proprio[:, 7:9]},
    )
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        group = f.create_group("demo")
        write_episode(group, demo, threshold, steps_of.model_xml())
        group.create_dataset("motion_index_tick", data=tick_labels(steps, [t.decided for t in episode.ticks], length))
        ticks = group.create_group("ticks")
        ticks.create_dataset("step", data=np.asarray(steps, np.int64))
        ticks.create_dataset("proposal", data=np.asarray([t.proposal for t in episode.ticks], np.int64))
        ticks.create_dataset("decided", data=np.asarray([t.decided for t in episode.ticks], np.int64))
        ticks.create_dataset("failure", data=np.asarray([bool(t.correction and t.correction.failure) for t in episode.ticks]))
        group.attrs.update({"success": episode.success, "reason": episode.reason, "steps": episode.steps,
                            "corrections": sum(t.decided != t.proposal for t in episode.ticks),
                            "window": DEFAULT_WINDOW, **attrs})
    os.replace(tmp, path)


def rollout_share(task: str, policy: Path, mpm: Path, mcm: Path | None, seeds: Sequence[int], out: Path, env_seed: int,
                  threshold: float, max_steps: int | None = None, progress: bool = True, runner=None,
                  method: str | None = None, rule: str | None = None) -> None:
    """Rollouts from `seeds` into `out/seed_N.hdf5` (those already there are skipped): `phoenix`
    (MPM + `mcm`), `motion` (the MPM alone) or `corrector` (the MPM checked by the scripted
    corrector under `rule`, by default the frozen rule of the task and the MPM's camera).
    `method` defaults to phoenix with an MCM, motion without."""
    import torch
    from tqdm import tqdm

    from orchestrator.correction_log import CorrectionLog, TickLogger
    from orchestrator.evaluation import _mllm_ids
    from orchestrator.local import (
        LocalEnvironment,
        LocalPolicyActor,
        MCMCorrector,
        MPMInstructor,
        ScriptedCorrectorAdapter,
        checkpoint_camera,
    )
    from orchestrator.rollout import run_episode
    from services.policy.inference import PolicyRunner
    from services.simulator.correction import FailureRule, frozen_rule

    method = method or ("phoenix" if mcm is not None else "motion")
    if (method == "phoenix") != (mcm is not None) or method not in ROLLOUT_METHODS:
        raise ValueError(f"rollout method {method!r} with mcm={mcm}: phoenix needs an MCM, motion and corrector none")
    out.mkdir(parents=True, exist_ok=True)
    todo = [s for s in seeds if not (out / f"seed_{s}.hdf5").is_file()]
    if not todo:
        return
    torch.set_num_threads(1)
    runner = runner or PolicyRunner.from_checkpoint(policy)
    camera = runner.config.image_key.removesuffix("_image")
    mpm_view = checkpoint_camera(mpm)
    mcm_view = None if mcm is None else checkpoint_camera(mcm)
    views = tuple(dict.fromkeys(v for v in (camera, mpm_view, mcm_view) if v is not None))
    # Built from the lifelong run's rollout seed in every stage and worker, so a rollout does
    # not depend on how the seeds were split (robosuite draws some sizes when a model is built).
    env = LocalEnvironment(task, cameras=views, image_size=runner.config.image_size, seed=env_seed)
    steps_of = recording(env)
    instructor = MPMInstructor(mpm, env.task_text, mpm_view)
    if method == "corrector":  # the privileged corrector: judges at the environment's own state
        rule = rule or frozen_rule(task, mpm_view or camera)
        corrector = ScriptedCorrectorAdapter(env, task, threshold, rule=FailureRule.parse(rule))
    else:
        rule = None
        corrector = None if mcm is None else MCMCorrector(mcm, env.task_text, mcm_view)
    actor = LocalPolicyActor(runner)
    mcm_ids = _mllm_ids(corrector) if method == "phoenix" else None
    ids = {"policy": runner.meta.checkpoint_id, "mpm": (_mllm_ids(instructor) or {}).get("checkpoint_id"),
           "mcm": (mcm_ids or {}).get("checkpoint_id")}
    log = CorrectionLog(out)
    run_id = log.start_run({"task": task, "method": method, "purpose": "lifelong rollouts", "seeds": list(todo),
                            "max_steps": max_steps, "env_seed": env_seed, "rule": rule},
                           {"policy": {"checkpoint_id": ids["policy"]}, "mpm": _mllm_ids(instructor), "mcm": mcm_ids})
    try:
        for seed in tqdm(todo, desc=f"{method} rollouts {task}", unit="episode", disable=not progress):
            episode_id = log.start_episode(run_id, task, seed, method)
            # Only the frames the models read are rendered; the stored states re-render any other.
            episode = run_episode(env, instructor, actor, seed, corrector=corrector, max_steps=max_steps,
                                  on_tick=TickLogger(log, episode_id, camera, frames=False), render="needed")
            log.end_episode(episode_id, episode.success, episode.steps, episode.reason)
            write_rollout(out / f"seed_{seed}.hdf5", episode, steps_of, threshold,
                          {"seed": seed, "task": task, **{f"{k}_checkpoint_id": v or "" for k, v in ids.items()}})
    finally:
        log.close()
        if corrector is not None:
            corrector.close()
        env.close()


# -- the MPM's training data --------------------------------------------------------------------
def read_rollout(path: Path) -> dict:
    """A rollout file's outcome: success, steps, corrections, seed."""
    import h5py

    with h5py.File(path, "r") as f:
        a = f["demo"].attrs
        return {"seed": int(a["seed"]), "success": bool(a["success"]), "steps": int(a["steps"]),
                "corrections": int(a["corrections"]), "reason": str(a["reason"])}


def rollout_lengths(path: Path) -> list[int]:
    """The steps of each demo of a robomimic file (a training file of kept rollouts)."""
    import h5py

    from phoenix.robomimic_io import demo_keys

    with h5py.File(path, "r") as f:
        return [len(f["data"][key]["actions"]) for key in demo_keys(f["data"])]


def oracle_label_rollouts(rollouts: Sequence[Path], task: str, threshold: float, window: int,
                          progress: bool = True) -> int:
    """Give every rollout lacking them the oracle's labels (`motion_index_oracle`: the expert's
    look-ahead from each stored state, as `phoenix demos relabel` labels demos): the ceiling of
    what a corrector could teach from the same states. Each file is rewritten through a copy,
    so a file that exists stays whole. Returns the rollouts labelled now."""
    import shutil

    import h5py
    from tqdm import tqdm

    from services.simulator.oracle import ORACLE_KEY, LookaheadOracle, write_oracle_labels

    todo = []
    for path in rollouts:
        with h5py.File(path, "r") as f:
            if ORACLE_KEY not in f["demo"]:
                todo.append(path)
    if not todo:
        return 0
    oracle = LookaheadOracle(task, threshold=threshold, window=window)
    try:
        for path in tqdm(todo, desc="oracle labels", unit="rollout", disable=not progress):
            tmp = path.with_name(path.name + ".tmp")
            shutil.copyfile(path, tmp)
            with h5py.File(tmp, "r+") as f:
                write_oracle_labels(oracle, f["demo"])
            os.replace(tmp, path)
    finally:
        oracle.close()
    return len(todo)


def write_training_rollouts(path: Path, rollouts: Sequence[Path], env_args: dict, threshold: float, camera: str,
                            image_size: int, variant: str | None = None, progress: bool = True) -> int:
    """The kept rollouts as one robomimic file whose `obs/<camera>_image` is re-rendered from each
    step's stored state and model; returns its steps."""
    from tqdm import tqdm

    from orchestrator.corrections import ViewRenderer
    from services.simulator.demos.writer import DemoWriter

    tmp = path.with_name(path.name + ".tmp")
    writer = DemoWriter(tmp, env_args, threshold)
    renderer = ViewRenderer(env_args["phoenix"]["task"], variant, (camera,), image_size)
    total = 0
    try:
        with tqdm(total=len(rollouts), desc="re-render rollout frames", unit="rollout", disable=not progress) as bar:
            for source in rollouts:
                total += writer.add_from(source)
                group = writer.data[f"demo_{writer.count - 1}"]
                renderer.set_model(str(group.attrs["model_file"]))
                frames = np.stack([renderer.render(state)[camera] for state in group["states"][()]])
                group["obs"].create_dataset(f"{camera}_image", data=frames, compression="gzip", compression_opts=4,
                                            chunks=(1, *frames.shape[1:]))
                bar.update(1)
    finally:
        renderer.close()
        writer.close()
    os.replace(tmp, path)
    return total


@dataclass(frozen=True)
class DemoFacts:
    """What the lifelong run needs to know of the expert demonstration file."""

    task: str
    description: str
    env_args: dict
    threshold: float
    window: int
    image_size: int  # of the camera's stored frames: the rollouts are re-rendered at this size


def demo_facts(path: Path, task: str, camera: str, labels: str) -> DemoFacts:
    """Check the demo file can be mixed in (its task, camera frames and labels); LifelongError otherwise."""
    from phoenix.annotation import DEFAULT_THRESHOLD, DEFAULT_WINDOW
    from phoenix.robomimic_io import DatasetError, demo_keys, open_data_group, open_dataset, read_env_args

    try:
        with open_dataset(path) as f:
            data = open_data_group(f, path)
            keys = demo_keys(data)
            if not keys:
                raise LifelongError(f"--demos {path}: no demo_* groups")
            env_args = read_env_args(data)
            found = env_args["phoenix"].get("task") or env_args.get("env_name")
            if found and found != task:
                raise LifelongError(f"--demos {path}: demonstrations of {found!r}, not of --task {task}")
            first = data[keys[0]]
            if labels not in first:
                raise LifelongError(f"--demos {path}: {keys[0]} has no {labels} (annotate it, or pass --demo-labels)")
            image_key = f"obs/{camera}_image"
            if image_key not in first:
                raise LifelongError(f"--demos {path}: {keys[0]} has no {image_key}, the camera the MPM learned from")
            return DemoFacts(task=task, description=str(env_args["phoenix"].get("description") or ""), env_args=env_args,
                             threshold=float(data.attrs.get("motion_threshold", DEFAULT_THRESHOLD)),
                             window=int(data.attrs.get("motion_window", DEFAULT_WINDOW)),
                             image_size=int(first[image_key].shape[1]))
    except DatasetError as exc:
        raise LifelongError(f"--demos: {exc}") from None


def rollout_frames(steps: Sequence[int], stride: int) -> int:
    """Training frames the rollouts give at `stride` (the dataset builder's range(0, T, stride))."""
    return sum(len(range(0, n, stride)) for n in steps)


# -- workers ------------------------------------------------------------------------------------
def _run_workers(specs: list[dict], folder: Path, done: Callable[[], int], total: int, desc: str, progress: bool) -> None:
    """Run each spec as `python -m orchestrator.lifelong SPEC.json`; a bar counts `done()`."""
    from tqdm import tqdm

    folder.mkdir(parents=True, exist_ok=True)
    procs = []
    for i, spec in enumerate(specs):
        spec_path, log_path = folder / f"worker_{i}.json", folder / f"worker_{i}.log"
        spec_path.write_text(json.dumps(spec, indent=1))
        with open(log_path, "w") as log:
            procs.append((subprocess.Popen([sys.executable, "-m", "orchestrator.lifelong", str(spec_path)],
                                           stdout=log, stderr=subprocess.STDOUT, cwd=Path(__file__).resolve().parents[1]),
                          log_path))
    try:
        with tqdm(total=total, initial=done(), desc=desc, unit="episode", disable=not progress) as bar:
            while any(p.poll() is None for p, _ in procs):
                time.sleep(1.0)
                bar.n = done()
                bar.refresh()
            bar.n = done()
            bar.refresh()
    except BaseException:  # Ctrl-C: the workers stop too; what they finished stays
        for p, _ in procs:
            p.terminate()
        for p, _ in procs:
            p.wait()
        raise
    failed = [(i, log) for i, (p, log) in enumerate(procs) if p.returncode != 0]
    if failed:
        i, log = failed[0]
        raise WorkerFailed(f"lifelong worker {i} failed (log {log}):\n{log.read_text()[-2000:]}")


def _shares(items: Sequence[int], workers: int) -> list[list[int]]:
    """Contiguous shares, as even as they go (the evaluation needs contiguous seed ranges)."""
    n = len(items)
    bounds = [round(i * n / workers) for i in range(workers + 1)]
    return [list(items[bounds[i]:bounds[i + 1]]) for i in range(workers) if bounds[i + 1] > bounds[i]]


def eval_share(policy: Path, task: str, mpm: Path, trials: int, seed: int, out: Path, max_steps: int | None,
               video: str, progress: bool = True, runner=None) -> dict:
    """`phoenix eval policy --instructions mpm` on seeds seed..seed+trials-1 into `out`, with its
    outcome in `out/summary.json` (that file marks the part finished)."""
    import torch

    from orchestrator.evaluation import evaluate
    from phoenix.mllm.checkpoint import MLLMMeta, resolve_model_dir
    from services.policy.inference import PolicyRunner

    torch.set_num_threads(1)
    runner = runner or PolicyRunner.from_checkpoint(policy)
    # render="needed": the same episodes (docs/benchmarks.md), a third less rendering.
    summary = evaluate(runner, task, trials, out, seed=seed, mpm=mpm, max_steps=max_steps, video=video, progress=progress,
                       render="needed")
    meta = MLLMMeta.load(resolve_model_dir(mpm))
    part = {"seed": seed, "trials": summary.trials, "successes": summary.successes, "seconds": summary.seconds,
            "mpm_checkpoint_id": meta.checkpoint_id if meta else None, "csv": str(summary.csv),
            "results": [{"seed": r.seed, "success": r.success, "steps": r.steps} for r in summary.results]}
    (out / PART_FILE).write_text(json.dumps(part, indent=1))
    return part


def main(argv: list[str] | None = None) -> int:
    """A worker: `python -m orchestrator.lifelong SPEC.json` (kind rollouts or eval)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    spec = json.loads(Path((argv or sys.argv[1:])[0]).read_text())
    kind = spec.pop("kind")
    paths = {k: Path(v) for k, v in spec.items() if k in ("policy", "mpm", "mcm", "out") and v is not None}
    if kind == "rollouts":
        rollout_share(**{**spec, **paths}, progress=False)
    elif kind == "eval":
        eval_share(**{**spec, **paths}, progress=False)
    else:
        raise SystemExit(f"unknown worker kind {kind!r}")
    return 0


# -- the run ------------------------------------------------------------------------------------
def _mpm_meta(path: Path, option: str, purpose: str):
    from phoenix.mllm.checkpoint import CheckpointError, MLLMMeta, resolve_model_dir

    try:
        directory = resolve_model_dir(path)
        meta = MLLMMeta.load(directory)
    except CheckpointError as exc:
        raise LifelongError(f"{option}: {exc}") from None
    if meta is None or meta.purpose != purpose:
        raise LifelongError(f"{option} {path}: not an {purpose.upper()} checkpoint"
                            f"{f' (it is an {meta.purpose} checkpoint)' if meta else ''}")
    return directory, meta


def check_config(cfg: LifelongConfig) -> None:
    """Everything that can be checked before a model loads; LifelongError naming the option."""
    from services.simulator.tasks import TASKS

    if cfg.task not in TASKS:
        raise LifelongError(f"--task {cfg.task!r}: unknown; known: {', '.join(TASKS)}")
    if not cfg.rollouts:
        raise LifelongError("--rollouts: give the cumulative rollouts after each stage, e.g. 10,30,50")
    if any(n <= 0 for n in cfg.rollouts) or any(b <= a for a, b in zip(cfg.rollouts, cfg.rollouts[1:])):
        raise LifelongError(f"--rollouts {','.join(map(str, cfg.rollouts))}: cumulative counts, positive and increasing "
                            "(10,30,50 runs 10, then 20 more, then 20 more)")
    if not cfg.mix >= 0:
        raise LifelongError(f"--mix {cfg.mix}: demo frames per rollout frame, 0 or more")
    if cfg.trials < 1 or cfg.workers < 1 or cfg.epochs < 1 or cfg.train_stride < 1:
        raise LifelongError("--trials, --workers, --epochs and --train-stride must be at least 1")
    if cfg.labels not in LABELS:
        raise LifelongError(f"--labels {cfg.labels!r}: one of {', '.join(LABELS)}")
    if cfg.keep not in KEEP:
        raise LifelongError(f"--keep {cfg.keep!r}: one of {', '.join(KEEP)}")
    if cfg.init not in INIT:
        raise LifelongError(f"--init {cfg.init!r}: one of {', '.join(INIT)}")
    if cfg.rollout_method not in ROLLOUT_METHODS:
        raise LifelongError(f"--rollout-method {cfg.rollout_method!r}: one of {', '.join(ROLLOUT_METHODS)}")
    if cfg.rollout_method == "phoenix" and cfg.mcm is None:
        raise LifelongError("--mcm: Phoenix rollouts need the MCM (or --rollout-method motion for the MPM alone)")
    if cfg.rollout_method in ("motion", "corrector") and cfg.mcm is not None:
        who = "the MPM alone" if cfg.rollout_method == "motion" else "the MPM with the scripted corrector"
        raise LifelongError(f"--mcm: --rollout-method {cfg.rollout_method} runs {who}; leave --mcm out")
    if cfg.correct_kinds is not None:
        from services.simulator.correction import FailureRule

        if cfg.rollout_method != "corrector":
            raise LifelongError("--correct-kinds: the scripted corrector's rule, for --rollout-method corrector only")
        try:
            FailureRule.parse(cfg.correct_kinds)
        except ValueError as exc:
            raise LifelongError(f"--correct-kinds: {exc}") from None
    if cfg.video not in ("mp4", "gif"):
        raise LifelongError(f"--video {cfg.video!r}: mp4 or gif")
    evaluated = range(cfg.seed, cfg.seed + cfg.trials)
    rolled = range(cfg.rollout_seed, cfg.rollout_seed + cfg.rollouts[-1])
    if evaluated.start < rolled.stop and rolled.start < evaluated.stop:
        raise LifelongError(f"--rollout-seed {cfg.rollout_seed}: the rollouts' seeds overlap the evaluation's "
                            f"({cfg.seed}..{evaluated.stop - 1}); the MPM must not be evaluated on what it learned from")
    if not Path(cfg.policy).is_dir():
        raise LifelongError(f"--policy {cfg.policy}: no such checkpoint directory")
    _mpm_meta(cfg.mpm, "--mpm", "mpm")
    if cfg.mcm is not None:
        _mpm_meta(cfg.mcm, "--mcm", "mcm")
    if cfg.mpm_url is not None and not cfg.mpm_url.startswith(("http://", "https://")):
        raise LifelongError(f"--mpm-url must start with http:// or https://, got {cfg.mpm_url!r}")


def read_record(run: Path, option: str = "") -> dict:
    """A lifelong run's record (`RUN/lifelong.json`); LifelongError, naming `option` if given, when
    RUN is not a run, the record is not JSON or another version wrote it."""
    prefix = f"{option} " if option else ""
    path = Path(run) / RECORD_FILE
    try:
        record = read_json(path, LifelongError, f"{run}: not a lifelong run (no {RECORD_FILE})")
    except LifelongError as exc:
        raise LifelongError(f"{prefix}{exc}") from None
    if record.get("format") != FORMAT:
        raise LifelongError(f"{prefix}{path}: format {record.get('format')!r}, this version writes {FORMAT}")
    return record


def _open_record(cfg: LifelongConfig) -> dict:
    """OUT's record: created, or read back and checked against this call's configuration."""
    out = Path(cfg.out)
    path = out / RECORD_FILE
    if not path.is_file():
        if out.exists() and any(out.iterdir()):
            raise LifelongError(f"--out {out}: not empty and not a lifelong run (no {RECORD_FILE}); choose another directory")
        out.mkdir(parents=True, exist_ok=True)
        record = {"format": FORMAT, "config": cfg.recorded(), "stages": [], "reloads": []}
        _write_json(path, record)
        return record
    record = read_record(out)
    before = record["config"]
    changed = [f"{k}: {theirs!r} -> {ours!r}" for k, theirs, ours in differences(before, cfg)]
    if changed:
        raise LifelongError(f"--out {out} was started with other settings ({'; '.join(changed)}); rerun with the "
                            "recorded ones to resume, or choose another --out")
    finished = [s["rollouts"] for s in record["stages"] if s["stage"] > 0]
    common = min(len(finished), len(cfg.rollouts))
    if list(cfg.rollouts[:common]) != finished[:common]:
        raise LifelongError(f"--rollouts {','.join(map(str, cfg.rollouts))}: OUT's finished stages ran "
                            f"{','.join(map(str, finished))}; the list must begin with them")
    return record


# Settings that only change how the MPM is fine-tuned: two runs that differ in nothing else evaluate
# the same stage-0 MPM on the same seeds and roll out the same stage-1 episodes from it.
FINE_TUNING_ONLY = frozenset({"labels", "demo_labels", "mix", "keep", "replay", "init", "train_stride", "heldout_fraction",
                              "epochs", "train_steps", "lr", "lr_scale", "batch_size"})
# Settings that change who rolls out, not the stage-0 MPM nor its evaluation: runs that differ in
# these (and fine-tuning settings) share their stage 0 only.
ROLLOUTS_ONLY = frozenset({"rollout_method", "correct_kinds", "mcm", "rollout_seed"})


def check_reusable(cfg: LifelongConfig) -> tuple[Path, bool]:
    """`cfg.reuse_from`, checked: a lifelong run whose settings differ from this one's only in
    fine-tuning ones, so its stage-0 evaluation and stage-1 rollouts are this run's too, or also
    in who rolls out, so its stage-0 evaluation is. Returns the run and whether its rollouts are."""
    source = Path(cfg.reuse_from)
    theirs = read_record(source, "--reuse-from")
    if source.resolve() == Path(cfg.out).resolve():
        raise LifelongError(f"--reuse-from {source}: that is --out itself")
    differ = [f"{k}: {there!r} there, {here!r} here"
              for k, there, here in differences(theirs["config"], cfg, FINE_TUNING_ONLY | ROLLOUTS_ONLY)]
    if differ:
        raise LifelongError(f"--reuse-from {source}: its stage 0 is not this run's ({'; '.join(differ)}); only "
                            f"fine-tuning settings ({', '.join(sorted(FINE_TUNING_ONLY))}) and who rolls out "
                            f"({', '.join(sorted(ROLLOUTS_ONLY))}) may differ")
    return source, not differences(theirs["config"], cfg, FINE_TUNING_ONLY)


def reuse_first_stage(cfg: LifelongConfig, source: Path, say: Callable[[str], None], rollouts: bool = True) -> dict:
    """Copy from `source` (`check_reusable`'s) what does not depend on the fine-tuning, so
    comparing labelings (or mixes, epochs, ...) does not evaluate and roll out the same thing
    twice: its finished stage-0 evaluation and, with `rollouts`, its finished stage-1 rollouts,
    with their correction log. Only into a stage this run has not finished; returns what it took."""
    import shutil
    import sqlite3
    from contextlib import closing

    out, taken = Path(cfg.out), {"from": str(source), "stage_0": False, "rollouts": []}
    stage_0 = out / "stage_0"
    if not (stage_0 / STAGE_FILE).is_file() and (source / "stage_0" / STAGE_FILE).is_file():
        _clear(stage_0)  # an unfinished evaluation of ours: theirs is the same one, finished
        shutil.copytree(source / "stage_0", stage_0)
        entry = json.loads((stage_0 / STAGE_FILE).read_text())
        _write_json(stage_0 / STAGE_FILE, {**entry, "reused_from": str(source / "stage_0")})
        taken["stage_0"] = True
    mine, theirs = out / "stage_1" / "rollouts", source / "stage_1" / "rollouts"
    first = range(cfg.rollout_seed, cfg.rollout_seed + cfg.rollouts[0])
    wanted = [s for s in first if (theirs / f"seed_{s}.hdf5").is_file() and not (mine / f"seed_{s}.hdf5").is_file()]
    if rollouts and wanted and not (out / "stage_1" / STAGE_FILE).is_file():
        mine.mkdir(parents=True, exist_ok=True)
        if not (mine / "log.sqlite").exists() and (theirs / "log.sqlite").is_file():
            with closing(sqlite3.connect(theirs / "log.sqlite")) as src, closing(sqlite3.connect(mine / "log.sqlite")) as dst:
                src.backup(dst)  # a consistent copy, the WAL's pages included
        for s in wanted:
            shutil.copy2(theirs / f"seed_{s}.hdf5", mine / f"seed_{s}.hdf5")
        taken["rollouts"] = wanted
    if taken["stage_0"] or taken["rollouts"]:
        parts = (["the stage-0 evaluation"] if taken["stage_0"] else []) + \
                ([f"{len(taken['rollouts'])} stage-1 rollouts"] if taken["rollouts"] else [])
        say(f"reused from {source}: {' and '.join(parts)}")
    return taken


def _write_json(path: Path, value) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(value, indent=1, default=str))
    os.replace(tmp, path)


class _Run:
    """One `run_lifelong` call: the configuration, the policy loaded once, the messages."""

    def __init__(self, cfg: LifelongConfig, say: Callable[[str], None]) -> None:
        self.cfg, self.say = cfg, say
        self.out = Path(cfg.out)
        self._runner = None

    @property
    def runner(self):
        if self._runner is None:
            from services.policy.checkpoint import CheckpointError
            from services.policy.inference import PolicyRunner

            try:
                self._runner = PolicyRunner.from_checkpoint(self.cfg.policy)
            except CheckpointError as exc:
                raise LifelongError(f"--policy {exc}") from None
        return self._runner

    @property
    def camera(self) -> str:
        """The camera of the MPM's training frames: the one the starting MPM learned from."""
        from orchestrator.local import checkpoint_camera
        from phoenix.mllm.checkpoint import CheckpointError

        try:
            return checkpoint_camera(self.cfg.mpm)
        except CheckpointError as exc:
            raise LifelongError(f"--mpm {exc}") from None

    def stage_dir(self, k: int) -> Path:
        return self.out / f"stage_{k}"

    def seeds(self, k: int) -> list[int]:
        """Stage k's rollout seeds (stage 1 starts at the rollout seed; each goes on from the last)."""
        start = self.cfg.rollouts[k - 2] if k > 1 else 0
        return list(range(self.cfg.rollout_seed + start, self.cfg.rollout_seed + self.cfg.rollouts[k - 1]))

    # -- the parts of a stage -------------------------------------------------------------------
    def evaluate(self, k: int, mpm: Path) -> dict:
        from orchestrator.evaluation import wilson_interval

        cfg = self.cfg
        folder = self.stage_dir(k) / "eval"
        parts = _shares(list(range(cfg.seed, cfg.seed + cfg.trials)), cfg.workers)
        dirs = [folder] if len(parts) == 1 else [folder / f"part_{i}" for i in range(len(parts))]
        todo = [(seeds, d) for seeds, d in zip(parts, dirs) if not (d / PART_FILE).is_file()]
        self.say(f"stage {k}: evaluating the MPM alone on seeds {cfg.seed}..{cfg.seed + cfg.trials - 1}")
        if len(parts) == 1 and todo:
            _clear(folder)
            eval_share(cfg.policy, cfg.task, mpm, cfg.trials, cfg.seed, folder, cfg.max_steps, cfg.video,
                       cfg.progress, runner=self.runner)
        elif todo:
            for _, d in todo:
                _clear(d)
            specs = [{"kind": "eval", "policy": str(cfg.policy), "task": cfg.task, "mpm": str(mpm), "trials": len(seeds),
                      "seed": seeds[0], "out": str(d), "max_steps": cfg.max_steps, "video": cfg.video} for seeds, d in todo]
            _run_workers(specs, folder / "workers", lambda: _finished_trials(dirs), cfg.trials, f"eval stage {k}",
                         cfg.progress)
        merged = [json.loads((d / PART_FILE).read_text()) for d in dirs]
        successes, trials = sum(p["successes"] for p in merged), sum(p["trials"] for p in merged)
        low, high = wilson_interval(successes, trials)
        return {"trials": trials, "successes": successes, "rate": successes / trials if trials else 0.0, "low": low,
                "high": high, "mpm_checkpoint_id": merged[0]["mpm_checkpoint_id"], "seconds": sum(p["seconds"] for p in merged),
                "csv": [os.path.relpath(p["csv"], self.out) for p in merged],
                "results": [r for p in merged for r in p["results"]]}

    def roll_out(self, k: int, mpm: Path, threshold: float) -> None:
        cfg = self.cfg
        folder = self.stage_dir(k) / "rollouts"
        seeds = self.seeds(k)
        todo = [s for s in seeds if not (folder / f"seed_{s}.hdf5").is_file()]
        self.say(f"stage {k}: {len(seeds)} {cfg.rollout_method} rollouts (seeds {seeds[0]}..{seeds[-1]}, "
                 f"{len(seeds) - len(todo)} done before)")
        if not todo:
            return
        args = dict(task=cfg.task, policy=cfg.policy, mpm=mpm, mcm=cfg.mcm, out=folder, env_seed=cfg.rollout_seed,
                    threshold=threshold, max_steps=cfg.max_steps, method=cfg.rollout_method, rule=cfg.correct_kinds)
        if cfg.workers == 1 or len(todo) == 1:
            rollout_share(seeds=todo, progress=cfg.progress, runner=self.runner, **args)
            return
        specs = [{"kind": "rollouts", **{k2: str(v) if isinstance(v, Path) else v for k2, v in args.items()}, "seeds": share}
                 for share in (todo[i::cfg.workers] for i in range(cfg.workers)) if share]
        _run_workers(specs, folder / "workers", lambda: len(list(folder.glob("seed_*.hdf5"))), len(seeds),
                     f"{cfg.rollout_method} rollouts stage {k}", cfg.progress)

    def kept(self, k: int) -> list[Path]:
        """Stage k's rollouts that the MPM learns from (successful ones, or all)."""
        files = [self.stage_dir(k) / "rollouts" / f"seed_{s}.hdf5" for s in self.seeds(k)]
        return [f for f in files if self.cfg.keep == "all" or read_rollout(f)["success"]]

    def training_file(self, k: int, facts: DemoFacts) -> Path:
        """Stage k's kept rollouts with their frames re-rendered (once: a later stage replays the file)."""
        path = self.stage_dir(k) / f"lifelong_rollouts_stage{k}.hdf5"
        if not path.is_file():
            kept = self.kept(k)
            if self.cfg.labels == "oracle":
                self.say(f"stage {k}: the oracle's labels for the {len(kept)} kept rollouts' every step")
                oracle_label_rollouts(kept, self.cfg.task, facts.threshold, facts.window, progress=self.cfg.progress)
            env_args = {**facts.env_args, "phoenix": {**facts.env_args["phoenix"], "task": self.cfg.task,
                                                      "description": self.task_text,
                                                      "source": "phoenix lifelong rollouts (frames re-rendered from states)"}}
            env_args["phoenix"].pop("perturbation", None)
            self.say(f"stage {k}: re-rendering the {len(kept)} kept rollouts' frames at every control step")
            write_training_rollouts(path, kept, env_args, facts.threshold, self.camera, facts.image_size,
                                    progress=self.cfg.progress)
        return path

    def build_data(self, k: int, files: list[Path], mpm: Path) -> dict:
        """The MPM dataset of stage k: the rollout files' every frame (all training, under the
        chosen labels) and `mix` times as many of the demos' training frames."""
        from phoenix.mllm.checkpoint import resolve_model_dir
        from phoenix.mllm.images import ImageTransform
        from phoenix.robomimic_io import DatasetError
        from services.mpm.data import BuildConfig, FileOptions, build_mpm_dataset

        cfg, data = self.cfg, self.stage_dir(k) / "data"
        if not (data / "dataset.json").is_file():
            frames = rollout_frames([n for f in files for n in rollout_lengths(f)], cfg.train_stride)
            rollout = FileOptions(labels=LABELS[cfg.labels], heldout=False)
            build = BuildConfig(
                demos=(Path(cfg.demos), *files), out=data, image_size=ImageTransform.from_directory(resolve_model_dir(mpm), 64).size,
                heldout_fraction=cfg.heldout_fraction, camera=self.camera, train_stride=cfg.train_stride, overwrite=True,
                labels=cfg.demo_labels, files={str(cfg.demos): FileOptions(train_samples=round(cfg.mix * frames)),
                                               **{str(f): rollout for f in files}})
            try:
                summary = build_mpm_dataset(build, progress=cfg.progress)
            except DatasetError as exc:
                raise LifelongError(f"stage {k}: building the MPM data: {exc}") from None
            self.say(f"stage {k}: MPM data {summary.counts} from {len(files)} rollout file(s) and the demos")
        sources = json.loads((data / "dataset.json").read_text())["sources"]
        demos = sum(s["train_samples"] for s in sources if s["path"] == str(cfg.demos))
        return {"rollouts": sum(s["train_samples"] for s in sources) - demos, "demos": demos}

    def train(self, k: int, init_from: Path) -> dict:
        from phoenix.mllm.checkpoint import CheckpointError, MLLMMeta, resolve_model_dir
        from phoenix.mllm.run_checkpoints import list_checkpoints
        from phoenix.mllm.presets import get_preset
        from phoenix.mllm.training import TrainingError
        from services.mpm.training import MPMTrainConfig, train_mpm

        cfg, stage = self.cfg, self.stage_dir(k)
        done = stage / "train.json"
        if done.is_file():
            return json.loads(done.read_text())
        run = stage / "mpm"
        resume = bool(list_checkpoints(run)) if run.is_dir() else False
        preset = MLLMMeta.load(resolve_model_dir(init_from)).preset
        lr = cfg.lr if cfg.lr is not None else get_preset(preset).lr * cfg.lr_scale
        self.say(f"stage {k}: co-fine-tuning the MPM from {init_from}{' (resumed)' if resume else ''}")
        try:
            result = train_mpm(MPMTrainConfig(
                data=stage / "data", out=run, preset=preset, init_from=None if resume else resolve_model_dir(init_from),
                resume=resume, overwrite=not resume, epochs=cfg.epochs, max_steps=cfg.train_steps,
                batch_size=cfg.batch_size, lr=lr, seed=k, threads=cfg.threads, progress=cfg.progress))
        except (TrainingError, CheckpointError) as exc:
            raise LifelongError(f"stage {k}: fine-tuning the MPM: {exc}") from None
        trained = {"model": os.path.relpath(result.model_dir, self.out), "steps": result.steps,
                   "total_steps": result.total_steps, "final_loss": result.final_loss, "val_loss": result.val_loss,
                   "seconds": result.seconds}
        _write_json(done, trained)
        return trained

    @property
    def task_text(self) -> str:
        from services.simulator.tasks import get_task

        return get_task(self.cfg.task).text(None)

    def reload(self, k: int, mpm: Path) -> dict:
        """Tell the running MPM server to serve `mpm`; the answer or the error, for the record."""
        from phoenix.client import ServiceClientError
        from services.mpm.client import MPMClient

        entry = {"stage": k, "checkpoint": str(mpm.resolve()), "url": self.cfg.mpm_url, "time": time.time()}
        try:
            with MPMClient(self.cfg.mpm_url, api_key=self.cfg.mpm_token) as client:
                entry["answer"] = client.reload(mpm.resolve()).model_dump()
            self.say(f"stage {k}: {self.cfg.mpm_url} now serves {entry['answer']['checkpoint_id']}")
        except (ServiceClientError, ValueError) as exc:
            entry["error"] = str(exc)
            self.say(f"[yellow]warning:[/] stage {k}: the MPM server was not reloaded: {exc}")
        return entry


def _clear(folder: Path) -> None:
    """An unfinished evaluation is run again from scratch (its log would otherwise hold two runs)."""
    import shutil

    if folder.exists():
        shutil.rmtree(folder)


def _finished_trials(dirs: Sequence[Path]) -> int:
    """Evaluation episodes finished so far by the workers (their correction logs say), for the bar."""
    import sqlite3
    from contextlib import closing

    total = 0
    for d in dirs:
        if (d / "log.sqlite").is_file():
            try:
                with closing(sqlite3.connect(f"file:{d / 'log.sqlite'}?mode=ro", uri=True, timeout=5)) as db:
                    total += db.execute("SELECT COUNT(*) FROM episodes WHERE ended IS NOT NULL").fetchone()[0]
            except sqlite3.Error:  # being created: counted next time
                pass
    return total


def run_lifelong(cfg: LifelongConfig, say: Callable[[str], None] = print) -> LifelongResult:
    """Every stage of `cfg` not finished yet in `cfg.out`; see the module docstring."""
    check_config(cfg)
    run = _Run(cfg, say)
    _ = run.runner  # loads --policy: a bad one is refused before anything is written
    facts = demo_facts(Path(cfg.demos), cfg.task, run.camera, cfg.demo_labels)
    source, same_rollouts = check_reusable(cfg) if cfg.reuse_from is not None else (None, False)
    record = _open_record(cfg)
    if source is not None:
        taken = reuse_first_stage(cfg, source, say, rollouts=same_rollouts)
        if taken["stage_0"] or taken["rollouts"]:
            record.setdefault("reused", []).append(taken)
            _write_json(run.out / RECORD_FILE, record)
    stages = {s["stage"]: s for s in record["stages"]}
    ran: list[int] = []
    for k in range(len(cfg.rollouts) + 1):
        if k in stages:
            continue
        start = time.perf_counter()
        stage_file = run.stage_dir(k) / STAGE_FILE
        if stage_file.is_file():  # finished, but killed before the record was written
            stages[k] = json.loads(stage_file.read_text())
            continue
        entry: dict = {"stage": k, "rollouts": cfg.rollouts[k - 1] if k else 0}
        if k == 0:
            mpm, _ = _mpm_meta(cfg.mpm, "--mpm", "mpm")
            entry.update(mpm=str(mpm), trained=False, eval=run.evaluate(0, mpm))
        else:
            previous = Path(stages[k - 1]["mpm"])
            run.roll_out(k, previous, facts.threshold)
            new = [read_rollout(run.stage_dir(k) / "rollouts" / f"seed_{s}.hdf5") for s in run.seeds(k)]
            kept = run.kept(k)
            entry.update(seeds=[run.seeds(k)[0], run.seeds(k)[-1]], new_rollouts=len(new),
                         rollout_successes=sum(r["success"] for r in new),
                         corrections=sum(r["corrections"] for r in new), kept=len(kept))
            if not kept:  # nothing new to learn: the MPM, and so its evaluation, stay
                say(f"stage {k}: no rollout to learn from (keep={cfg.keep}); the MPM stays that of stage {k - 1}")
                entry.update(mpm=str(previous), trained=False, eval={**stages[k - 1]["eval"], "same_as_stage": k - 1})
            else:
                learned = [*(j for j in range(1, k) if cfg.replay and stages[j].get("kept")), k]
                files = [run.training_file(j, facts) for j in learned]
                samples = run.build_data(k, files, previous)
                training = run.train(k, Path(stages[0]["mpm"]) if cfg.init == "base" else previous)
                mpm = run.out / training["model"]
                entry.update(mpm=str(mpm), trained=True, training=training, samples=samples, learned_from_stages=learned,
                             eval=run.evaluate(k, mpm))
            if cfg.mpm_url and entry["trained"]:
                entry["reload"] = run.reload(k, Path(entry["mpm"]))
                record["reloads"].append(entry["reload"])
        entry["mpm_checkpoint_id"] = entry["eval"]["mpm_checkpoint_id"]
        entry["seconds"] = time.perf_counter() - start
        _write_json(stage_file, entry)
        stages[k] = entry
        ran.append(k)
        record["stages"] = [stages[j] for j in sorted(stages)]
        _write_json(run.out / RECORD_FILE, record)
        e = entry["eval"]
        say(f"stage {k} ({entry['rollouts']} rollouts): MPM alone {e['successes']}/{e['trials']} "
            f"({e['rate']:.0%}, 95% {e['low']:.0%}-{e['high']:.0%})")
    if cfg.mpm_url and not ran and stages:
        last = stages[max(stages)]  # nothing new: make sure the server has the latest MPM
        record["reloads"].append(run.reload(last["stage"], Path(last["mpm"])))
    record["stages"] = [stages[j] for j in sorted(stages)]
    _write_json(run.out / RECORD_FILE, record)
    table = write_table(record, run.out / "lifelong.md")
    plot = plot_curve(record, run.out / "lifelong.png")
    return LifelongResult(run.out, record["stages"], table, plot, ran)


# -- the report ---------------------------------------------------------------------------------
def _rule_note(cfg: dict) -> str:
    """' (rule: ...)' for the scripted corrector's rollouts, naming its failure rule."""
    if recorded_value(cfg, "rollout_method") != "corrector":
        return ""
    return f" (rule: {cfg.get('correct_kinds') or 'the frozen rule of the task and the MPM camera'})"


def write_table(record: dict, path: Path) -> Path:
    from orchestrator.evaluation import paired_cell, paired_outcomes

    cfg = record["config"]
    lines = [f"# Lifelong learning: {cfg['task']}", "",
             (f"MPM alone (`motion`) on seeds {cfg['seed']}..{cfg['seed'] + cfg['trials'] - 1} after each stage; "
              f"`{recorded_value(cfg, 'rollout_method')}` rollouts{_rule_note(cfg)} from seed {cfg['rollout_seed']}, kept: {cfg['keep']}, labels between ticks: "
              f"{cfg['labels']}, {cfg['mix']:g} demo frame(s) per rollout frame (at most every demo training frame: the train-frames column says how many), replay: {cfg['replay']}."), "",
             "| stage | rollouts | rollout successes | kept (this stage) | train frames (rollouts + demos) | MPM alone | 95% interval | against stage 0: won / lost (sign test p) | MPM checkpoint |",
             "|---|---|---|---|---|---|---|---|---|"]
    first = stage_outcomes(record["stages"][0]) if record["stages"] else {}
    for s in record["stages"]:
        e = s["eval"]
        successes = s.get("rollout_successes", s.get("phoenix_successes"))  # the older records' name
        rolled = f"{successes}/{s['new_rollouts']}" if s["stage"] else "-"
        frames = f"{s['samples']['rollouts']} + {s['samples']['demos']}" if s.get("samples") else "-"
        paired = "-"
        if s["stage"]:
            won, lost = paired_outcomes(first, stage_outcomes(s))
            paired = paired_cell(won, lost)
        lines.append(f"| {s['stage']} | {s['rollouts']} | {rolled} | {s.get('kept', '-')} | {frames} | "
                     f"{e['successes']}/{e['trials']} ({e['rate']:.0%}) | {e['low']:.0%}-{e['high']:.0%} | {paired} | "
                     f"{s['mpm_checkpoint_id']}{'' if s['trained'] or not s['stage'] else ' (unchanged)'} |")
    path.write_text("\n".join(lines) + "\n")
    return path


def stage_outcomes(stage: dict) -> dict[int, bool]:
    """Seed -> success of a stage's evaluation."""
    return {r["seed"]: bool(r["success"]) for r in stage["eval"].get("results", ())}


def plot_curve(record: dict, path: Path) -> Path:
    """MPM-alone success against cumulative rollouts, with the 95% Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = record["stages"]
    x = [s["rollouts"] for s in stages]
    rate = np.array([s["eval"]["rate"] for s in stages]) * 100
    low = rate - np.array([s["eval"]["low"] for s in stages]) * 100
    high = np.array([s["eval"]["high"] for s in stages]) * 100 - rate
    cfg = record["config"]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.errorbar(x, rate, yerr=[low, high], marker="o", capsize=4, label=f"MPM alone, labels {cfg['labels']}")
    ax.set_xlabel(f"cumulative {recorded_value(cfg, 'rollout_method')} rollouts")
    ax.set_ylabel(f"success over {cfg['trials']} trials (%)")
    ax.set_ylim(0, 100)
    ax.set_xticks(x)
    ax.set_title(f"Lifelong learning on {cfg['task']} (95% intervals)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    sys.exit(main())
