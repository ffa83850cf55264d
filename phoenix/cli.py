"""The `phoenix` command line: the entry point, `annotate`, `up`, and the registry of the
services' commands.

This module imports no service: each service with commands ships `services/<name>/cli.py` with
`register(groups: dict[str, typer.Typer])`, loaded here by name (SERVICE_CLIS, importlib) and
importing its heavy modules inside its commands, so `phoenix --help` stays fast and a command
only loads what it runs. A listed module that does not exist yet is skipped."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Optional

import typer

from phoenix.console import console, fail

os.environ.setdefault("MUJOCO_GL", "egl")

app = typer.Typer(help="Phoenix: motion-based self-reflection for robot action correction.", no_args_is_help=True)
serve_app = typer.Typer(help="Run a service as a local process.", no_args_is_help=True)
train_app = typer.Typer(help="Train a model.", no_args_is_help=True)
eval_app = typer.Typer(help="Evaluate a model.", no_args_is_help=True)
data_app = typer.Typer(help="Build training data for a model.", no_args_is_help=True)
app.add_typer(serve_app, name="serve")
app.add_typer(train_app, name="train")
app.add_typer(eval_app, name="eval")
app.add_typer(data_app, name="data")

# Each service that has commands ships `services/<name>/cli.py` with
# `register(groups: dict[str, typer.Typer])`, importing its heavy modules inside the commands.
SERVICE_CLIS = ("services.simulator.cli", "services.policy.cli", "services.mpm.cli", "services.mcm.cli", "orchestrator.cli",
               "orchestrator.serve_cli", "orchestrator.lifelong_cli")

# Read by services/simulator/robosuite_log.py (and inherited by worker subprocesses).
VERBOSE_ENV = "PHOENIX_VERBOSE"


@app.callback()
def main(
    verbose: bool = typer.Option(False, "--verbose", help="show robosuite's own log lines (controller warnings, INFO)"),
) -> None:
    """Phoenix: motion-based self-reflection for robot action correction."""
    if verbose:
        os.environ[VERBOSE_ENV] = "1"


@app.command()
def annotate(
    files: list[Path] = typer.Argument(..., help="robomimic-format HDF5 files to annotate in place"),
    threshold: float = typer.Option(0.3, help="dominant-axis threshold on the 4-step xyz sum (paper 0.3, released code 0.4)"),
    window: int = typer.Option(4, min=1, help="actions per instruction (20 Hz -> 5 Hz)"),
) -> None:
    """Write per-step motion instructions (`motion_index`) and the vocabulary into robomimic files."""
    from phoenix.robomimic_io import DatasetError, annotate_file

    for path in files:
        try:
            steps = annotate_file(path, threshold, window)
        except DatasetError as exc:
            fail(str(exc))
        console.print(f"{path}: annotated {len(steps)} demos, {sum(steps.values())} steps (threshold {threshold})")


@app.command()
def up(
    services: Optional[str] = typer.Option(None, help="comma-separated services to start (default: the simulator, "
                                           "every model whose checkpoint is given, and the orchestrator when the "
                                           "policy and MPM are among them)"),
    host: str = typer.Option("127.0.0.1"),
    log_dir: Path = typer.Option(Path("runs/logs"), help="one log file per service"),
    privileged: bool = typer.Option(True, help="simulator: expose task phases and the oracle for the scripted corrector"),
    policy_checkpoint: Optional[Path] = typer.Option(None, help="policy checkpoint directory"),
    mpm_checkpoint: Optional[Path] = typer.Option(None, help="MPM model directory"),
    mcm_checkpoint: Optional[Path] = typer.Option(None, help="MCM model directory"),
    run_dir: Path = typer.Option(Path("runs/orchestrator"), help="orchestrator: its correction log and frames"),
) -> None:
    """Start the services as local processes (the no-Docker equivalent of `docker compose up`)."""
    import time

    from phoenix.launcher import DEFAULT_PORTS, ServiceProcess

    checkpoints = {"policy": policy_checkpoint, "mpm": mpm_checkpoint, "mcm": mcm_checkpoint}
    try:
        plan = up_plan(services, host, privileged, checkpoints, run_dir)
    except ValueError as exc:
        fail(str(exc))
    log_dir.mkdir(parents=True, exist_ok=True)
    running = []
    try:
        for name, args in plan:
            console.print(f"starting {name} ...")
            running.append(ServiceProcess(["serve", name, *args], port=DEFAULT_PORTS[name], host=host,
                                          log_path=log_dir / f"{name}.log"))
            console.print(f"  {name}: {running[-1].url}  (log {log_dir / f'{name}.log'})")
        console.print("all healthy; Ctrl-C stops them")
        while all(p.proc.poll() is None for p in running):
            time.sleep(1.0)
        fail("a service exited; see its log")
    except RuntimeError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        console.print("stopping ...")
    finally:
        for p in running:
            p.stop()


def up_plan(services: str | None, host: str, privileged: bool, checkpoints: dict[str, Path | None],
            run_dir: Path) -> list[tuple[str, list[str]]]:
    """What `phoenix up` starts, in order: (service, its `serve` arguments); ValueError naming the
    option at fault. By default the simulator, every model given, then the orchestrator when the
    policy and the MPM are there (last: it records the others' /v1/info as it starts)."""
    from phoenix.launcher import DEFAULT_PORTS

    extra: dict[str, list[str]] = {"simulator": ["--privileged"] if privileged else []}
    for name, path in checkpoints.items():
        if path is not None:
            if not path.is_dir():
                raise ValueError(f"--{name}-checkpoint: {path} is not a directory")
            extra[name] = ["--checkpoint", str(path)]
    names = [s for s in services.split(",") if s] if services else ["simulator", *(n for n, p in checkpoints.items() if p)]
    if not services and checkpoints.get("policy") and checkpoints.get("mpm"):
        names.append("orchestrator")
    unknown = [s for s in names if s not in DEFAULT_PORTS]
    if unknown:
        raise ValueError(f"unknown service(s) {unknown}; known: {', '.join(DEFAULT_PORTS)}")
    missing = [n for n in names if n in checkpoints and checkpoints[n] is None]
    if missing:
        raise ValueError(f"{', '.join(missing)}: pass --{missing[0]}-checkpoint DIR")
    # The orchestrator reaches the others where this command starts them.
    reach = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    extra["orchestrator"] = ["--run-dir", str(run_dir), *(
        arg for n in ("simulator", "policy", "mpm", "mcm") for arg in (f"--{n}", f"http://{reach}:{DEFAULT_PORTS[n]}"))]
    return [(name, extra.get(name, [])) for name in names]


def _register_service_commands() -> None:
    import importlib
    import importlib.util

    groups = {"serve": serve_app, "train": train_app, "eval": eval_app, "data": data_app, "root": app}
    for name in SERVICE_CLIS:
        try:
            found = importlib.util.find_spec(name) is not None
        except ModuleNotFoundError:  # the service package itself is not there yet
            found = False
        if found:
            importlib.import_module(name).register(groups)


_register_service_commands()


def run() -> None:
    """The `phoenix` command. SIGTERM (a script's `kill`, `docker stop`, a process manager) stops
    any command as Ctrl-C does: a training saves its resumable checkpoint, `phoenix up` stops its
    services, a collection keeps what it finished. So does SIGINT when a non-interactive shell
    started the command in the background with SIGINT ignored (`make demo`'s parallel stages)."""
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    app()


if __name__ == "__main__":
    run()
