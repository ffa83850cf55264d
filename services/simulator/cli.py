"""The simulator's commands: `phoenix serve simulator`, `phoenix tasks ...`, `phoenix demos ...`.

`register(groups)` is called by phoenix/cli.py (its SERVICE_CLIS registry) with the root app and
its command groups; this module adds `serve simulator` and the `tasks` and `demos` groups.
robosuite, the server and the collectors are imported inside the commands, so `phoenix --help`
stays fast. robosuite's own log lines are dropped unless `phoenix --verbose` (robosuite_log.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from phoenix.console import exposure_token, console, fail
from phoenix.sessions import PER_CLIENT_HELP, RECLAIM_HELP


def serve_simulator(
    host: str = typer.Option("127.0.0.1"),
    port: int = typer.Option(8004),
    max_sessions: int = typer.Option(8, min=1, help="concurrent sessions, each its own environment"),
    idle_timeout: float = typer.Option(600.0, min=1.0, help="seconds before an idle session expires"),
    max_sessions_per_client: Optional[int] = typer.Option(None, min=1, help=PER_CLIENT_HELP),
    reclaim_idle: float = typer.Option(60.0, min=0.0, help=RECLAIM_HELP),
    privileged: bool = typer.Option(False, help="expose simulator state and task phase (scripted corrector)"),
    auth_token_env: Optional[str] = typer.Option(None, help="environment variable holding a bearer token every route but /healthz requires"),
    insecure: bool = typer.Option(False, help="allow a non-loopback --host without a token"),
) -> None:
    """The robosuite simulator server."""
    from phoenix.serving import run_server

    from services.simulator.server import SimulatorConfig, create_app

    token = exposure_token(host, auth_token_env, insecure)
    config = SimulatorConfig(max_sessions=max_sessions, idle_timeout_s=idle_timeout, privileged=privileged,
                             max_sessions_per_client=max_sessions_per_client, reclaim_idle_s=reclaim_idle, auth_token=token)
    run_server(create_app(config), host, port)


def tasks_list() -> None:
    """The tasks, their MPM text and horizons."""
    from services.simulator.tasks import TASKS

    table = Table("task", "description", "horizon", "variants")
    for t in TASKS.values():
        table.add_row(t.name, t.description, str(t.horizon), ", ".join(t.variants) or "-")
    console.print(table)


def tasks_render(
    out: Path = typer.Option(Path("docs/tasks.png"), help="PNG file to write"),
    tasks: str = typer.Option("all", help="'all' (every task, then the variants) or a comma list of TASK or TASK:VARIANT"),
    size: int = typer.Option(128, help="frame size (px)"),
    seed: int = typer.Option(0, help="episode seed"),
) -> None:
    """One PNG mosaic: every task's initial agentview and a mid-episode frame of its expert."""
    from services.simulator.experts import EXPERT_TASKS
    from services.simulator.render import default_entries, parse_entry, render_tasks
    from services.simulator.tasks import UnknownTaskError, get_task

    names = default_entries() if tasks == "all" else [t.strip() for t in tasks.split(",") if t.strip()]
    for name in names:
        task, variant = parse_entry(name)
        if task not in EXPERT_TASKS:
            fail(f"--tasks: unknown task {task!r}; known: {', '.join(EXPERT_TASKS)}")
        try:
            get_task(task, variant)
        except UnknownTaskError as exc:
            fail(f"--tasks: {exc}")
    if not 16 <= size <= 512:
        fail(f"--size must be in 16..512, got {size}")

    frames = render_tasks(out, names, size=size, seed=seed)
    for f in frames:
        console.print(f"{f.task}: expert {'succeeded' if f.success else 'failed'} in {f.steps} steps")
    console.print(f"mosaic -> {out}")


def demos_collect(
    task: str = typer.Option(..., help="task name (phoenix tasks list)"),
    n: int = typer.Option(..., "--n", min=1, help="successful demonstrations to keep"),
    out: Path = typer.Option(..., help="output HDF5 file (robomimic format)"),
    workers: int = typer.Option(1, min=1, help="parallel worker processes"),
    seed: int = typer.Option(0, min=0, help="first episode seed; episode i uses seed + i"),
    image_size: int = typer.Option(84, min=8, max=512),
    cameras: str = typer.Option("agentview,robot0_eye_in_hand", help="comma-separated camera names"),
    variant: Optional[str] = typer.Option(None, help="task variant"),
    threshold: float = typer.Option(0.3, help="annotation threshold for motion_index"),
    overwrite: bool = typer.Option(False, help="replace OUT if it exists"),
    resume: bool = typer.Option(
        False, help="go on with an interrupted OUT: keep its demos, skip the seeds it tried, collect the rest (same settings)"
    ),
    noise: float = typer.Option(
        0.0, min=0.0, max=1.0, help="std of Gaussian noise on the executed xyz action (recorded actions stay the expert's)"
    ),
    perturb: float = typer.Option(
        0.0, min=0.0, max=1.0, help="chance per step of a short random push the expert must recover from"
    ),
    probe: float = typer.Option(
        0.0, min=0.0, max=1.0,
        help="chance per instruction tick of a one-tick move along a random vocabulary direction (marked in 'probes')",
    ),
) -> None:
    """Run the scripted expert and keep its successful episodes.

    --noise/--perturb record the expert recovering from states off its own path (DART-style),
    which a policy trained on the demos will meet; the executed actions go to actions_executed.
    --probe adds one-tick moves in every direction that train the policy to follow each instruction.
    """
    from phoenix.robomimic_io import DatasetError
    from services.simulator.demos import CollectConfig, Perturbation, collect
    from services.simulator.tasks import UnknownTaskError, get_task

    try:
        get_task(task, variant)
    except UnknownTaskError as exc:
        fail(str(exc))
    if resume and overwrite:
        fail("--resume keeps OUT's demos and --overwrite replaces them: pass one")
    if out.exists() and not (overwrite or resume):
        fail(f"{out} exists; pass --resume to go on collecting into it or --overwrite to replace it")
    config = CollectConfig(
        task=task, n=n, out=out, workers=workers, seed=seed, image_size=image_size,
        cameras=tuple(c for c in cameras.split(",") if c), variant=variant, threshold=threshold,
        perturbation=Perturbation(noise=noise, burst_prob=perturb, probe_prob=probe), resume=resume,
    )
    try:
        summary = collect(config)
    except DatasetError as exc:
        fail(str(exc))
    new = summary.kept - summary.resumed
    if summary.attempted == 0:
        console.print(f"{out} holds {summary.kept} demos already: nothing to collect")
        return
    resumed = f", after the {summary.resumed} the file held" if summary.resumed else ""
    console.print(
        f"kept {new}/{summary.attempted} episodes ({new / summary.attempted:.0%} expert success{resumed}), "
        f"{summary.steps} steps, {summary.seconds:.0f} s -> {out}: {summary.kept} demos"
    )


