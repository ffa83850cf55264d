"""MCM commands for the `phoenix` CLI: `train mcm`, `eval mcm`, `serve mcm`.

Heavy imports (torch, transformers) happen inside the commands so `phoenix --help` stays fast.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from phoenix.console import console, fail
from phoenix.mllm.cli_support import (
    ApiKeyEnvOption, AuthTokenEnvOption, Backend, BackendOption, BaseOption, BaseUrlOption, BatchSizeOption,
    BatchWindowOption, BatchWorkersOption, ChoiceField, ChoiceFieldOption, Decoding, EpochsOption, HostOption,
    InsecureOption, LrOption, MaxBatchOption, MaxStepsOption, MinSimilarityOption, ModelOption, OverwriteOption, Preset,
    PresetOption, ResumeOption, ServedNameOption, Split, ServeThreadsOption, TimeoutOption, TowerEpochsOption,
    TowerLrScaleOption, TrainThreadsOption, check_training_run, run_training, serve, server_fields,
)
from phoenix.mllm.server_config import MLLM_BATCH

# `eval mcm --calibrate` weighs precision twice as much as recall (F0.5): on a fresh Stack_D0 build
# the best-F1 threshold (0.15) let false alarms hold the cube down at release, tick after tick
# (Phoenix 2/10 against the MPM alone's 9/10; docs/benchmarks.md, session 31).
CALIBRATION_BETA = 0.5


class Turn2(str, Enum):
    failures = "failures"
    all = "all"


class TowerTargets(str, Enum):
    answers = "answers"
    instructions = "instructions"


def _require_export(data: Path) -> None:
    if not (data / "meta.json").is_file() or not (data / "train.json").is_file():
        fail(f"--data {data}: not a correction export; make one with `phoenix corrections export DATASET --out DIR`")


def train_mcm_command(
    data: Path = typer.Option(..., help="directory from `phoenix corrections export`"),
    out: Path = typer.Option(..., help="run directory (checkpoints/, model/, loss_curve.png)"),
    preset: PresetOption = Preset.cpu,
    base: BaseOption = None,
    init_from: Optional[Path] = typer.Option(None, help="start from an MLLM checkpoint (its tokenizer must cover the MCM's text)"),
    resume: ResumeOption = False,
    overwrite: OverwriteOption = False,
    epochs: EpochsOption = None,
    max_steps: MaxStepsOption = None,
    batch_size: BatchSizeOption = None,
    lr: LrOption = None,
    tower_pretrain_epochs: TowerEpochsOption = None,
    tower_lr_scale: TowerLrScaleOption = None,
    seed: int = typer.Option(0),
    threads: TrainThreadsOption = 1,
    image_size: int = typer.Option(64, min=8, max=1024, help="frames are resized to this (as `phoenix data mpm` does)"),
    turn2: Turn2 = typer.Option(Turn2.failures, help="turn-2 samples from the failures (the paper's), or from every tick "
                                "whose oracle instruction was recorded ('all')"),
    turn2_history: bool = typer.Option(False, "--turn2-history", help="turn 2's question carries the export's "
                                       "history too (the instructions that ran), as turn 1's does"),
    turn2_context: bool = typer.Option(False, "--turn2-context", help="a failure's turn 2 is asked after the first "
                                       "exchange, so the correction sees the proposal and the reflection"),
    tower_targets: TowerTargets = typer.Option(TowerTargets.answers, help="what the tower pretraining classifies: "
                                               "every sample's answer, or turn 2's 'instructions' only (what the frame "
                                               "calls for; needs --turn2 all)"),
) -> None:
    """Train the motion correction module on correction data."""
    check_training_run(out, preset, base, init_from, resume, overwrite)
    _require_export(data)
    from services.mcm.data import MCMDataError
    from services.mcm.training import MCMTrainConfig, train_mcm

    config = MCMTrainConfig(data=data, out=out, preset=preset.value, base=base, init_from=init_from, resume=resume,
                            overwrite=overwrite, epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr,
                            tower_pretrain_epochs=tower_pretrain_epochs, tower_lr_scale=tower_lr_scale, seed=seed,
                            threads=threads, image_size=image_size, turn2=turn2.value,
                            turn2_history=turn2_history, turn2_context=turn2_context,
                            tower_targets=tower_targets.value)
    run_training(train_mcm, config, out, (MCMDataError,))


def eval_mcm_command(
    checkpoint: Path = typer.Option(..., help="MCM checkpoint (a run directory or its model/)"),
    data: Path = typer.Option(..., help="directory from `phoenix corrections export`"),
    split: Split = typer.Option(Split.heldout, help="heldout or train"),
    decoding: Decoding = typer.Option(Decoding.scored, help="scored or greedy"),
    out: Optional[Path] = typer.Option(None, help="report and confusion PNG (default CHECKPOINT/eval)"),
    limit: Optional[int] = typer.Option(None, min=1),
    threads: int = typer.Option(1, min=1, max=64),
    threshold: Optional[float] = typer.Option(
        None, min=0.01, max=0.99, help="scored: flag a failure when P(Yes) reaches this (default: the checkpoint's, "
        "see --calibrate; else 0.5)"),
    calibrate: bool = typer.Option(
        False, help="scored: write the threshold of best F-beta (--calibrate-beta) on this split into the checkpoint, "
        "the one correctors and the server then use (choose it on held-out episodes, never on the evaluation seeds)"),
    calibrate_beta: float = typer.Option(
        CALIBRATION_BETA, min=0.1, max=4.0, help="--calibrate: F-beta's beta; under 1 weighs precision more. In closed "
        "loop a false alarm replaces a right instruction and can repeat tick after tick, a miss leaves the MPM's own "
        "(docs/benchmarks.md, session 31); 1 is F1"),
) -> None:
    """Failure detection P/R/F1, failure-type accuracy, corrected top-1, repeats of the proposal."""
    if not checkpoint.is_dir():
        fail(f"{checkpoint}: no such checkpoint directory")
    _require_export(data)
    if calibrate and decoding is not Decoding.scored:
        fail("--calibrate: only scored decoding has a failure threshold (P(Yes)) to choose")
    import torch

    from phoenix.mllm.checkpoint import CheckpointError
    from services.mcm.data import MCMDataError
    from services.mcm.evaluation import best_threshold, calibrate as write_threshold, evaluate_mcm

    torch.set_num_threads(threads)
    try:
        r = evaluate_mcm(checkpoint, data, split.value, decoding.value, out or checkpoint / "eval", limit, threshold=threshold)
    except (CheckpointError, MCMDataError, ValueError) as exc:
        fail(str(exc))

    def pct(x):
        return "n/a" if x is None else f"{x:.1%}"

    console.print(f"{split.value} ({decoding.value}, threshold {r.threshold:g}): {r.records} records, {r.failures} failures")
    console.print(f"  detection precision {pct(r.precision)}, recall {pct(r.recall)}, F1 {pct(r.f1)}")
    console.print(f"  failure type {pct(r.type_accuracy)}; corrected top-1 {pct(r.corrected_top1)} "
                  f"(on flagged {pct(r.corrected_top1_flagged)}); repeats the proposal {pct(r.repeats_proposal)}")
    if r.corrected_top1_forced is not None:
        console.print(f"  corrected top-1 with the second turn on every true failure (a perfect detector): "
                      f"{pct(r.corrected_top1_forced)}")
    best = best_threshold(r.detection_curve)
    if best is not None:
        console.print(f"  detection against the threshold: {r.detection_curve_png} (best F1 on this split "
                      f"{pct(best['f1'])} at {best['threshold']:g}; chosen on it, so not a held-out figure)")
    if r.correction_misses:
        console.print("  corrections against the corrector's, by how they differ: "
                      + ", ".join(f"{k} {pct(v)}" for k, v in r.correction_misses.items()))
        console.print(f"  reference without a model: the proposal with the corrector's gripper state, top-1 "
                      f"{pct(r.gripper_only_top1)}")
    if len(r.per_source) > 1:
        for source, d in r.per_source.items():
            if d["failures"]:
                console.print(f"  {source}: {d['records']} records, {d['failures']} failures, precision "
                              f"{pct(d['precision'])}, recall {pct(d['recall'])}, F1 {pct(d['f1'])}")
            else:  # expert ticks: nothing to recall, only false alarms
                console.print(f"  {source}: {d['records']} records, no failures, false alarms {d['false_alarms']} "
                              f"({pct(d['false_alarms'] / d['records'])})")
    console.print(f"  p50 {r.ms_p50:.1f} ms per record; confusion {r.confusion_png}")
    if calibrate:
        chosen = best_threshold(r.detection_curve, calibrate_beta)
        if chosen is None:
            fail(f"--calibrate: no failure on the {split.value} split to choose a threshold by")
        try:
            model_dir = write_threshold(checkpoint, chosen, data, split.value)
        except CheckpointError as exc:
            fail(str(exc))
        console.print(f"calibrated: {model_dir} now flags a failure at P(Yes) >= {chosen['threshold']:g} "
                      f"(best F{calibrate_beta:g} {pct(chosen['fbeta'])}: precision {pct(chosen['precision'])}, "
                      f"recall {pct(chosen['recall'])}, F1 {pct(chosen['f1'])} on {data} {split.value})")


def serve_mcm(
    host: HostOption = "127.0.0.1",
    port: int = typer.Option(8002),
    checkpoint: Optional[Path] = typer.Option(None, help="local backend: the MCM checkpoint"),
    backend: BackendOption = Backend.local,
    decoding: Decoding = typer.Option(Decoding.scored, help="default decoding of /v1/correct (local backend)"),
    threads: ServeThreadsOption = 1,
    max_batch: MaxBatchOption = MLLM_BATCH.max_batch,
    batch_window_ms: BatchWindowOption = MLLM_BATCH.window_ms,
    batch_workers: BatchWorkersOption = MLLM_BATCH.workers,
    served_model_name: ServedNameOption = None,
    base_url: BaseUrlOption = None,
    model: ModelOption = None,
    api_key_env: ApiKeyEnvOption = None,
    timeout: TimeoutOption = 5.0,
    choice_field: ChoiceFieldOption = ChoiceField.structured_outputs,
    min_similarity: MinSimilarityOption = 0.5,
    auth_token_env: AuthTokenEnvOption = None,
    insecure: InsecureOption = False,
) -> None:
    """The motion correction module server."""
    fields = server_fields(
        host=host, auth_token_env=auth_token_env, insecure=insecure, backend=backend, checkpoint=checkpoint,
        decoding=decoding, threads=threads, max_batch=max_batch, batch_window_ms=batch_window_ms,
        batch_workers=batch_workers, served_model_name=served_model_name, base_url=base_url, model=model,
        api_key_env=api_key_env, timeout=timeout, choice_field=choice_field, min_similarity=min_similarity,
        trained_by="phoenix train mcm")
    from services.mcm.server import MCMServerConfig, create_app

    serve(create_app, MCMServerConfig(**fields), host, port)


def register(groups: dict[str, typer.Typer]) -> None:
    groups["train"].command("mcm")(train_mcm_command)
    groups["eval"].command("mcm")(eval_mcm_command)
    groups["serve"].command("mcm")(serve_mcm)
