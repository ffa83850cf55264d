"""Collecting the correction dataset (`phoenix corrections collect`) from the paper's sources.

- online:  MPM + policy rollouts; every tick the corrector (scripted or a person) checks the MPM's
           instruction, its fix is what the policy executes, and the tick is recorded -- so
           recoveries happen on-policy, in the states the MPM's own mistakes lead to.
- offline: MPM + policy rollouts without intervention; afterwards the tick at every `every`-th
           step is judged from its stored simulator state (or shown to a person).
- expert:  demonstration ticks from a robomimic file, recorded as "no failure" with the oracle
           look-ahead label (`motion_index_oracle`), the one that labels the other sources.
- phoenix: Phoenix's own rollouts: an MCM checkpoint decides every tick (what runs is its
           decision, as deployed) while the corrector judges the same proposal at the same state
           without acting. The records are the states the MCM's own decisions lead to, labelled
           as online ones are: the DAgger round that closes the gap between an MCM's held-out and
           closed-loop recall.

Episodes are seeded from `seed` on (200000 by default: apart from the demos' 0, 1, ... and the
evaluations' 100000, ...). A finished episode is marked in the dataset, so an interrupted run
keeps what it finished and a rerun goes on from there.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from orchestrator.rollout import Correction, Frame, run_episode
from orchestrator.seed_shares import seed_shares
from phoenix.correction_data import ROLLOUT_SOURCES, SOURCES, CorrectionDataError, CorrectionDataset, CorrectionRecord

DEFAULT_SEED = 200_000


@dataclass(frozen=True)
class CollectConfig:
    source: str  # online | offline | expert | phoenix
    task: str
    out: Path
    episodes: int = 10
    policy: Path | None = None
    mpm: Path | None = None
    mcm: Path | None = None  # phoenix: the MCM checkpoint that decides
    mcm_threshold: float | None = None  # phoenix: the MCM's failure threshold on P(Yes); None: the checkpoint's
    demos: Path | None = None  # expert: the robomimic file
    seed: int = DEFAULT_SEED
    every: int = 30  # offline: judge the tick at every `every`-th step
    threshold: float = 0.3
    rule: str = "all"  # the failure rule of the scripted corrector
    corrector: str = "script"  # script | human
    operator: str | None = None
    max_steps: int | None = None
    views: tuple[str, ...] = ()  # online/offline: extra cameras kept with each record (extra["views"])
    frames_dir: Path | None = None  # human: where the frames to look at are written
    progress: bool = True


@dataclass
class CollectSummary:
    episodes: int  # finished this run
    skipped: int  # finished by an earlier run
    records: int
    failures: int
    successes: int


class _StoredState:
    """Just enough of an environment for a scripted corrector judging a stored state."""

    def __init__(self, state: np.ndarray, gripper_command: np.ndarray) -> None:
        self.state, self.command = state, gripper_command

    def sim_state(self) -> np.ndarray:
        return self.state

    def oracle_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.state, self.command


class _Recorder:
    """Wraps a corrector: each verdict becomes a record of the current episode. With a `decider`
    (the phoenix source's MCM) the decider's verdict is what runs and the corrector only labels;
    the decider's verdict is kept in the record's extra (`decided`, `decider_failure`)."""

    def __init__(self, inner, dataset: CorrectionDataset, base: dict, source: str = "online", decider=None) -> None:
        self.inner, self.dataset, self.base, self.source, self.decider = inner, dataset, base, source, decider
        self.episode = ""
        self.records: list[CorrectionRecord] = []

    def check(self, env, frame: Frame, proposal: int) -> Correction:
        correction = self.inner.check(env, frame, proposal)
        record = _record(self.dataset, self.base, self.episode, len(self.records), frame, proposal, correction, self.source)
        self.records.append(record)
        if self.decider is None:
            return correction
        decision = self.decider.check(env, frame, proposal)
        record.extra.update(decided=decision.instruction if decision.failure else proposal,
                            decider_failure=decision.failure)
        return decision

    def close(self) -> None:
        self.inner.close()
        if self.decider is not None:
            self.decider.close()


class _Sampler:
    """Wraps an instructor: keeps (frame, state, proposal) of the tick at every `every`-th step."""

    def __init__(self, inner, every: int) -> None:
        self.inner, self.every = inner, every
        self.kept: list[tuple[Frame, tuple[np.ndarray, np.ndarray], int]] = []  # (frame, (state, gripper command), proposal)
        self._next = 0

    def reset(self) -> None:
        self.kept, self._next = [], 0

    def next_instruction(self, env, frame: Frame) -> int:
        proposal = self.inner.next_instruction(env, frame)
        if frame.step >= self._next:
            self.kept.append((frame, env.oracle_state(), proposal))
            self._next = (frame.step // self.every + 1) * self.every
        return proposal

    def close(self) -> None:
        self.inner.close()


def _record(dataset: CorrectionDataset, base: dict, episode: str, tick: int, frame: Frame, proposal: int,
            correction: Correction, source: str) -> CorrectionRecord:
    image = dataset.save_frame(episode, tick, frame.images[base["camera"]])
    views = {camera: dataset.save_frame(episode, tick, frame.images[camera], camera) for camera in base["views"]}
    return CorrectionRecord(
        task=base["task"], task_text=base["task_text"], episode=episode, tick=tick, step=frame.step, source=source,
        image=image, proposal=proposal, failure=correction.failure,
        corrected=correction.instruction if correction.failure else proposal,
        goal=correction.goal or "", corrector=base["corrector"], failure_type=correction.failure_type,
        reflection=correction.reflection, disagreement=correction.disagreement, phase=correction.phase,
        operator=base.get("operator"), mpm=base.get("mpm"), policy=base.get("policy"), seed=base.get("seed"),
        oracle=correction.oracle, extra=_extra(views, base),
    )


def _extra(views: dict[str, str], base: dict) -> dict:
    extra: dict = {"views": views} if views else {}
    if base.get("mcm"):
        extra["decider"] = base["mcm"]  # the phoenix source: the MCM whose decisions ran
    return extra


def _corrector(config: CollectConfig, env):
    if config.corrector == "human":
        from orchestrator.human import TerminalCorrector

        return TerminalCorrector(config.frames_dir or config.out / "to_judge")
    from orchestrator.local import ScriptedCorrectorAdapter
    from services.simulator.correction import FailureRule

    return ScriptedCorrectorAdapter(env, config.task, config.threshold, rule=FailureRule.parse(config.rule))


def check_config(config: CollectConfig) -> None:
    """The checkpoints a source needs, and only those, before anything is loaded."""
    if (config.source == "phoenix") != (config.mcm is not None):
        raise CorrectionDataError("--mcm DIR goes with --source phoenix, and only with it (the MCM whose decisions run)")
    if config.source in ROLLOUT_SOURCES and (config.policy is None or config.mpm is None):
        raise CorrectionDataError(f"--source {config.source} needs --policy DIR and --mpm DIR")


def collect_rollouts(config: CollectConfig) -> CollectSummary:
    """The online, offline or phoenix source: MPM + policy rollouts, judged during or after
    (`collect` checks the config first)."""
    import torch

    from orchestrator.local import LocalEnvironment, LocalPolicyActor, MCMCorrector, MPMInstructor, checkpoint_camera
    from services.policy.inference import PolicyRunner

    torch.set_num_threads(1)
    runner = PolicyRunner.from_checkpoint(config.policy)
    camera = runner.config.image_key.removesuffix("_image")
    dataset = CorrectionDataset.create(config.out, config.task, config.source)
    done = dataset.finished_episodes()
    views = tuple(v for v in dict.fromkeys(config.views) if v != camera)
    # The deciding MCM may look through a camera the records do not keep.
    decider_camera = checkpoint_camera(config.mcm) if config.mcm is not None else camera
    mpm_camera = checkpoint_camera(config.mpm)  # an MPM may look through another camera than the policy
    cameras = tuple(dict.fromkeys((camera, mpm_camera, *views, decider_camera)))
    env = LocalEnvironment(config.task, cameras=cameras, image_size=runner.config.image_size, seed=config.seed)
    mpm = MPMInstructor(config.mpm, env.task_text, mpm_camera)
    base = dict(task=config.task, task_text=env.task_text, camera=camera, views=views, corrector=config.corrector,
                operator=config.operator, mpm=mpm.mllm.meta.checkpoint_id if mpm.mllm.meta else str(config.mpm),
                policy=runner.meta.checkpoint_id)
    actor = LocalPolicyActor(runner)
    corrector = _corrector(config, env)
    decider = None
    if config.mcm is not None:
        decider = MCMCorrector(config.mcm, env.task_text, threshold=config.mcm_threshold)
        base["mcm"] = decider.mllm.meta.checkpoint_id if decider.mllm.meta else str(config.mcm)
    summary = CollectSummary(0, 0, 0, 0, 0)
    writer = dataset.writer(f"{config.source}-{config.seed}")
    try:
        with tqdm(total=config.episodes, desc=f"{config.source} {config.task}", unit="episode",
                  disable=not config.progress) as bar:
            for i in range(config.episodes):
                seed = config.seed + i
                episode_id = f"{config.source}-{config.task}-{seed}"
                if episode_id in done:
                    summary.skipped += 1
                    bar.update(1)
                    continue
                base["seed"] = seed
                if config.source in ("online", "phoenix"):
                    recorder = _Recorder(corrector, dataset, base, config.source, decider)
                    recorder.episode = episode_id
                    episode = run_episode(env, mpm, actor, seed, corrector=recorder, max_steps=config.max_steps)
                    records = recorder.records
                else:
                    sampler = _Sampler(mpm, config.every)
                    episode = run_episode(env, sampler, actor, seed, max_steps=config.max_steps)
                    records = [
                        _record(dataset, base, episode_id, tick, frame, proposal,
                                corrector.check(_StoredState(*state), frame, proposal), "offline")
                        for tick, (frame, state, proposal) in enumerate(sampler.kept)
                    ]
                for record in records:
                    writer.add(record)
                # The rule decided which instructions ran (online) and which labels say failure: kept
                # with the episode, since one dataset may gather runs under different rules.
                rule = {"rule": config.rule} if config.corrector == "script" else {}
                writer.finish_episode(episode_id, success=episode.success, steps=episode.steps, seed=seed, **rule)
                summary.episodes += 1
                summary.records += len(records)
                summary.failures += sum(r.failure for r in records)
                summary.successes += int(episode.success)
                bar.update(1)
                bar.set_postfix(records=summary.records, failures=summary.failures)
    finally:
        writer.close()
        env.close()
        corrector.close()
        if decider is not None:
            decider.close()
    return summary


def collect_expert(config: CollectConfig) -> CollectSummary:
    """Demonstration ticks (every 4th step) as "no failure", labelled by the oracle look-ahead."""
    from phoenix.robomimic_io import demo_keys, open_data_group, open_dataset, read_env_args

    if config.demos is None:
        raise CorrectionDataError("--source expert needs --demos FILE.hdf5 (from `phoenix demos collect`)")
    dataset = CorrectionDataset.create(config.out, config.task, "expert")
    done = dataset.finished_episodes()
    summary = CollectSummary(0, 0, 0, 0, 0)
    renderer = None
    with open_dataset(config.demos) as f, dataset.writer(f"expert-{Path(config.demos).stem}") as writer:
        data = open_data_group(f, config.demos)
        phoenix = read_env_args(data)["phoenix"]
        if phoenix.get("task") and phoenix["task"] != config.task:
            raise CorrectionDataError(f"{config.demos}: demos of task {phoenix['task']!r}, not {config.task!r}")
        task_text = phoenix.get("description") or config.task
        keys = demo_keys(data)[: config.episodes] if config.episodes else demo_keys(data)
        for key in tqdm(keys, desc=f"expert {config.task}", unit="demo", disable=not config.progress):
            episode_id = f"expert-{Path(config.demos).stem}-{key}"
            if episode_id in done:
                summary.skipped += 1
                continue
            demo = data[key]
            if "motion_index_oracle" not in demo:
                raise CorrectionDataError(
                    f"{config.demos}: {key} has no motion_index_oracle; run `phoenix demos relabel {config.demos}` first "
                    "(the expert source uses the oracle's labels, like the other sources)")
            labels = demo["motion_index_oracle"][()]
            images = demo["obs/agentview_image"]
            if config.views and renderer is None:
                renderer = ViewRenderer(config.task, phoenix.get("variant"), config.views, int(images.shape[1]))
            if renderer is not None:
                renderer.set_model(str(demo.attrs["model_file"]))
                states = demo["states"]
            subgoals = [s.decode() if isinstance(s, bytes) else str(s) for s in demo["subgoal"][()]] if "subgoal" in demo else []
            count = 0
            for tick, step in enumerate(range(0, len(labels), 4)):
                image = dataset.save_frame(episode_id, tick, np.asarray(images[step]))
                views = {} if renderer is None else {
                    camera: dataset.save_frame(episode_id, tick, frame, camera)
                    for camera, frame in renderer.render(states[step]).items()}
                index = int(labels[step])
                writer.add(CorrectionRecord(
                    task=config.task, task_text=task_text, episode=episode_id, tick=tick, step=step, source="expert",
                    image=image, proposal=index, failure=False, corrected=index,
                    goal=subgoals[step] if step < len(subgoals) else "", corrector="script", oracle=index,
                    extra={"views": views} if views else {},
                ))
                count += 1
            writer.finish_episode(episode_id, success=True, steps=len(labels))
            summary.episodes += 1
            summary.records += count
            summary.successes += 1
    if renderer is not None:
        renderer.close()
    return summary


class ViewRenderer:
    """Renders cameras a demo file was not recorded with, from its stored states and model."""

    def __init__(self, task: str, variant: str | None, cameras: tuple[str, ...], image_size: int) -> None:
        from services.simulator.environment import TaskEnv

        self.env = TaskEnv(task, variant=variant, cameras=tuple(dict.fromkeys(cameras)), image_size=image_size)

    def set_model(self, model_xml: str) -> None:
        self.env.use_model(model_xml)

    def render(self, state: np.ndarray) -> dict[str, np.ndarray]:
        return self.env.set_sim_state(state).images

    def close(self) -> None:
        self.env.close()


def collect(config: CollectConfig) -> CollectSummary:
    check_config(config)
    if config.source == "expert":
        return collect_expert(config)
    if config.source in ROLLOUT_SOURCES:
        return collect_rollouts(config)
    raise CorrectionDataError(f"--source: must be one of {', '.join(SOURCES)}, got {config.source!r}")


def _worker_command(config: CollectConfig, seed: int, episodes: int) -> list[str]:
    import sys

    command = [sys.executable, "-m", "phoenix.cli", "corrections", "collect", "--source", config.source,
               "--task", config.task, "--out", str(config.out), "--episodes", str(episodes), "--seed", str(seed),
               "--policy", str(config.policy), "--mpm", str(config.mpm), "--every", str(config.every),
               "--correct-kinds", config.rule]
    for view in config.views:
        command += ["--view", view]
    if config.mcm is not None:
        command += ["--mcm", str(config.mcm)]
        if config.mcm_threshold is not None:
            command += ["--mcm-threshold", str(config.mcm_threshold)]
    if config.max_steps is not None:
        command += ["--max-steps", str(config.max_steps)]
    return command


def collect_parallel(config: CollectConfig, workers: int) -> CollectSummary:
    """The seeds split into `workers` contiguous shares, each collected by its own process into
    the same dataset (each writes its own record files; episodes are keyed by seed, so a rerun
    resumes every share). The summary is read back from the dataset."""
    import subprocess

    check_config(config)
    before = set(CorrectionDataset.create(config.out, config.task, config.source).finished_episodes())
    procs = [subprocess.Popen(_worker_command(config, start, n), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
             for start, n in seed_shares(config.seed, config.episodes, workers)]
    errors = [p.communicate()[1].decode(errors="replace")[-500:] for p in procs]
    failed = [e for p, e in zip(procs, errors) if p.returncode != 0]
    if failed:
        raise CorrectionDataError(f"a collection worker failed: {failed[0]}")
    dataset = CorrectionDataset(config.out)
    mine = {f"{config.source}-{config.task}-{config.seed + i}" for i in range(config.episodes)}
    finished = {k: v for k, v in dataset.finished_episodes().items() if k in mine}
    records = [r for r in dataset.records() if r.episode in finished and r.episode not in before]
    new = set(finished) - before
    return CollectSummary(episodes=len(new), skipped=len(mine & before), records=len(records),
                          failures=sum(r.failure for r in records),
                          successes=sum(bool(finished[e].get("success")) for e in new))
