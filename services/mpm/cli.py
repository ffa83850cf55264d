"""MPM commands for the `phoenix` CLI: `data mpm`, `train mpm`, `eval mpm`, `serve mpm`.

Heavy imports (torch, transformers) happen inside the commands so `phoenix --help` stays fast.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from phoenix.console import SEVERAL_FILES, console, fail, with_trailing_files
from phoenix.mllm.cli_support import (
    ApiKeyEnvOption, AuthTokenEnvOption, Backend, BackendOption, BaseOption, BaseUrlOption, BatchSizeOption,
    BatchWindowOption, BatchWorkersOption, ChoiceField, ChoiceFieldOption, Decoding, EpochsOption, HostOption,
    InsecureOption, LrOption, MaxBatchOption, MaxStepsOption, MinSimilarityOption, ModelOption, OverwriteOption, Preset,
    PresetOption, ResumeOption, ServedNameOption, Split, ServeThreadsOption, TimeoutOption, TowerEpochsOption,
    TowerLrScaleOption, TrainThreadsOption, check_training_run, run_training, serve, server_fields,
)
from phoenix.mllm.server_config import MLLM_BATCH
from rich.table import Table


class EvalDecoding(str, Enum):
    scored = "scored"
    greedy = "greedy"
    both = "both"


def _require_dataset(data: Path) -> None:
    if not (data / "dataset.json").is_file():
        fail(f"{data}: no dataset.json; build the dataset with `phoenix data mpm`")


def build_mpm_data(
    ctx: typer.Context,
    demos: list[Path] = typer.Option(..., "--demos", help="annotated robomimic HDF5 file(s): --demos a.hdf5 b.hdf5, or one flag each"),
    out: Path = typer.Option(..., help="output dataset directory"),
    image_size: int = typer.Option(64, min=8, max=1024, help="MLLM image size in pixels (square)"),
    heldout_fraction: float = typer.Option(0.2, min=0.0, max=0.95, help="fraction of each file's demos held out"),
    seed: int = typer.Option(0, help="seed of the held-out demo choice"),
    camera: str = typer.Option("agentview", help="camera whose images the MPM sees"),
    train_stride: Optional[int] = typer.Option(
        None, min=1, help="step spacing of training frames (default: the 5 Hz ticks; 1 adds the frames between, "
        "4x the frames and the most accurate MPMs measured)"
    ),
    task_text: Optional[str] = typer.Option(None, help="task description for files that carry none"),
    overwrite: bool = typer.Option(False, help="replace OUT if it is an MPM dataset"),
    corrections: Optional[list[Path]] = typer.Option(
        None, "--corrections", help="correction dataset(s) whose rollout records join training with their corrected "
        "instruction (the co-trained MPM: corrections learned without an MCM)"),
    labels: str = typer.Option(
        "motion_index", help="per-step instruction dataset of each demo: motion_index (trajectory annotation) "
        "or motion_index_oracle (`phoenix demos relabel`)",
    ),
    label_lead: int = typer.Option(0, min=0, max=16, help="label each frame with the instruction of the step this "
                                   "many later (an MPM for the realtime clock's plan lead); 0: its own"),
) -> None:
    """Build the MPM's LLaVA conversation data from annotated demonstrations."""
    from phoenix.robomimic_io import DatasetError
    from services.mpm.data import BuildConfig, build_mpm_dataset

    demos = with_trailing_files(ctx, demos)
    cfg = BuildConfig(tuple(demos), out, image_size, heldout_fraction, seed, camera, train_stride, task_text, overwrite, labels,
                      tuple(corrections or ()), label_lead=label_lead)
    try:
        summary = build_mpm_dataset(cfg)
    except DatasetError as exc:
        fail(str(exc))
    table = Table("file", "task", "demos", "held-out demos", "source px", "upscaled")
    for s in summary.sources:
        table.add_row(Path(s.path).name, s.description, str(s.demos), str(len(s.heldout_demos)), str(s.image_size),
                      "yes" if s.upscaled else "no")
    console.print(table)
    for s in summary.sources:
        if s.upscaled:
            console.print(f"[yellow]warning:[/] {s.path} images ({s.image_size} px) were upsampled to {summary.image_size} px; "
                          f"collect demos with --image-size {summary.image_size} for sharper frames")
    console.print(f"train {summary.counts['train']} samples, held-out {summary.counts['heldout']} samples, "
                  f"{len(summary.histogram['train'])} distinct instructions, {summary.seconds:.1f} s -> {out}")


