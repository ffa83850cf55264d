"""What the MLLM servers' `train` and `serve` commands share: running a training with its
errors turned into clear exits, and checking the backend options before anything loads."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import typer

from phoenix.console import console, err_console, fail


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


def serve(create_app, config, host: str, port: int) -> None:
    """Build the app (a bad checkpoint or backend exits 2 with the reason) and run it."""
    from phoenix.serving import run_server

    from phoenix.mllm.checkpoint import CheckpointError

    try:
        app = create_app(config)
    except (CheckpointError, ValueError) as exc:
        fail(str(exc))
    run_server(app, host, port)
