"""`phoenix lifelong`: the MPM fine-tuned stage by stage on Phoenix's own corrected rollouts
(orchestrator/lifelong.py, which says what each stage does and where it is kept)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from phoenix.console import console, err_console, fail


def _counts(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        fail(f"--rollouts {text!r}: comma-separated whole numbers, e.g. 10,30,50")
        raise  # unreachable: fail exits


def lifelong_command(
    task: str = typer.Option(..., help="the task, e.g. Stack_D0"),
    policy: Path = typer.Option(..., help="policy checkpoint directory"),
    mpm: Path = typer.Option(..., help="the MPM to start from (stage 0)"),
    mcm: Optional[Path] = typer.Option(None, help="the MCM that checks every proposal of the rollouts (Phoenix's)"),
    demos: Path = typer.Option(..., help="the expert demonstrations mixed into every fine-tuning (annotated HDF5)"),
    rollouts: str = typer.Option(..., help="cumulative rollouts after each stage, e.g. 10,30,50"),
    out: Path = typer.Option(..., help="run directory: every stage's rollouts, data, checkpoint and numbers"),
    mix: float = typer.Option(1.0, help="demo frames per rollout frame in each fine-tuning (0: rollouts only)"),
    trials: int = typer.Option(50, help="evaluation episodes of the MPM alone after each stage"),
    seed: int = typer.Option(100_000, help="first evaluation seed (the same seeds every stage)"),
    rollout_seed: int = typer.Option(300_000, help="first rollout seed (kept apart from the evaluation's)"),
    labels: str = typer.Option("tick", help="label of the steps between ticks: tick (the tick's decided instruction) "
                               "hindsight (the annotation of the executed actions) or oracle (the expert's look-ahead from each "
                               "stored state: the ceiling of what perfect corrections teach)"),
    keep: str = typer.Option("success", help="rollouts to learn from: success (the paper's) or all"),
    rollout_method: str = typer.Option("phoenix", help="who runs the rollouts: phoenix (MPM + MCM, the paper's), "
                                       "motion (the MPM alone, no --mcm: the self-training control) or corrector (the "
                                       "scripted corrector checks the MPM under the frozen rule, no --mcm: a perfect MCM)"),
    correct_kinds: Optional[str] = typer.Option(None, help="--rollout-method corrector: the disagreement kinds it "
                                                "corrects (see eval policy --correct-kinds; all: every one); default: "
                                                "the frozen rule of the task and the MPM's camera"),
    replay: bool = typer.Option(True, help="each stage learns from the kept rollouts of every stage so far"),
    init: str = typer.Option("previous", help="what each stage fine-tunes from: previous (the last stage's MPM, the "
                             "paper's) or base (the starting MPM every stage: errors do not compound)"),
    demo_labels: str = typer.Option("motion_index", help="the demos' label dataset (motion_index_oracle after "
                                    "`phoenix demos relabel`)"),
    train_stride: int = typer.Option(1, help="steps between training frames (1: a frame at every control step)"),
    epochs: int = typer.Option(2, help="fine-tuning epochs per stage"),
    train_steps: Optional[int] = typer.Option(None, min=1, help="cap on optimizer steps per stage (quick checks)"),
    lr: Optional[float] = typer.Option(None, min=0.0, help="fine-tuning peak learning rate (default: --lr-scale x the "
                                       "MPM preset's)"),
    lr_scale: float = typer.Option(0.1, min=0.0, help="without --lr: the fine-tuning's peak rate as a fraction of the "
                                   "MPM preset's (1.0: the rate it was trained from scratch with)"),
    batch_size: Optional[int] = typer.Option(None, min=1, help="fine-tuning global batch (default: the preset's)"),
    max_steps: Optional[int] = typer.Option(None, min=1, help="cut every episode after this many steps (quick checks)"),
    workers: int = typer.Option(1, help="processes for the rollouts and the evaluation"),
    threads: int = typer.Option(1, min=0, max=64, help="torch CPU threads of the fine-tuning; 0: the cores idle when it starts"),
    video: str = typer.Option("mp4", help="evaluation videos: mp4 or gif"),
    mpm_url: Optional[str] = typer.Option(None, help="a running MPM server on this machine to serve each new MPM "
                                          "(POST /v1/admin/reload; it needs a token or --allow-reload)"),
    mpm_token_env: Optional[str] = typer.Option(None, help="environment variable holding that server's bearer token"),
    reuse_from: Optional[Path] = typer.Option(None, help="another lifelong run that differs only in fine-tuning "
                                              "settings (--labels, --mix, --epochs, ...): its stage-0 evaluation and "
                                              "stage-1 rollouts are copied, not run again; one that differs in who rolls "
                                              "out too (--rollout-method, --correct-kinds, --mcm, --rollout-seed): its stage-0 "
                                              "evaluation"),
) -> None:
    """Lifelong learning: Phoenix rollouts -> co-fine-tune the MPM -> evaluate it alone, stage by stage.

    `--rollout-method motion` runs the same stages on the MPM's own rollouts: the control that
    says what the MCM's corrections add over self-training; `--rollout-method corrector` on
    rollouts corrected by the scripted corrector: what a perfect MCM's corrections would teach.
    """
    from phoenix.serving import token_from_env

    from orchestrator.lifelong import LifelongConfig, LifelongError, WorkerFailed, run_lifelong

    try:
        token = token_from_env(mpm_token_env)
    except ValueError as exc:
        fail(str(exc).replace("--auth-token-env", "--mpm-token-env"))
    cfg = LifelongConfig(
        task=task, policy=policy, mpm=mpm, mcm=mcm, demos=demos, rollouts=_counts(rollouts), out=out, mix=mix,
        trials=trials, seed=seed, rollout_seed=rollout_seed, labels=labels, keep=keep, rollout_method=rollout_method,
        correct_kinds=correct_kinds, replay=replay, init=init,
        demo_labels=demo_labels, train_stride=train_stride, epochs=epochs, train_steps=train_steps, lr=lr, lr_scale=lr_scale,
        batch_size=batch_size, max_steps=max_steps, workers=workers, threads=threads, video=video, mpm_url=mpm_url,
        mpm_token=token, reuse_from=reuse_from,
    )
    try:
        result = run_lifelong(cfg, say=lambda line: console.print(line, soft_wrap=True))
    except LifelongError as exc:
        fail(str(exc))
    except WorkerFailed as exc:  # not the input's fault: exit 1, with the worker's own words
        from rich.markup import escape

        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)
        raise typer.Exit(1)
    except KeyboardInterrupt:
        err_console.print(f"interrupted; what finished is kept: rerun the same command to go on in {out}")
        raise typer.Exit(130)
    typer.echo(result.table.read_text())  # markdown as is: no wrapping, no rich markup
    console.print(f"stages run now: {result.ran or 'none (all finished before)'}; curve {result.plot}; "
                  f"numbers {out / 'lifelong.json'}")


def lifelong_compare_command(
    runs: list[Path] = typer.Argument(..., help="lifelong run directories (their `lifelong.json`), evaluated on the "
                                      "same task, seeds and trials"),
    out: Path = typer.Option(..., help="where compare.md and compare.png go"),
    names: Optional[str] = typer.Option(None, help="comma-separated names of the runs (default: their folder names)"),
) -> None:
    """Lifelong runs side by side: one table of every run's stages (MPM-alone success with 95%
    intervals, last stage against stage 0 by seed), every two runs paired by seed, one plot."""
    from orchestrator.lifelong import LifelongError
    from orchestrator.lifelong_compare import compare

    try:
        table, plot = compare(runs, out, names=[n.strip() for n in names.split(",")] if names else None)
    except LifelongError as exc:
        fail(str(exc))
    typer.echo(table.read_text())
    console.print(f"plot {plot}")


def register(groups: dict[str, typer.Typer]) -> None:
    groups["root"].command("lifelong")(lifelong_command)
    groups["root"].command("lifelong-compare")(lifelong_compare_command)
