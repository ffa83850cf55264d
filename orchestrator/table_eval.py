"""The paper's Table 1 over the servers: tasks x methods, fixed seeds, episodes in parallel.

`phoenix eval table --tasks Lift,Stack_D0 --methods motion,phoenix,oracle --trials 50 --workers 2`
runs Algorithm 1 by calling the simulator, policy, MPM and MCM servers (addresses from flags,
environment variables or a JSON config file), each worker thread with its own simulator and
policy sessions. Methods: `motion` (the MPM alone), `phoenix` (MPM + MCM), `oracle` (the scripted
expert's look-ahead every tick, from the simulator's oracle route: the human-intervention row).
Every tick goes to the run's correction log; a rerun skips the (task, method, seed) episodes the
log holds as finished, so an interrupted evaluation resumes. Writes `table.md`, `table.csv` and
`table.png` (bars with 95% intervals).
"""

from __future__ import annotations

import csv
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from orchestrator.correction_log import CorrectionLog
from orchestrator.episodes import METHODS, ServerClients, Servers, run_logged_episode  # noqa: F401 (METHODS: the CLI's)
from orchestrator.evaluation import wilson_interval

METHOD_NAMES = {"motion": "Motion-conditioned (MPM alone)", "phoenix": "Phoenix (MPM + MCM)",
                "oracle": "Human intervention (oracle)"}


@dataclass
class Cell:
    successes: int = 0
    trials: int = 0
    steps: list[int] = field(default_factory=list)


def _episode(servers: Servers, log: CorrectionLog, lock: threading.Lock, run_id: int, task: str, method: str,
             seed: int, max_steps: int | None, local, opened: list, render: str = "all") -> tuple[bool, int]:
    if not hasattr(local, "clients"):  # one client (and policy session) of each server per worker thread
        local.clients = ServerClients.open(servers)
        with lock:
            opened.append(local.clients)
    episode = run_logged_episode(local.clients, log, lock, run_id, task, method, seed, max_steps=max_steps, render=render)
    return episode.success, episode.steps


def evaluate_table(servers: Servers, tasks: list[str], methods: list[str], trials: int, out: Path, *,
                   seed: int = 100_000, workers: int = 1, max_steps: int | None = None, progress: bool = True,
                   render: str = "all") -> dict:
    """`render` "needed": each chunk's steps whose frames no model reads skip the simulator's cameras."""
    from tqdm import tqdm

    out = Path(out)
    log = CorrectionLog(out)
    lock = threading.Lock()
    with lock:
        run_id = log.start_run({"tasks": tasks, "methods": methods, "trials": trials, "seed": seed, "max_steps": max_steps,
                                "render": render},
                               servers.run_row())
    done = {(e["task"], e["method"], e["seed"]): e for e in log.episodes() if e["success"] is not None}
    jobs = [(t, m, seed + i) for t in tasks for m in methods for i in range(trials) if (t, m, seed + i) not in done]
    local, opened = threading.local(), []
    results = {k: (bool(e["success"]), int(e["steps"])) for k, e in done.items()}
    try:
        with tqdm(total=len(jobs), desc="table", unit="episode", disable=not progress) as bar, ThreadPoolExecutor(workers) as pool:
            futures = {pool.submit(_episode, servers, log, lock, run_id, *job, max_steps, local, opened, render): job for job in jobs}
            for future, job in futures.items():
                results[job] = future.result()
                bar.update(1)
    finally:
        for clients in opened:
            clients.close()
        log.close()
    cells: dict[tuple[str, str], Cell] = {}
    for (task, method, s), (success, steps) in results.items():
        if task in tasks and method in methods and seed <= s < seed + trials:
            cell = cells.setdefault((task, method), Cell())
            cell.trials += 1
            cell.successes += int(success)
            if success:
                cell.steps.append(steps)
    write_table(cells, tasks, methods, out)
    return {f"{t}/{m}": (c.successes, c.trials) for (t, m), c in cells.items()}


def write_table(cells: dict[tuple[str, str], Cell], tasks: list[str], methods: list[str], out: Path) -> None:
    """table.md / table.csv in the shape of the paper's Table 1 (tasks as columns, methods as
    rows, mean last) and table.png with 95% Wilson intervals."""
    header = ["Method", *tasks, "Mean"]
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    rows = []
    for m in methods:
        rates = []
        row = [METHOD_NAMES.get(m, m)]
        for t in tasks:
            c = cells.get((t, m), Cell())
            rate = c.successes / c.trials if c.trials else float("nan")
            low, high = wilson_interval(c.successes, c.trials)
            rates.append(rate)
            row.append(f"{rate:.0%} ({low:.0%}-{high:.0%}) n={c.trials}" if c.trials else "-")
        mean = sum(rates) / len(rates) if rates else float("nan")
        row.append(f"{mean:.1%}")
        rows.append((m, row, rates))
        md.append("| " + " | ".join(row) + " |")
    (out / "table.md").write_text("\n".join(md) + "\n")
    with (out / "table.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", "task", "successes", "trials", "rate", "low", "high"])
        for m in methods:
            for t in tasks:
                c = cells.get((t, m), Cell())
                low, high = wilson_interval(c.successes, c.trials)
                writer.writerow([m, t, c.successes, c.trials, c.successes / c.trials if c.trials else "", low, high])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(max(5, 1.6 * len(tasks) * len(methods) / 2), 4))
    width = 0.8 / max(1, len(methods))
    for i, m in enumerate(methods):
        values, errors = [], [[], []]
        for t in tasks:
            c = cells.get((t, m), Cell())
            rate = c.successes / c.trials if c.trials else 0.0
            low, high = wilson_interval(c.successes, c.trials)
            values.append(rate)
            errors[0].append(rate - low)
            errors[1].append(high - rate)
        ax.bar(np.arange(len(tasks)) + i * width, values, width, yerr=errors, capsize=3, label=METHOD_NAMES.get(m, m))
    ax.set_xticks(np.arange(len(tasks)) + width * (len(methods) - 1) / 2, tasks)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% CI)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "table.png", dpi=110)
    plt.close(fig)
