"""`phoenix serve orchestrator`: the orchestrator server (orchestrator/server.py)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Optional

import typer

from phoenix.console import exposure_token, fail


def serve_orchestrator(
    host: str = typer.Option("127.0.0.1"),
    port: int = typer.Option(8000),
    simulator: Optional[str] = typer.Option(None, help="simulator URL (default PHOENIX_SIMULATOR_URL, else 127.0.0.1:8004; "
                                            "--privileged for the oracle method)"),
    policy: Optional[str] = typer.Option(None, help="policy server URL (PHOENIX_POLICY_URL, else 127.0.0.1:8003)"),
    mpm: Optional[str] = typer.Option(None, help="MPM server URL (PHOENIX_MPM_URL, else 127.0.0.1:8001)"),
    mcm: Optional[str] = typer.Option(None, help="MCM server URL (PHOENIX_MCM_URL, else 127.0.0.1:8002)"),
    config: Optional[Path] = typer.Option(None, help="JSON file with simulator/policy/mpm/mcm URLs and api_key"),
    run_dir: Optional[Path] = typer.Option(None, help="where the correction log and frames go (default runs/orchestrator)"),
    results: Optional[list[Path]] = typer.Option(None, help="a folder of evaluation tables and lifelong curves "
                                                 "(`phoenix eval table`, `phoenix lifelong`) for the console's review; "
                                                 "repeatable (the run directory is always searched)"),
    max_episodes: Optional[int] = typer.Option(None, min=1, max=64, help="episodes running at once (default 2)"),
    max_control_sessions: Optional[int] = typer.Option(None, min=1, max=1024, help="robot control sessions (default 8)"),
    chunk_budget: Optional[float] = typer.Option(None, min=0.01, max=60.0,
                                                 help="seconds from a chunk's answer to its deadline (default 0.5)"),
    auth_token_env: Optional[str] = typer.Option(None, help="environment variable holding a bearer token every route but /healthz requires"),
    insecure: bool = typer.Option(False, help="allow a non-loopback --host without a token"),
    speculate: Optional[bool] = typer.Option(None, "--speculate/--no-speculate",
                                             help="ask the policy for the proposal's chunk while the MCM checks it, "
                                                  "again only for a corrected instruction (default on)"),
) -> None:
    """The orchestrator: episodes against the simulator, control sessions for robots, the correction log."""
    token = exposure_token(host, auth_token_env, insecure)
    from orchestrator.episodes import Servers
    from orchestrator.server import OrchestratorServerConfig, create_app
    from phoenix.serving import run_server

    try:
        servers = Servers.resolve(config, simulator=simulator, policy=policy, mpm=mpm, mcm=mcm)
        settings = OrchestratorServerConfig.from_env(
            servers=servers, host=host, port=port, run_dir=run_dir, results=tuple(results) if results else None,
            max_episodes=max_episodes,
            max_control_sessions=max_control_sessions, chunk_budget_s=chunk_budget, insecure=insecure or None,
            speculate=speculate)
        app = create_app(replace(settings, auth_token=token))  # the token comes from the flag, as for every server
    except ValueError as exc:
        fail(str(exc))
    run_server(app, host, port)


def register(groups: dict[str, typer.Typer]) -> None:
    groups["serve"].command("orchestrator")(serve_orchestrator)