def train_mpm_command(
    data: Path = typer.Option(..., help="dataset directory from `phoenix data mpm`"),
    out: Path = typer.Option(..., help="run directory (checkpoints/, model/, loss_curve.png)"),
    preset: PresetOption = Preset.cpu,
    base: BaseOption = None,
    init_from: Optional[Path] = typer.Option(None, help="start from an earlier MPM checkpoint (lifelong learning)"),
    resume: ResumeOption = False,
    overwrite: OverwriteOption = False,
    epochs: EpochsOption = None,
    max_steps: MaxStepsOption = None,
    batch_size: BatchSizeOption = None,
    lr: LrOption = None,
    seed: int = typer.Option(0),
    threads: TrainThreadsOption = 1,
    tower_pretrain_epochs: TowerEpochsOption = None,
    tower_lr_scale: TowerLrScaleOption = None,
) -> None:
    """Train the motion prediction module."""
    check_training_run(out, preset, base, init_from, resume, overwrite)
    _require_dataset(data)

    from phoenix.robomimic_io import DatasetError
    from services.mpm.training import MPMTrainConfig, train_mpm

    config = MPMTrainConfig(
        data=data, out=out, preset=preset.value, base=base, init_from=init_from, resume=resume, overwrite=overwrite,
        epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, tower_pretrain_epochs=tower_pretrain_epochs,
        tower_lr_scale=tower_lr_scale, seed=seed, threads=threads,
    )
    run_training(train_mpm, config, out, (DatasetError,))


def eval_mpm_command(
    checkpoint: Path = typer.Option(..., help="MPM checkpoint (a run directory or its model/)"),
    data: Path = typer.Option(..., help="dataset directory from `phoenix data mpm`"),
    split: Split = typer.Option(Split.heldout, help="heldout or train"),
    decoding: EvalDecoding = typer.Option(EvalDecoding.scored, help="scored, greedy, or both"),
    out: Optional[Path] = typer.Option(None, help="where the report and confusion matrix go (default CHECKPOINT/eval)"),
    limit: Optional[int] = typer.Option(None, min=1, help="evaluate only the first N samples"),
    threads: int = typer.Option(1, min=1, max=64),
) -> None:
    """Held-out top-1, direction-part and gripper-part accuracy, and a confusion matrix."""
    if not checkpoint.is_dir():
        fail(f"{checkpoint}: no such checkpoint directory")
    _require_dataset(data)
    from phoenix.mllm.checkpoint import CheckpointError
    from phoenix.robomimic_io import DatasetError
    from services.mpm.evaluation import evaluate_mpm

    out = out or (checkpoint / "eval")
    modes = ["scored", "greedy"] if decoding == EvalDecoding.both else [decoding.value]
    table = Table("decoding", "samples", "top-1", "direction", "gripper", "majority baseline", "in vocabulary", "ms/sample")
    for mode in modes:
        try:
            r = evaluate_mpm(checkpoint, data, split.value, mode, out, limit, threads)
        except (CheckpointError, DatasetError, ValueError) as exc:
            fail(str(exc))
        table.add_row(mode, str(r.samples), f"{r.top1:.1%}", f"{r.direction_accuracy:.1%}", f"{r.gripper_accuracy:.1%}" if r.gripper_accuracy is not None else "-",
                      f"{r.majority_baseline:.1%}", f"{r.in_vocabulary_rate:.1%}", f"{r.mean_ms:.1f}")
        for task, t in r.per_task.items():
            console.print(f"  {mode} · {task}: top-1 {t['top1']:.1%} over {t['samples']} samples")
    console.print(table)
    console.print(f"reports and confusion matrices -> {out}")


def serve_mpm(
    host: HostOption = "127.0.0.1",
    port: int = typer.Option(8001),
    checkpoint: Optional[Path] = typer.Option(None, help="local backend: the MPM checkpoint"),
    backend: BackendOption = Backend.local,
    decoding: Decoding = typer.Option(Decoding.scored, help="default decoding of /v1/motion (local backend)"),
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
    allow_reload: bool = typer.Option(
        False, help="allow POST /v1/admin/reload (another checkpoint without a restart) without a token; with "
        "--auth-token-env it is allowed to holders of the token"),
) -> None:
    """The motion prediction module server."""
    fields = server_fields(
        host=host, auth_token_env=auth_token_env, insecure=insecure, backend=backend, checkpoint=checkpoint,
        decoding=decoding, threads=threads, max_batch=max_batch, batch_window_ms=batch_window_ms,
        batch_workers=batch_workers, served_model_name=served_model_name, base_url=base_url, model=model,
        api_key_env=api_key_env, timeout=timeout, choice_field=choice_field, min_similarity=min_similarity,
        trained_by="phoenix train mpm")
    from services.mpm.server import MPMServerConfig, create_app

    serve(create_app, MPMServerConfig(allow_reload=allow_reload, **fields), host, port)


def register(groups: dict[str, typer.Typer]) -> None:
    groups["data"].command("mpm", context_settings=SEVERAL_FILES)(build_mpm_data)
    groups["train"].command("mpm")(train_mpm_command)
    groups["eval"].command("mpm")(eval_mpm_command)
    groups["serve"].command("mpm")(serve_mpm)
