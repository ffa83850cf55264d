"""What the MLLM servers' `train` and `serve` commands share: their common options, declared
once; the checks of a training run's arguments; running a training with its errors turned into
clear exits; and the server configuration from the serve options, checked before anything loads."""

from __future__ import annotations

import os
from collections.abc import Callable
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from phoenix.batching import MAX_BATCH_HELP, WINDOW_HELP, WORKERS_HELP, BatchSettings
from phoenix.console import console, err_console, exposure_token, fail


class Preset(str, Enum):
    cpu = "cpu"
    paper = "paper"


class Decoding(str, Enum):
    scored = "scored"
    greedy = "greedy"


class Split(str, Enum):
    heldout = "heldout"
    train = "train"


class Backend(str, Enum):
    local = "local"
    openai = "openai"


class ChoiceField(str, Enum):
    structured_outputs = "structured_outputs"
    guided_choice = "guided_choice"
    none = "none"


# -- `train mpm|mcm` options ---------------------------------------------------------------------
PresetOption = Annotated[Preset, typer.Option(help="cpu: small LLaVA from configs; paper: LoRA on --base")]
BaseOption = Annotated[Optional[Path], typer.Option(help="paper preset: a local LLaVA-1.5 checkpoint directory")]
ResumeOption = Annotated[bool, typer.Option(help="continue OUT from its latest checkpoint (its own schedule)")]
OverwriteOption = Annotated[bool, typer.Option(help="replace a non-empty OUT")]
EpochsOption = Annotated[Optional[int], typer.Option(min=1, help="override the preset's epochs")]
MaxStepsOption = Annotated[Optional[int], typer.Option(min=1, help="stop after this many optimizer steps")]
BatchSizeOption = Annotated[Optional[int], typer.Option(min=1, help="override the preset's global batch size")]
LrOption = Annotated[Optional[float], typer.Option(min=0.0, help="override the preset's learning rate")]
TrainThreadsOption = Annotated[int, typer.Option(
    min=0, max=64, help="torch CPU threads (1 is fastest on 2 shared cores); 0: the cores idle at the start")]
TowerEpochsOption = Annotated[Optional[int], typer.Option(
    min=0, help="cpu preset: epochs of classifier pretraining of the new vision tower before the LLaVA")]
TowerLrScaleOption = Annotated[Optional[float], typer.Option(
    min=0.0, max=1.0, help="cpu preset: the vision tower's learning rate in the LLaVA stage, as a fraction of --lr")]


def check_training_run(out: Path, preset: Preset, base: Path | None, init_from: Path | None, resume: bool,
                       overwrite: bool) -> None:
    """The argument checks of `train mpm|mcm`, before torch loads: a mistake is reported at once."""
    if resume and init_from is not None:
        fail("--resume continues OUT's own checkpoints; it cannot be combined with --init-from")
    if preset == Preset.paper and base is None and init_from is None and not resume:
        fail("the paper preset fine-tunes a LLaVA-1.5 checkpoint: pass --base DIR (a local directory; nothing is downloaded)")
    if out.is_dir() and any(out.iterdir()) and not (resume or overwrite):
        fail(f"{out} is not empty; pass --resume to continue it or --overwrite to replace it")
    for name, path in (("--base", base), ("--init-from", init_from)):
        if path is not None and not path.is_dir():
            fail(f"{name} {path}: no such checkpoint directory")


# -- `serve mpm|mcm` options ---------------------------------------------------------------------
HostOption = Annotated[str, typer.Option(help="address to bind (loopback by default; another needs a token or --insecure)")]
BackendOption = Annotated[Backend, typer.Option(help="local: our checkpoint; openai: an OpenAI-compatible MLLM server")]
ServeThreadsOption = Annotated[int, typer.Option(
    min=1, max=64, help="torch CPU threads (1 is fastest for the cpu preset on shared cores)")]
