"""MCM commands for the `phoenix` CLI: `train mcm`, `eval mcm`, `serve mcm`.

Heavy imports (torch, transformers) happen inside the commands so `phoenix --help` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from phoenix.batching import MAX_BATCH_HELP, WINDOW_HELP, WORKERS_HELP, BatchSettings
from phoenix.console import exposure_token, console, fail
from phoenix.mllm.cli_support import backend_api_key, run_training, serve


def _require_export(data: Path) -> None:
    if not (data / "meta.json").is_file() or not (data / "train.json").is_file():
        fail(f"--data {data}: not a correction export; make one with `phoenix corrections export DATASET --out DIR`")


def train_mcm_command(
    data: Path = typer.Option(..., help="directory from `phoenix corrections export`"),
    out: Path = typer.Option(..., help="run directory (checkpoints/, model/, loss_curve.png)"),
    preset: str = typer.Option("cpu", help="cpu: small LLaVA from configs; paper: LoRA on --base"),
    base: Optional[Path] = typer.Option(None, help="paper preset: a local LLaVA-1.5 checkpoint directory"),
    init_from: Optional[Path] = typer.Option(None, help="start from an MLLM checkpoint (its tokenizer must cover the MCM's text)"),
    resume: bool = typer.Option(False, help="continue OUT from its latest checkpoint (its own schedule)"),
    overwrite: bool = typer.Option(False, help="replace a non-empty OUT"),
    epochs: Optional[int] = typer.Option(None, min=1),
    max_steps: Optional[int] = typer.Option(None, min=1),
    batch_size: Optional[int] = typer.Option(None, min=1),
    lr: Optional[float] = typer.Option(None, min=0.0),
    tower_pretrain_epochs: Optional[int] = typer.Option(None, min=0, help="cpu preset: classifier pretraining of the tower"),
    tower_lr_scale: Optional[float] = typer.Option(None, min=0.0, max=1.0, help="cpu preset: the tower's rate in the LLaVA stage"),
    seed: int = typer.Option(0),
    threads: int = typer.Option(1, min=0, max=64, help="torch CPU threads; 0: the cores idle at the start"),
    image_size: int = typer.Option(64, min=8, max=1024, help="frames are resized to this (as `phoenix data mpm` does)"),
    turn2: str = typer.Option("failures", help="turn-2 samples from the failures (the paper's), or from every tick "
                              "whose oracle instruction was recorded ('all')"),
) -> None:
    """Train the motion correction module on correction data."""
    if turn2 not in ("failures", "all"):
        fail(f"--turn2: failures or all, got {turn2!r}")
    if preset not in ("cpu", "paper"):
        fail(f"--preset: must be cpu or paper, got {preset!r}")
    if resume and init_from is not None:
        fail("--resume continues OUT's own checkpoints; it cannot be combined with --init-from")
    if preset == "paper" and base is None and init_from is None and not resume:
        fail("the paper preset fine-tunes a LLaVA-1.5 checkpoint: pass --base DIR (nothing is downloaded)")
    _require_export(data)
    if out.is_dir() and any(out.iterdir()) and not (resume or overwrite):
        fail(f"{out} is not empty; pass --resume to continue it or --overwrite to replace it")
    for name, path in (("--base", base), ("--init-from", init_from)):
        if path is not None and not path.is_dir():
            fail(f"{name} {path}: no such checkpoint directory")
    from services.mcm.data import MCMDataError
    from services.mcm.training import MCMTrainConfig, train_mcm

    config = MCMTrainConfig(data=data, out=out, preset=preset, base=base, init_from=init_from, resume=resume,
                            overwrite=overwrite, epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr,
                            tower_pretrain_epochs=tower_pretrain_epochs, tower_lr_scale=tower_lr_scale, seed=seed,
                            threads=threads, image_size=image_size, turn2=turn2)
    run_training(train_mcm, config, out, (MCMDataError,))


def eval_mcm_command(
    checkpoint: Path = typer.Option(..., help="MCM checkpoint (a run directory or its model/)"),
    data: Path = typer.Option(..., help="directory from `phoenix corrections export`"),
    split: str = typer.Option("heldout", help="heldout or train"),
    decoding: str = typer.Option("scored", help="scored or greedy"),
    out: Optional[Path] = typer.Option(None, help="report and confusion PNG (default CHECKPOINT/eval)"),
    limit: Optional[int] = typer.Option(None, min=1),
    threads: int = typer.Option(1, min=1, max=64),
    threshold: float = typer.Option(0.5, min=0.01, max=0.99, help="scored: flag a failure when P(Yes) reaches this"),
) -> None:
    """Failure detection P/R/F1, failure-type accuracy, corrected top-1, repeats of the proposal."""
    if not checkpoint.is_dir():
        fail(f"{checkpoint}: no such checkpoint directory")
    if split not in ("heldout", "train"):
        fail(f"--split: heldout or train, got {split!r}")
    if decoding not in ("scored", "greedy"):
        fail(f"--decoding: scored or greedy, got {decoding!r}")
    _require_export(data)
    import torch

    from phoenix.mllm.checkpoint import CheckpointError
    from services.mcm.data import MCMDataError
    from services.mcm.evaluation import evaluate_mcm

    torch.set_num_threads(threads)
    try:
        r = evaluate_mcm(checkpoint, data, split, decoding, out or checkpoint / "eval", limit, threshold=threshold)
    except (CheckpointError, MCMDataError, ValueError) as exc:
        fail(str(exc))

    def pct(x):
        return "n/a" if x is None else f"{x:.1%}"

    console.print(f"{split} ({decoding}): {r.records} records, {r.failures} failures")
    console.print(f"  detection precision {pct(r.precision)}, recall {pct(r.recall)}, F1 {pct(r.f1)}")
    console.print(f"  failure type {pct(r.type_accuracy)}; corrected top-1 {pct(r.corrected_top1)} "
                  f"(on flagged {pct(r.corrected_top1_flagged)}); repeats the proposal {pct(r.repeats_proposal)}")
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


def serve_mcm(
    host: str = typer.Option("127.0.0.1"),
    port: int = typer.Option(8002),
    checkpoint: Optional[Path] = typer.Option(None, help="local backend: the MCM checkpoint"),
    backend: str = typer.Option("local", help="local: our checkpoint; openai: an OpenAI-compatible MLLM server"),
    decoding: str = typer.Option("scored", help="default decoding of /v1/correct (local backend)"),
    threads: int = typer.Option(1, min=1, max=64),
    max_batch: int = typer.Option(32, min=1, max=1024, help=MAX_BATCH_HELP + " (scored decoding, local backend)"),
    batch_window_ms: float = typer.Option(2.0, min=0.0, max=1000.0, help=WINDOW_HELP),
    batch_workers: int = typer.Option(1, min=1, max=64, help=WORKERS_HELP + " (scored decoding, local backend)"),
    served_model_name: Optional[str] = typer.Option(None, help="model name on /v1/models and /v1/chat/completions"),
    base_url: Optional[str] = typer.Option(None, help="openai backend: e.g. http://host:8000/v1"),
    model: Optional[str] = typer.Option(None, help="openai backend: the upstream model name"),
    api_key_env: Optional[str] = typer.Option(None, help="openai backend: environment variable holding the API key"),
    timeout: float = typer.Option(5.0, min=0.05, help="openai backend: seconds to wait for the upstream"),
    choice_field: str = typer.Option("structured_outputs", help="structured_outputs, guided_choice or none"),
    min_similarity: float = typer.Option(0.5, min=0.0, max=1.0),
    auth_token_env: Optional[str] = typer.Option(None, help="environment variable holding a bearer token every route but /healthz requires"),
    insecure: bool = typer.Option(False, help="allow a non-loopback --host without a token"),
) -> None:
    """The motion correction module server."""
    token = exposure_token(host, auth_token_env, insecure)
    if backend not in ("local", "openai"):
        fail(f"--backend: local or openai, got {backend!r}")
    if decoding not in ("scored", "greedy"):
        fail(f"--decoding: scored or greedy, got {decoding!r}")
    if choice_field not in ("structured_outputs", "guided_choice", "none"):
        fail(f"--choice-field: structured_outputs, guided_choice or none, got {choice_field!r}")
    api_key = backend_api_key(backend, checkpoint, base_url, model, api_key_env, "phoenix train mcm")
    from services.mcm.server import MCMServerConfig, create_app

    config = MCMServerConfig(auth_token=token, backend=backend, checkpoint=checkpoint, decoding=decoding, threads=threads,
                             served_model_name=served_model_name, base_url=base_url, remote_model=model, api_key=api_key,
                             timeout_s=timeout, choice_field=choice_field, min_similarity=min_similarity,
                             batch=BatchSettings(max_batch, batch_window_ms, batch_workers))
    serve(create_app, config, host, port)


def register(groups: dict[str, typer.Typer]) -> None:
    groups["train"].command("mcm")(train_mcm_command)
    groups["eval"].command("mcm")(eval_mcm_command)
    groups["serve"].command("mcm")(serve_mcm)