def demos_inspect(
    file: Path = typer.Argument(..., help="robomimic-format HDF5 file"),
    contact_sheet: Optional[Path] = typer.Option(None, help="write a PNG of one demo's frames with their instructions"),
    demo: int = typer.Option(0, min=0, help="demo index for the contact sheet"),
    every: int = typer.Option(4, min=1, help="frame spacing on the contact sheet (4 = the 5 Hz ticks)"),
) -> None:
    """Counts, lengths and the instruction histogram of a demonstration file."""
    from phoenix.robomimic_io import DatasetError
    from phoenix.dataset_report import inspect_file, write_contact_sheet

    try:
        report = inspect_file(file)
        console.print(report.table())
        console.print(report.histogram_table())
        if contact_sheet is not None:
            write_contact_sheet(file, demo, contact_sheet, every)
            console.print(f"contact sheet -> {contact_sheet}")
    except DatasetError as exc:
        fail(str(exc))


def demos_relabel(
    file: Path = typer.Argument(..., help="demo file collected by `phoenix demos collect` (states + model_file)"),
    key: str = typer.Option("motion_index_oracle", help="dataset written in each demo (must start with motion_index_)"),
    overwrite: bool = typer.Option(False, help="recompute demos that hold KEY already"),
    first: Optional[int] = typer.Option(
        None, min=1, help="relabel only the first N demos (all that `corrections collect --source expert --episodes N` reads)"
    ),
) -> None:
    """Write the oracle's instruction (the expert's look-ahead from each stored state) into KEY.

    The trajectory annotation `motion_index` stays as it is; `phoenix data mpm --labels KEY`
    trains on the oracle's. Resumable: finished demos are kept and skipped on the next run.
    """
    from phoenix.robomimic_io import DatasetError
    from services.simulator.oracle import relabel_file

    try:
        summary = relabel_file(file, key, overwrite, first=first)
    except DatasetError as exc:
        fail(str(exc))
    console.print(
        f"{summary.relabelled}/{summary.demos} demos relabelled ({summary.steps} steps, {summary.seconds:.0f} s) -> {file}:{key}; "
        f"oracle = motion_index on {summary.agreement:.1%} of those steps"
    )


def demos_subset(
    file: Path = typer.Argument(..., help="demo file collected by `phoenix demos collect`"),
    first: int = typer.Option(..., min=1, help="keep the first N demos (renumbered demo_0 .. demo_{N-1} if the file has gaps)"),
    out: Path = typer.Option(..., help="the new file"),
    overwrite: bool = typer.Option(False, help="replace OUT if it exists"),
) -> None:
    """Copy the first N demos to a new file: a smaller training set from the same collection
    (data-scaling runs, a weaker starting MPM), resumable as if collected to N."""
    from phoenix.robomimic_io import DatasetError
    from services.simulator.demos.writer import write_first_demos

    try:
        demos, steps = write_first_demos(file, out, first, overwrite)
    except DatasetError as exc:
        fail(str(exc))
    console.print(f"{demos} demos, {steps} steps -> {out}")


def register(groups: dict[str, typer.Typer]) -> None:
    groups["serve"].command("simulator")(serve_simulator)
    tasks_app = typer.Typer(help="The simulated tasks.", no_args_is_help=True)
    tasks_app.command("list")(tasks_list)
    tasks_app.command("render")(tasks_render)
    demos_app = typer.Typer(help="Collect and inspect demonstration datasets.", no_args_is_help=True)
    demos_app.command("collect")(demos_collect)
    demos_app.command("inspect")(demos_inspect)
    demos_app.command("relabel")(demos_relabel)
    demos_app.command("subset")(demos_subset)
    groups["root"].add_typer(demos_app, name="demos")
    groups["root"].add_typer(tasks_app, name="tasks")
    groups["demos"], groups["tasks"] = demos_app, tasks_app