MaxBatchOption = Annotated[int, typer.Option(min=1, max=1024, help=MAX_BATCH_HELP + " (scored decoding, local backend)")]
BatchWindowOption = Annotated[float, typer.Option(min=0.0, max=1000.0, help=WINDOW_HELP)]
BatchWorkersOption = Annotated[int, typer.Option(min=1, max=64, help=WORKERS_HELP + " (scored decoding, local backend)")]
ServedNameOption = Annotated[Optional[str], typer.Option(help="model name on /v1/models and /v1/chat/completions")]
BaseUrlOption = Annotated[Optional[str], typer.Option(help="openai backend: e.g. http://host:8000/v1")]
ModelOption = Annotated[Optional[str], typer.Option(help="openai backend: the upstream model name")]
ApiKeyEnvOption = Annotated[Optional[str], typer.Option(help="openai backend: environment variable holding the API key")]
TimeoutOption = Annotated[float, typer.Option(min=0.05, help="openai backend: seconds to wait for the upstream")]
ChoiceFieldOption = Annotated[ChoiceField, typer.Option(
    help="openai backend: how to ask for the vocabulary as a constrained choice (vLLM >= 0.12: structured_outputs)")]
MinSimilarityOption = Annotated[float, typer.Option(
    min=0.0, max=1.0, help="openai backend: replies snapped below this are refused")]
AuthTokenEnvOption = Annotated[Optional[str], typer.Option(
    help="environment variable holding a bearer token every route but /healthz requires")]
InsecureOption = Annotated[bool, typer.Option(help="allow a non-loopback --host without a token")]


def run_training(train: Callable, config, out: Path, errors: tuple[type[Exception], ...]) -> None:
    """train(config), then one line of results; a known error exits 2, Ctrl-C keeps the checkpoint."""
    from phoenix.mllm.checkpoint import CheckpointError
    from phoenix.mllm.training import TrainingError

    try:
        result = train(config)
    except (TrainingError, CheckpointError, *errors) as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        err_console.print(f"interrupted; a checkpoint was saved: continue with --resume --out {out}")
        raise typer.Exit(130)
    val = f", held-out loss {result.val_loss:.4f}" if result.val_loss is not None else ""
    console.print(f"{result.steps}/{result.total_steps} steps in {result.seconds:.0f} s ({result.samples_per_s:.1f} samples/s), "
                  f"final loss {result.final_loss:.4f}{val} -> {result.model_dir}; loss curve {out / 'loss_curve.png'}")


def backend_api_key(backend: str, checkpoint: Path | None, base_url: str | None, model: str | None,
                    api_key_env: str | None, trained_by: str) -> str | None:
    """Check a server's backend options (exit 2 naming the option); the upstream's API key."""
    if backend == "local" and checkpoint is None:
        fail(f"the local backend needs --checkpoint DIR (train one with `{trained_by}`)")
    if backend == "local" and not checkpoint.is_dir():
        fail(f"{checkpoint}: no such checkpoint directory")
    if backend == "openai" and (not base_url or not model):
        fail("the openai backend needs --base-url URL and --model NAME")
    if backend == "openai" and not base_url.startswith(("http://", "https://")):
        fail(f"--base-url must start with http:// or https://, got {base_url!r}")
    if not api_key_env:
        return None
    api_key = os.environ.get(api_key_env)
    if not api_key:
        fail(f"--api-key-env {api_key_env}: that environment variable is not set")
    return api_key


def server_fields(*, host: str, auth_token_env: str | None, insecure: bool, backend: Backend, checkpoint: Path | None,
                  decoding: Decoding, threads: int, max_batch: int, batch_window_ms: float, batch_workers: int,
                  served_model_name: str | None, base_url: str | None, model: str | None, api_key_env: str | None,
                  timeout: float, choice_field: ChoiceField, min_similarity: float, trained_by: str) -> dict:
    """The `MLLMServerConfig` fields from the serve options, each checked (exit 2 naming the option)."""
    token = exposure_token(host, auth_token_env, insecure)
    api_key = backend_api_key(backend.value, checkpoint, base_url, model, api_key_env, trained_by)
    return dict(auth_token=token, backend=backend.value, checkpoint=checkpoint, decoding=decoding.value, threads=threads,
                served_model_name=served_model_name, base_url=base_url, remote_model=model, api_key=api_key,
                timeout_s=timeout, choice_field=choice_field.value, min_similarity=min_similarity,
                batch=BatchSettings(max_batch, batch_window_ms, batch_workers))


def serve(create_app, config, host: str, port: int) -> None:
    """Build the app (a bad checkpoint or backend exits 2 with the reason) and run it."""
    from phoenix.serving import run_server

    from phoenix.mllm.checkpoint import CheckpointError

    try:
        app = create_app(config)
    except (CheckpointError, ValueError) as exc:
        fail(str(exc))
    run_server(app, host, port)
