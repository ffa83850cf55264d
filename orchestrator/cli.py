"""`phoenix eval policy` (rollouts instructed by the oracle or an MPM checkpoint, optionally
corrected), `phoenix eval policy-following` and `phoenix corrections collect|inspect|export`.
Heavy modules are imported inside the commands, so `phoenix --help` stays fast."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from phoenix.console import console, fail


def _load_runner(checkpoint: Path, threads: int):
    import torch

    from phoenix.robomimic_io import DatasetError
    from services.policy.checkpoint import CheckpointError
    from services.policy.configuration import ConfigError
    from services.policy.inference import PolicyRunner

    torch.set_num_threads(threads)
    try:
        return PolicyRunner.from_checkpoint(checkpoint)
    except (DatasetError, CheckpointError, ConfigError) as exc:
        fail(str(exc))


def _trained_rule(mcm: Optional[Path]) -> Optional[str]:
    """The failure rule an MCM's training labels followed (`extra.failure_rule`, kept from its
    export), or None: no MCM, or one trained before the rule was kept or on mixed rules."""
    if mcm is None:
        return None
    from phoenix.mllm.checkpoint import MLLMMeta, resolve_model_dir

    try:
        meta = MLLMMeta.load(resolve_model_dir(mcm))
    except (OSError, ValueError):  # not a checkpoint: the caller's own checks name what is wrong
        return None
    return meta.extra.get("failure_rule") if meta else None


def _frozen_rule(task: str, mpm: Optional[Path]) -> str:
    """The task's frozen failure rule for this MPM's camera (agentview without an MPM, or for one
    whose directory does not say: the caller's own checks name what is wrong with it)."""
    from services.simulator.correction import frozen_rule

    from orchestrator.local import checkpoint_camera

    camera = "agentview"
    if mpm is not None:
        try:
            camera = checkpoint_camera(mpm)
        except (OSError, ValueError):  # not a checkpoint (CheckpointError is a ValueError)
            pass
    return frozen_rule(task, camera)


def _mpm_errors() -> tuple[type[Exception], ...]:
    from phoenix.mllm.checkpoint import CheckpointError as MLLMCheckpointError

    return (MLLMCheckpointError,)


def _check_render(render: str) -> None:
    from orchestrator.rollout import RENDER

    if render not in RENDER:
        fail(f"--render: must be {' or '.join(map(repr, RENDER))}, got {render!r}")


def _check_task(task: str, variant: str | None = None) -> None:
    from services.simulator.experts import EXPERT_TASKS
    from services.simulator.tasks import UnknownTaskError, get_task

    try:
        get_task(task)
    except UnknownTaskError as exc:
        fail(f"--task: {exc}")
    if variant is not None:
        try:
            get_task(task, variant)
        except UnknownTaskError as exc:
            fail(f"--variant: {exc}")
    if task not in EXPERT_TASKS:
        fail(f"--task: {task!r} has no scripted expert to give oracle instructions; tasks with one: {', '.join(EXPERT_TASKS)}")


def eval_policy(
    ctx: typer.Context,
    checkpoint: Path = typer.Option(..., help="checkpoint directory"),
    task: str = typer.Option(..., help="task name (phoenix tasks list)"),
    variant: Optional[str] = typer.Option(None, help="task variant (the disruption experiment), e.g. Stack_D0 color"),
    trials: int = typer.Option(50, min=1, max=10_000),
    seed: int = typer.Option(100_000, min=0, help="first trial's seed (demos use 0, 1, ...: keep them apart)"),
    out: Optional[Path] = typer.Option(None, help="results folder (default: CHECKPOINT/eval)"),
    sampler: Optional[str] = typer.Option(None, help="'ddpm' or 'ddim' (default: the checkpoint's)"),
    steps: Optional[int] = typer.Option(None, min=1, max=1000, help="denoising steps (default: the checkpoint's)"),
    video: str = typer.Option("mp4", help="'mp4' or 'gif'"),
    max_steps: Optional[int] = typer.Option(None, min=1, help="cut episodes at this many steps (quick checks; default: the task's horizon)"),
    threads: int = typer.Option(1, min=1, max=256, help="torch threads for the policy (the simulator renders meanwhile)"),
    instructions: str = typer.Option(
        "oracle", help="'oracle' (the expert's own next motion, every tick), 'mpm' (an MPM checkpoint's, via --mpm) "
        "or 'phoenix' (the MPM's, checked and corrected by an MCM checkpoint, via --mpm and --mcm)"
    ),
    mpm: Optional[Path] = typer.Option(None, help="MPM model directory (from `phoenix train mpm`) for --instructions mpm"),
    mpm_decoding: str = typer.Option("scored", help="MPM decoding: 'scored' (vocabulary-constrained) or 'greedy'"),
    mcm: Optional[Path] = typer.Option(None, help="MCM model directory (from `phoenix train mcm`) for --instructions phoenix"),
    mcm_decoding: str = typer.Option("scored", help="MCM decoding: 'scored' or 'greedy'"),
    mcm_threshold: Optional[float] = typer.Option(
        None, min=0.01, max=0.99, help="MCM, scored decoding: flag a failure when P(Yes) reaches this (lower: more "
        "recall, more false alarms); default: the checkpoint's (`phoenix eval mcm --calibrate`), else 0.5"),
    mcm_fix_threshold: Optional[float] = typer.Option(
        None, min=0.0, max=0.99, help="MCM, scored decoding: intervene only when turn 2's probability of its "
        "instruction reaches this, else let the proposal stand (fewer fixes, more of them right: "
        "benchmarks/mcm_fix_confidence.py); default: always intervene on a flagged failure"),
    judge: Optional[str] = typer.Option(None, help="with --mcm: judge every MCM verdict by the scripted corrector under "
                                        "this failure rule (privileged, evaluation only; the MCM still decides) and "
                                        "report its r, a, f in closed loop; default: the rule the MCM's labels followed (its checkpoint's "
                                        "failure_rule), else the frozen rule of the task and the MPM's camera; 'none' to skip"),
    corrector: str = typer.Option("none", help="'none' or 'scripted': check every proposal at the privileged state and "
                                  "replace failures by the oracle's instruction (the MCM's ceiling)"),
    correct_kinds: str = typer.Option("all", help="scripted corrector: the disagreement kinds that count as failures, "
                                      "'all' or a list of slight_vs_move,gripper,opposite,missing_axis,extra_axis"),
    corrector_recall: float = typer.Option(1.0, min=0.0, max=1.0, help="degrade it: chance a true failure is flagged"),
    corrector_accuracy: float = typer.Option(1.0, min=0.0, max=1.0, help="degrade it: chance a flagged failure is fixed right"),
    corrector_false_alarms: float = typer.Option(0.0, min=0.0, max=1.0, help="degrade it: chance a right proposal is flagged"),
    corrector_wrong: str = typer.Option("uniform", help="degrade it: wrong fixes drawn 'uniform'ly among all other "
                                        "instructions, or among those differing from the right one by these "
                                        "disagreement kinds (e.g. missing_axis,opposite,extra_axis: an MCM's near misses)"),
    log_frames: bool = typer.Option(True, help="keep every tick's frame in the correction log (OUT/frames)"),
    clock: str = typer.Option("stepped", help="'stepped' (the simulator waits for the models) or 'realtime' (a "
                              "wall-clock loop at --rate-hz, the next tick planned while the current chunk runs)"),
    rate_hz: float = typer.Option(20.0, help="realtime: actions per second"),
    late: str = typer.Option("hold", help="realtime: while a chunk is late, 'hold' still (gripper kept) or repeat the "
                             "previous chunk's 'tail' (its last action)"),
    plan_lead: int = typer.Option(2, min=1, help="realtime: control periods the next tick is planned before the "
                                  "running chunk runs out (the chunk's length: on the frame one chunk old; fewer: a "
                                  "fresher frame, if the models answer in time)"),
    render: str = typer.Option("all", help="'all' renders every step's frames, 'needed' only those the next plan "
                               "reads (realtime: a camera that keeps up at 20 Hz; stepped: half the rendering; a "
                               "recorded video still renders every step)"),
    workers: int = typer.Option(1, min=1, max=64, help="processes, each a contiguous share of the seeds (OUT/parts/K), "
                                "merged into OUT; a rerun keeps the parts that finished. Give each --threads 1"),
    build_seed: Optional[int] = typer.Option(None, min=0, help="seed the simulator's construction (robosuite draws "
                                             "some object sizes then) with this instead of --seed: a share of a run's "
                                             "seeds plays that run's episodes (what --workers gives its workers)"),
) -> None:
    """Roll the policy out in the simulator, instructed by the oracle or by an MPM checkpoint
    (optionally checked by the scripted corrector, Algorithm 1 with the MCM's ceiling)."""
    if clock not in ("stepped", "realtime"):
        fail(f"--clock: must be 'stepped' or 'realtime', got {clock!r}")
    if not 0 < rate_hz <= 1000:
        fail(f"--rate-hz: must be above 0 and at most 1000 actions per second, got {rate_hz:g}")
    _check_render(render)
    if late not in ("hold", "tail"):
        fail(f"--late: must be 'hold' or 'tail', got {late!r}")
    if workers > 1 and clock == "realtime":
        fail("--workers: the realtime clock runs one episode at a time (workers would share the cores it is timed on)")
    if instructions not in ("oracle", "mpm", "phoenix"):
        fail(f"--instructions: must be 'oracle', 'mpm' or 'phoenix', got {instructions!r}")
    if instructions in ("mpm", "phoenix") and mpm is None:
        fail(f"--instructions {instructions} needs --mpm DIR (a model directory from `phoenix train mpm`)")
    if (instructions == "phoenix") != (mcm is not None):
        fail("--instructions phoenix needs --mcm DIR, and --mcm is only used with it")
    if mcm is not None and not mcm.is_dir():
        fail(f"--mcm: {mcm} is not a directory")
    if mcm_decoding not in ("scored", "greedy"):
        fail(f"--mcm-decoding: must be 'scored' or 'greedy', got {mcm_decoding!r}")
    from services.simulator.correction import FailureRule

    if judge is None:
        judge = _trained_rule(mcm) or _frozen_rule(task, mpm)
    if judge != "none":
        try:
            FailureRule.parse(judge)
        except ValueError as exc:
            fail(f"--judge: {exc}")
    if instructions == "phoenix" and corrector != "none":
        fail("--corrector: the phoenix method's corrector is the MCM; use --instructions mpm --corrector scripted for the ceiling")
    if instructions == "oracle" and mpm is not None:
        fail("--mpm is only used with --instructions mpm")
    if mpm is not None and not mpm.is_dir():
        fail(f"--mpm: {mpm} is not a directory")
    if mpm_decoding not in ("scored", "greedy"):
        fail(f"--mpm-decoding: must be 'scored' or 'greedy', got {mpm_decoding!r}")
    if video not in ("mp4", "gif"):
        fail(f"--video: must be 'mp4' or 'gif', got {video!r}")
    if sampler is not None and sampler not in ("ddpm", "ddim"):
        fail(f"--sampler: must be 'ddpm' or 'ddim', got {sampler!r}")
    if corrector not in ("none", "scripted"):
        fail(f"--corrector: must be 'none' or 'scripted', got {corrector!r}")
    spec = None
    if corrector == "scripted":
        from orchestrator.evaluation import CorrectorSpec

        try:
            FailureRule.parse(correct_kinds)
        except ValueError as exc:
            fail(f"--correct-kinds: {exc}")
        spec = CorrectorSpec("scripted", correct_kinds, corrector_recall, corrector_accuracy, corrector_false_alarms,
                             corrector_wrong)
        try:
            spec.wrong_rule
        except ValueError as exc:
            fail(f"--corrector-wrong: 'uniform' or a list of kinds: {exc}")
    _check_task(task, variant)
    runner = _load_runner(checkpoint, threads)
    if steps is not None and steps > runner.config.train_timesteps:
        fail(f"--steps: at most {runner.config.train_timesteps} (the training schedule's length)")
    from orchestrator.evaluation import ModelCheckpointError, evaluate

    threshold = float(runner.meta.extra.get("motion_threshold", 0.3))
    if workers > 1:
        summary = _evaluate_in_parts(ctx, out or checkpoint / "eval", seed, trials, workers,
                                     None if judge == "none" else judge)
        summary.task = f"{task}-{variant}" if variant else task
    else:
        try:
            summary = evaluate(
                runner, task, trials, out or checkpoint / "eval", seed=seed, sampler=sampler, steps=steps, video=video,
                threshold=threshold, max_steps=max_steps, mpm=mpm, mpm_decoding=mpm_decoding, variant=variant,
                corrector=spec, mcm=mcm, mcm_decoding=mcm_decoding, log_frames=log_frames,
                judge=None if judge == "none" else judge, mcm_threshold=mcm_threshold,
                mcm_fix_threshold=mcm_fix_threshold, clock=clock, rate_hz=rate_hz, late=late, plan_lead=plan_lead,
                render=render, build_seed=build_seed,
            )
        except ModelCheckpointError as exc:  # the MPM and MCM checkpoints are read when the evaluation starts
            fail(f"{exc.flag}: {exc}")
    label = "MPM-instruction" if mpm is not None else "oracle-instruction"
    if mcm is not None:
        label = "Phoenix-instruction"
    if spec is not None:
        label = f"{label.split('-')[0]}+{spec.label}-instruction"
    console.print(
        f"{summary.task}: {label} success {summary.successes}/{summary.trials} = {summary.rate:.0%} "
        f"(95% CI {summary.low:.0%}-{summary.high:.0%}), {summary.seconds:.0f} s; per-trial CSV {summary.csv}"
    )
    if clock == "realtime" and summary.results:
        r = summary.results
        ticks, late_ticks = sum(t.ticks for t in r), sum(t.late_ticks for t in r)
        console.print(f"  realtime at {rate_hz:g} Hz: {summary.on_time:.0%} of ticks on time ({late_ticks} of {ticks} late); "
                      f"{sum(t.held_steps for t in r)} held, {sum(t.tail_steps for t in r)} tail and "
                      f"{sum(t.behind_steps for t in r)} behind-the-clock steps")
    if (spec is not None or mcm is not None) and summary.results:
        per_episode = sum(r.corrections for r in summary.results) / len(summary.results)
        console.print(f"  corrections per episode {per_episode:.1f}; per-tick verdicts {summary.ticks_csv}")
    if summary.judged:
        j = summary.judged
        console.print(f"  MCM against the scripted judge ({judge}) over {j['ticks']} ticks, {j['failures']} failures: "
                      f"r {j['r']:.2f}, a {j['a']:.2f} (no failure under the rule: {j['a_rule']:.2f}), f {j['f']:.2f}")
    if summary.abstained is not None:
        console.print(f"  the MCM let {summary.abstained} flagged proposals stand (turn 2 under --mcm-fix-threshold "
                      f"{mcm_fix_threshold:g})")
    for kind, path in sorted(summary.videos.items()):
        console.print(f"  {kind} video: {path}")


def _evaluate_in_parts(ctx: typer.Context, out: Path, seed: int, trials: int, workers: int, judge: str | None):
    """`eval policy --workers W`: this same command in W processes over shares of the seeds, merged."""
    from orchestrator.parallel_eval import ParallelEvalError, merge_parts, plan_parts, run_parts, worker_command

    def command_for(first: int, n: int, part_out: Path) -> list[str]:
        return worker_command(ctx.command.params, ctx.params,
                              {"seed": first, "trials": n, "out": part_out, "workers": 1, "judge": judge or "none",
                               "build_seed": seed if ctx.params.get("build_seed") is None else ctx.params["build_seed"]})

    try:
        parts = plan_parts(out, seed, trials, workers, command_for)
    except ParallelEvalError as exc:
        fail(f"--out: {exc}")
    console.print(f"{len(parts)} workers: " + ", ".join(f"seeds {p.seed}-{p.seed + p.trials - 1} -> {p.out}" for p in parts)
                  + "".join(f" (part {p.index} finished before, kept)" for p in parts if p.finished()))
    try:
        run_parts(parts)
        return merge_parts(parts, out, judge)
    except ParallelEvalError as exc:
        fail(f"--workers: {exc}")


def eval_policy_following(
    checkpoint: Path = typer.Option(...),
    task: str = typer.Option("Lift"),
    seeds: int = typer.Option(3, min=1, max=100, help="fixed start states (reset seeds 200000 ...)"),
    gripper: str = typer.Option("closed", help="gripper word of the commands: 'open' or 'closed'"),
    threads: int = typer.Option(1, min=1, max=256),
) -> None:
    """Does each single-direction instruction move the hand that way? Mean displacement per command."""
    if gripper not in ("open", "closed"):
        fail(f"--gripper: must be 'open' or 'closed', got {gripper!r}")
    _check_task(task)
    runner = _load_runner(checkpoint, threads)
    from rich.table import Table

    from orchestrator.following import follows, instruction_following

    moves = instruction_following(runner, task, list(range(200_000, 200_000 + seeds)), gripper=gripper, chunks=2)
    table = Table("instruction", "dx (mm)", "dy (mm)", "dz (mm)", "follows")
    for direction, d in moves.items():
        table.add_row(f"move arm {direction} with gripper {gripper}", *(f"{1000 * v:+.1f}" for v in d), "yes" if follows(direction, d) else "NO")
    console.print(table)


corrections_app = typer.Typer(help="The MCM's correction dataset: collect, inspect, export.", no_args_is_help=True)


@corrections_app.command("collect")
def corrections_collect(
    source: str = typer.Option(..., help="online (the corrector's fix runs), offline (judged afterwards), expert "
                               "(demos) or phoenix (an MCM decides, the corrector only labels: --mcm)"),
    task: str = typer.Option(..., help="task name (phoenix tasks list)"),
    out: Path = typer.Option(..., help="dataset directory (created, or appended to: a rerun resumes)"),
    episodes: int = typer.Option(10, min=1, max=100_000, help="rollouts (online/offline) or demos (expert)"),
    policy: Optional[Path] = typer.Option(None, help="online/offline: policy checkpoint directory"),
    mpm: Optional[Path] = typer.Option(None, help="online/offline/phoenix: MPM model directory"),
    mcm: Optional[Path] = typer.Option(None, help="phoenix: the MCM model directory whose decisions run"),
    mcm_threshold: Optional[float] = typer.Option(
        None, min=0.01, max=0.99, help="phoenix: the MCM's failure threshold on P(Yes); default: the checkpoint's"),
    demos: Optional[Path] = typer.Option(None, help="expert: a relabelled demo file (phoenix demos relabel)"),
    seed: int = typer.Option(200_000, min=0, help="first episode's seed"),
    every: int = typer.Option(30, min=1, help="offline: judge the tick at every N-th step"),
    corrector: str = typer.Option("script", help="'script' (the scripted corrector) or 'human' (a terminal prompt)"),
    operator: Optional[str] = typer.Option(None, help="human: the person's name, kept with each record"),
    correct_kinds: Optional[str] = typer.Option(None, help="scripted corrector: the failure rule (see eval policy "
                                                "--correct-kinds); default: with --mcm, the rule its labels followed "
                                                "(its checkpoint's failure_rule), else the frozen rule of the task and the "
                                                "MPM's camera, measured by their ceiling rows "
                                                "(services/simulator/correction.py FROZEN_RULES)"),
    max_steps: Optional[int] = typer.Option(None, min=1, help="cut episodes at this many steps"),
    workers: int = typer.Option(1, min=1, max=32, help="online/offline: processes, each a share of the seeds"),
    view: list[str] = typer.Option([], help="an extra camera kept with each record (repeat for more), e.g. "
                                   "robot0_eye_in_hand for an MCM that looks through the wrist; expert: "
                                   "rendered from the demos' stored states"),
) -> None:
    """Collect correction records from one of the paper's three sources, or from Phoenix's own runs."""
    from orchestrator.corrections import CollectConfig, collect, collect_parallel
    from phoenix.correction_data import SOURCES, CorrectionDataError
    from services.simulator.correction import FailureRule

    # The phoenix source's labels judge an MCM: by default under the rule that MCM learned.
    correct_kinds = correct_kinds if correct_kinds is not None else _trained_rule(mcm) or _frozen_rule(task, mpm)
    if source not in SOURCES:
        fail(f"--source: must be one of {', '.join(SOURCES)}, got {source!r}")
    if corrector not in ("script", "human"):
        fail(f"--corrector: must be 'script' or 'human', got {corrector!r}")
    if corrector == "human" and not operator:
        fail("--corrector human needs --operator NAME (it is kept with every record)")
    try:
        FailureRule.parse(correct_kinds)
    except ValueError as exc:
        fail(f"--correct-kinds: {exc}")
    _check_task(task)
    for name, path in (("--policy", policy), ("--mpm", mpm), ("--mcm", mcm)):
        if path is not None and not path.is_dir():
            fail(f"{name}: {path} is not a directory")
    if demos is not None and not demos.is_file():
        fail(f"--demos: {demos} is not a file")
    from services.simulator.environment import CAMERAS

    unknown_views = [v for v in view if v not in CAMERAS]
    if unknown_views:
        fail(f"--view: unknown camera(s) {unknown_views}; known: {list(CAMERAS)}")
    if workers > 1 and (source == "expert" or corrector == "human"):
        fail("--workers: only for the scripted rollout sources, online, offline and phoenix (a person answers one "
             "prompt at a time)")
    config = CollectConfig(source=source, task=task, out=out, episodes=episodes, policy=policy, mpm=mpm, demos=demos,
                           seed=seed, every=every, rule=correct_kinds, corrector=corrector, operator=operator,
                           max_steps=max_steps, views=tuple(view), mcm=mcm, mcm_threshold=mcm_threshold)
    try:
        summary = collect(config) if workers == 1 else collect_parallel(config, workers)
    except CorrectionDataError as exc:
        fail(str(exc))
    except _mpm_errors() as exc:
        fail(f"--mpm: {exc}")
    console.print(
        f"{out}: {summary.episodes} episodes collected ({summary.skipped} already there), {summary.records} records, "
        f"{summary.failures} failures; {summary.successes} episodes succeeded"
    )


def _dataset(path: Path):
    from phoenix.correction_data import CorrectionDataError, CorrectionDataset

    dataset = CorrectionDataset(path)
    try:
        return dataset, dataset.records()
    except CorrectionDataError as exc:
        fail(str(exc))


def _export_sources(sources: str | None, records) -> list[str] | None:
    """`--sources` as a list (None: all), each a known source that the dataset holds records of."""
    from phoenix.correction_data import CorrectionDataError, of_sources

    if sources is None:
        return None
    names = [s.strip() for s in sources.split(",") if s.strip()]
    try:
        of_sources(records, names)
    except CorrectionDataError as exc:
        fail(f"--sources {sources!r}: {exc}")
    return names


def _episode_table(dataset, episodes: dict[str, str]):
    """Episodes per source and failure rule, and how many succeeded: with the online source's
    rule, its success is the scripted corrector's closed-loop row on the collection's seeds."""
    from collections import Counter

    from rich.table import Table

    runs: Counter = Counter()
    wins: Counter = Counter()
    for episode, row in dataset.finished_episodes().items():
        if episode in episodes:
            key = (episodes[episode], row.get("rule", "not recorded"))
            runs[key] += 1
            wins[key] += bool(row.get("success"))
    table = Table("source", "failure rule", "episodes", "succeeded")
    for (source, rule), n in sorted(runs.items()):
        table.add_row(source, rule if source != "expert" else "(demos)", str(n), f"{wins[source, rule]} ({wins[source, rule] / n:.0%})")
    return table


def _decider_table(scores: dict) -> "Table":
    """The phoenix source's MCM against the corrector, by the corrector's failure type."""
    from rich.table import Table

    def pct(k: int, n: int) -> str:
        return f"{k}/{n} ({k / n:.0%})" if n else "-"

    table = Table("failure type", "failures", "caught (recall)", "fixed right (of caught)", "false alarms",
                  title="the decider (MCM) on its own ticks, judged by the corrector")
    order = sorted((k for k in scores if k not in ("all", "no failure")), key=lambda k: -scores[k].failures)
    for key in [*order, "no failure", "all"]:
        if key in scores:
            d = scores[key]
            table.add_row(key, str(d.failures), pct(d.caught, d.failures), pct(d.fixed, d.caught),
                          pct(d.false_alarms, d.fine))
    return table


@corrections_app.command("inspect")
def corrections_inspect(
    path: Path = typer.Argument(..., help="dataset directory"),
    contact_sheet: Optional[Path] = typer.Option(None, help="write a PNG of failures with their reflections"),
    balance: bool = typer.Option(False, "--balance", help="count after capping over-represented failure types"),
    max_images: int = typer.Option(24, min=1, max=400),
) -> None:
    """Counts per source, task, failure type and corrector; a contact sheet of failures."""
    from rich.table import Table

    from phoenix import correction_data

    dataset, records = _dataset(path)
    if balance:
        records = correction_data.balance(records)
    episodes = len({r.episode for r in records})
    console.print(f"{path}: {len(records)} records from {episodes} episodes, {sum(r.failure for r in records)} failures")
    console.print(_episode_table(dataset, {r.episode: r.source for r in records}))
    for name, counter in correction_data.counts(records).items():
        table = Table(name, "records")
        for key, n in counter.most_common():
            table.add_row(str(key), str(n))
        console.print(table)
    scores = correction_data.decider_scores(records)
    if scores:
        console.print(_decider_table(scores))
    if contact_sheet is not None:
        from orchestrator.contact_sheet import failure_sheet

        failures = [r for r in records if r.failure][:max_images]
        if not failures:
            fail("no failures to draw")
        failure_sheet(dataset.root, failures, contact_sheet)
        console.print(f"contact sheet: {contact_sheet}")


@corrections_app.command("export")
def corrections_export(
    path: Path = typer.Argument(..., help="dataset directory"),
    out: Path = typer.Option(..., help="where train.json and heldout.json go"),
    heldout: float = typer.Option(0.2, min=0.0, max=0.9, help="fraction of episodes held out"),
    seed: int = typer.Option(0),
    balance: bool = typer.Option(False, "--balance", help="cap over-represented failure types first"),
    rule: Optional[str] = typer.Option(None, help="re-judge scripted records under this failure rule (e.g. gripper, "
                                       "or all) from their recorded disagreement; default: as collected"),
    camera: Optional[str] = typer.Option(None, help="export this extra view of the records (collect --view) instead "
                                         "of their own frames: the camera the MCM will look through"),
    history: int = typer.Option(0, min=0, max=8, help="put the instructions that ran at this many earlier ticks into "
                                "turn 1's question (an MCM that sees how long the arm has held or moved); 0: the paper's"),
    sources: Optional[str] = typer.Option(None, help="comma-separated sources to keep (online, offline, expert, "
                                          "phoenix); each episode keeps its side of the split; default: all"),
) -> None:
    """LLaVA conversation JSON with the chain of thought, split held-out by episode."""
    from phoenix.correction_data import CorrectionDataError, export_conversations

    if rule is not None:
        from services.simulator.correction import FailureRule

        try:
            FailureRule.parse(rule)
        except ValueError as exc:
            fail(f"--rule: {exc}")
    dataset, records = _dataset(path)
    kept = _export_sources(sources, records)
    try:
        sizes = export_conversations(dataset, out, heldout=heldout, seed=seed, do_balance=balance, rule=rule, camera=camera,
                                     history=history, sources=kept)
    except CorrectionDataError as exc:
        fail(f"--camera: {exc}")
    console.print(f"{out}: {sizes['train']} training and {sizes['heldout']} held-out conversations"
                  + (f", each with the instructions of up to {history} earlier ticks" if history else "")
                  + (f" ({sizes['without_view']} records without the {camera} view left out)" if sizes["without_view"] else ""))


def eval_table(
    tasks: str = typer.Option(..., help="comma-separated tasks, e.g. Lift,Stack_D0"),
    methods: str = typer.Option("motion,phoenix,oracle", help="comma-separated: motion, phoenix, oracle"),
    trials: int = typer.Option(50, min=1, max=10_000),
    seed: int = typer.Option(100_000, min=0),
    workers: int = typer.Option(1, min=1, max=64, help="episodes in parallel (a simulator and a policy session each)"),
    out: Path = typer.Option(Path("runs/table"), help="run directory: log.sqlite, frames, table.md/.csv/.png"),
    max_steps: Optional[int] = typer.Option(None, min=1),
    config: Optional[Path] = typer.Option(None, help="JSON file with simulator/policy/mpm/mcm URLs and api_key"),
    simulator: Optional[str] = typer.Option(None, help="simulator URL (needs --privileged for the oracle method)"),
    policy: Optional[str] = typer.Option(None, help="policy server URL"),
    mpm: Optional[str] = typer.Option(None, help="MPM server URL"),
    mcm: Optional[str] = typer.Option(None, help="MCM server URL"),
    render: str = typer.Option("all", help="'all' renders every step's frames, 'needed' only those a model reads "
                               "(half the simulator's rendering)"),
) -> None:
    """The paper's Table 1 through the servers: tasks x methods on fixed seeds; resumes from the log."""
    from orchestrator.table_eval import METHODS, Servers, evaluate_table

    task_list = [t for t in tasks.split(",") if t]
    method_list = [m for m in methods.split(",") if m]
    bad = [m for m in method_list if m not in METHODS]
    if bad:
        fail(f"--methods: unknown {bad}; known: {', '.join(METHODS)}")
    for t in task_list:
        _check_task(t)
    _check_render(render)
    try:
        servers = Servers.resolve(config, simulator=simulator, policy=policy, mpm=mpm, mcm=mcm)
    except ValueError as exc:
        fail(str(exc))
    from phoenix.client import ServiceClientError

    try:
        evaluate_table(servers, task_list, method_list, trials, out, seed=seed, workers=workers, max_steps=max_steps,
                       render=render)
    except ServiceClientError as exc:
        fail(str(exc))
    console.print((out / "table.md").read_text())
    console.print(f"table {out / 'table.md'}, {out / 'table.csv'}, {out / 'table.png'}; log {out / 'log.sqlite'}")


log_app = typer.Typer(help="The correction log of a run directory: show it, export it as training data.", no_args_is_help=True)


def _open_log(run: Path):
    from orchestrator.correction_log import LogError, open_log

    try:
        return open_log(run)
    except LogError as exc:
        fail(str(exc))


@log_app.command("show")
def log_show(run: Path = typer.Argument(..., help="run directory (holds log.sqlite)")) -> None:
    """Success per task and method, corrections per episode, latency per part, where failures ended."""
    import numpy as np
    from rich.table import Table

    from orchestrator.evaluation import wilson_interval

    log = _open_log(run)
    episodes, ticks = log.episodes(), log.ticks()
    by_episode: dict[int, list[dict]] = {}
    for t in ticks:
        by_episode.setdefault(t["episode_id"], []).append(t)
    table = Table("task", "method", "episodes", "success (95% CI)", "corrections / episode", "failures ended in")
    groups: dict[tuple, list[dict]] = {}
    for e in episodes:
        groups.setdefault((e["task"], e["method"]), []).append(e)
    for (task, method), group in sorted(groups.items()):
        done = [e for e in group if e["success"] is not None]
        wins = sum(e["success"] for e in done)
        low, high = wilson_interval(wins, len(done))
        fixes = np.mean([sum(t["failure"] for t in by_episode.get(e["id"], [])) for e in group]) if group else 0.0
        phases: dict[str, int] = {}
        for e in done:
            if not e["success"]:
                phases[e["end_phase"] or "?"] = phases.get(e["end_phase"] or "?", 0) + 1
        lost = ", ".join(f"{k} {v}" for k, v in sorted(phases.items(), key=lambda kv: -kv[1])) or "-"
        rate = f"{wins}/{len(done)} ({low:.0%}-{high:.0%})" if done else "running"
        table.add_row(task, method, str(len(group)), rate, f"{fixes:.1f}", lost)
    console.print(table)
    parts = sorted({k for t in ticks for k in t["latency"]})
    if parts:
        lat = Table("part", "ticks", "p50 ms", "p90 ms", "p99 ms")
        for part in parts:
            ms = np.array([t["latency"][part] for t in ticks if part in t["latency"]])
            lat.add_row(part, str(len(ms)), *(f"{np.percentile(ms, q):.1f}" for q in (50, 90, 99)))
        console.print(lat)
    log.close()


@log_app.command("export")
def log_export(
    run: Path = typer.Argument(..., help="run directory (holds log.sqlite)"),
    to: str = typer.Option(..., help="corrections: the MCM's correction dataset; mpm: successful episodes' decided "
                           "instructions, for `phoenix data mpm --corrections`"),
    out: Path = typer.Option(..., help="the correction dataset directory written (appended to)"),
) -> None:
    """Turn a run's log into training data (every run feeds training)."""
    from orchestrator.log_export import export_log

    if to not in ("corrections", "mpm"):
        fail(f"--to: corrections or mpm, got {to!r}")
    log = _open_log(run)
    try:
        n = export_log(log, out, to)
    except ValueError as exc:
        fail(str(exc))
    finally:
        log.close()
    console.print(f"{out}: {n} records from {run}")


def eval_compare(
    rows: list[str] = typer.Argument(..., help="rows as NAME=DIR[,DIR...]: the `phoenix eval policy --out` directories "
                                     "of one row (halves run side by side join with commas)"),
    against: list[str] = typer.Option([], help="a row to pair every row with by seed (won / lost, sign test); repeat "
                                      "for more"),
    out: Optional[Path] = typer.Option(None, help="also write OUT.md and OUT.png (success with 95% intervals)"),
) -> None:
    """Rows of `eval policy` runs in one table: success with 95% intervals, median steps of
    successes, corrections per episode, failure phases, each row against a baseline by seed."""
    from orchestrator.run_compare import CompareError, compare

    try:
        table, plot = compare(rows, against, out)
    except CompareError as exc:
        fail(str(exc))
    typer.echo(table)  # markdown as is: no wrapping, no rich markup
    if plot is not None:
        console.print(f"table {out.with_suffix('.md')}, plot {plot}")


def register(groups: dict[str, typer.Typer]) -> None:
    groups["eval"].command("policy")(eval_policy)
    groups["eval"].command("policy-following")(eval_policy_following)
    groups["eval"].command("table")(eval_table)
    groups["eval"].command("compare")(eval_compare)
    groups["root"].add_typer(corrections_app, name="corrections")
    groups["root"].add_typer(log_app, name="log")
