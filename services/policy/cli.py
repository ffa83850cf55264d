"""`phoenix train policy` and `phoenix serve policy` (the rollouts, `phoenix eval policy`, live in
orchestrator/: they need the simulator too). torch is imported inside the commands, so
`phoenix --help` stays fast."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from phoenix.batching import MAX_BATCH_HELP, WINDOW_HELP, WORKERS_HELP, BatchSettings
from phoenix.console import exposure_token, SEVERAL_FILES, console, err_console, fail, with_trailing_files
from phoenix.sessions import PER_CLIENT_HELP, RECLAIM_HELP


def _user_errors() -> tuple[type[Exception], ...]:
    from phoenix.robomimic_io import DatasetError
    from services.policy.checkpoint import CheckpointError
    from services.policy.configuration import ConfigError

    return DatasetError, CheckpointError, ConfigError


def train_policy(
    ctx: typer.Context,
    data: list[Path] = typer.Option(..., "--data", help="robomimic HDF5 file(s) with motion_index; several tasks train one multi-task policy"),
    out: Path = typer.Option(..., help="checkpoint directory (written every --checkpoint-every steps and at the end)"),
    preset: str = typer.Option("cpu", help="model size: 'cpu' (2 cores, minutes) or 'paper' (the released configuration, for a GPU)"),
    steps: Optional[int] = typer.Option(None, min=1, help="total optimizer steps (default: the preset's)"),
    batch_size: Optional[int] = typer.Option(None, min=1, max=4096),
    lr: Optional[float] = typer.Option(None, min=1e-7, max=1.0),
    seed: int = typer.Option(0, min=0, help="fixes initial weights, batch order and noise: same seed, same run"),
    checkpoint_every: Optional[int] = typer.Option(None, min=1),
    threads: Optional[int] = typer.Option(None, min=1, max=256, help="torch threads (default: the cores idle at the start)"),
    max_demos: Optional[int] = typer.Option(None, min=1, help="use at most this many demos of each file"),
    condition: Optional[str] = typer.Option(None, help="'separate' (the paper's) or 'concat' (ablation: one global condition)"),
    history: Optional[int] = typer.Option(None, min=1, max=16, help="observation frames H (default: the preset's)"),
    resume: bool = typer.Option(False, help="continue the checkpoint in --out (its config wins; --steps may extend it)"),
    overwrite: bool = typer.Option(False, help="replace an existing checkpoint in --out"),
    quiet: bool = typer.Option(False, help="no progress bar"),
) -> None:
    """Train the motion-conditioned diffusion policy on annotated demonstrations.

    Several files may follow one --data (--data a.hdf5 b.hdf5) or each have their own --data.
    """
    paths = with_trailing_files(ctx, data)
    import torch  # noqa: F401 (fail fast with a clear message if the ML stack is missing)

    from services.policy.checkpoint import CONFIG_FILE
    from services.policy.configuration import preset as make_preset
    from services.policy.training import TrainingWorkspace

    errors = _user_errors()
    try:
        model_cfg, train_cfg = make_preset(preset)
        for name, value in (("steps", steps), ("batch_size", batch_size), ("lr", lr), ("checkpoint_every", checkpoint_every),
                            ("threads", threads), ("max_demos_per_file", max_demos)):
            if value is not None:
                setattr(train_cfg, name, value)
        train_cfg.seed = seed
        if condition is not None:
            model_cfg.condition_mode = condition  # type: ignore[assignment]
        if history is not None:
            model_cfg.history = history
        model_cfg.validate()
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            fail(f"--data: no such file: {', '.join(missing)}")
        if (out / CONFIG_FILE).exists() and not (resume or overwrite):
            fail(f"--out: {out} already holds a checkpoint; pass --resume to continue it or --overwrite to replace it")
        if resume and not (out / CONFIG_FILE).exists():
            fail(f"--resume: no checkpoint in {out} to resume")
        workspace = TrainingWorkspace(model_cfg, train_cfg, paths, out, resume=resume, progress=not quiet)
        d = workspace.demos
        console.print(
            f"{len(d)} samples from {sum(s.demos for s in d.sources)} demos ({', '.join(d.tasks)}); preset {workspace.cfg.preset}, "
            f"H={workspace.cfg.history}, {workspace.tcfg.steps} steps x batch {workspace.tcfg.batch_size}, "
            f"{workspace.tcfg.threads} threads" + (f", resuming at step {workspace.start_step}" if resume else "")
        )
        result = workspace.run()
    except errors as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        err_console.print(f"interrupted; the checkpoint in {out} is saved: continue with --resume")
        raise typer.Exit(130)
    console.print(
        f"trained to step {result.steps}: loss {result.final_loss:.4f}, {result.seconds:.0f} s this run, "
        f"{result.samples_per_s:.0f} samples/s -> {out} ({result.checkpoint_id}); loss curve {out / 'loss.png'}"
    )


def serve_policy(
    checkpoint: Path = typer.Option(..., help="checkpoint directory from `phoenix train policy`"),
    host: str = typer.Option("127.0.0.1"),
    port: int = typer.Option(8003),
    max_sessions: int = typer.Option(64, min=1, max=10_000),
    idle_timeout: float = typer.Option(600.0, min=1.0, help="seconds before an idle session's history is dropped"),
    max_sessions_per_client: Optional[int] = typer.Option(None, min=1, help=PER_CLIENT_HELP),
    reclaim_idle: float = typer.Option(60.0, min=0.0, help=RECLAIM_HELP),
    threads: int = typer.Option(1, min=1, max=256, help="torch threads (a chunk is ~150 tiny ops: 1 is usually fastest)"),
    max_batch: int = typer.Option(32, min=1, max=1024, help=MAX_BATCH_HELP),
    batch_window_ms: float = typer.Option(2.0, min=0.0, max=1000.0, help=WINDOW_HELP),
    batch_workers: int = typer.Option(1, min=1, max=64, help=WORKERS_HELP),
    frame_cache: int = typer.Option(4096, min=0, max=1_000_000,
                                    help="encoded frames kept for reuse while they stay in a session's history (0: off)"),
    eager: bool = typer.Option(False, envvar="PHOENIX_POLICY_EAGER",
                               help="run without TorchScript (slower; for debugging and comparison)"),
    auth_token_env: Optional[str] = typer.Option(None, help="environment variable holding a bearer token every route but /healthz requires"),
    insecure: bool = typer.Option(False, help="allow a non-loopback --host without a token"),
) -> None:
    """The policy server: POST /v1/act -> a chunk of actions."""
    token = exposure_token(host, auth_token_env, insecure)
    from phoenix.serving import run_server

    from services.policy.server import PolicyServerConfig, create_app

    try:
        app = create_app(PolicyServerConfig(checkpoint, max_sessions, idle_timeout, threads,
                                            BatchSettings(max_batch, batch_window_ms, batch_workers), max_sessions_per_client,
                                            reclaim_idle, frame_cache=frame_cache, eager=eager, auth_token=token))
    except _user_errors() as exc:
        fail(str(exc))
    run_server(app, host, port)


def register(groups: dict[str, typer.Typer]) -> None:
    groups["train"].command("policy", context_settings=SEVERAL_FILES)(train_policy)
    groups["serve"].command("policy")(serve_policy)
