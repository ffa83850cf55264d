"""The consoles every `phoenix` command prints to, and how a command refuses bad input."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

console = Console()
err_console = Console(stderr=True, soft_wrap=True)


def fail(message: str) -> None:
    """Print `error: message` to stderr and exit with status 2 (typer's usage-error code)."""
    err_console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(2)


# context_settings of a command whose file option takes several files after one flag
# (`--data a.hdf5 b.hdf5`): click hands the extra ones over in ctx.args.
SEVERAL_FILES = {"allow_extra_args": True, "ignore_unknown_options": True}


def with_trailing_files(ctx: typer.Context, given: list[Path]) -> list[Path]:
    """`given` plus the files that followed it on the command line; unknown options refused."""
    unknown = [a for a in ctx.args if a.startswith("-")]
    if unknown:
        fail(f"unknown option(s): {' '.join(unknown)}")
    return list(given) + [Path(a) for a in ctx.args]


def exposure_token(host: str, auth_token_env: str | None, insecure: bool) -> str | None:
    """A serve command's bearer token from `--auth-token-env`, refusing (exit 2) to expose a
    server beyond loopback without one unless `--insecure`."""
    from phoenix.serving import check_exposure, token_from_env

    try:
        token = token_from_env(auth_token_env)
        check_exposure(host, token, insecure)
    except ValueError as exc:
        fail(str(exc))
    return token
