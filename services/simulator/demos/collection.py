"""Demo collection: `collect(CollectConfig)` runs the scripted expert, in this process or in
parallel worker subprocesses, and keeps the successful episodes.

Each finished demo is written and flushed at once, with the file's `total` and metadata updated,
so an interrupted run leaves a valid file with the demos finished so far; `resume=True` goes on
from there, skipping the seeds that file has tried (kept or failed), so a resumed run keeps the
same seeds an uninterrupted one would have tried. Parallel workers are
subprocesses (`python -m services.simulator.demos SPEC_JSON`, `worker_main` here) that write each
successful episode to a small HDF5 file of their own and report it as a JSON line; the parent
copies it into the output. Nothing crosses a process boundary by pickle. Workers inherit the
environment, PHOENIX_VERBOSE included.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import h5py
from tqdm import tqdm

from phoenix.annotation import DEFAULT_THRESHOLD
from services.simulator.demos.episode import run_episode
from services.simulator.demos.perturbation import Perturbation
from services.simulator.demos.writer import DemoWriter, write_episode
from services.simulator.environment import TaskEnv, env_args


@dataclass(frozen=True)
class CollectConfig:
    task: str
    n: int
    out: Path
    workers: int = 1
    seed: int = 0
    image_size: int = 84
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    variant: str | None = None
    threshold: float = DEFAULT_THRESHOLD
    max_attempts: int | None = None  # default: 2 * n + 20
    perturbation: Perturbation = Perturbation()
    resume: bool = False  # go on collecting into an existing `out` (same settings), else replace it

    @property
    def attempts(self) -> int:
        return self.max_attempts or 2 * self.n + 20


@dataclass
class CollectSummary:
    kept: int = 0  # demos in the file, those of a resumed run included
    resumed: int = 0  # demos the file held when a resumed run started
    attempted: int = 0
    steps: int = 0
    seconds: float = 0.0
    failed_seeds: list[int] = field(default_factory=list)


def _make_env(config: CollectConfig) -> TaskEnv:
    return TaskEnv(config.task, variant=config.variant, cameras=config.cameras, image_size=config.image_size)


def _serial(config: CollectConfig, seeds: list[int], writer: DemoWriter, bar: tqdm, summary: CollectSummary) -> None:
    env = _make_env(config)
    xml = env.model_xml()
    try:
        for seed in seeds:
            if summary.kept >= config.n:
                break
            episode = run_episode(env, seed, config.perturbation)
            summary.attempted += 1
            if episode.success:
                writer.add(episode, config.threshold, xml)
                summary.kept += 1
                summary.steps += episode.length
                bar.update(1)
            else:
                summary.failed_seeds.append(seed)
                writer.note_failure(seed)
            bar.set_postfix(tried=summary.attempted, kept=summary.kept)
    finally:
        env.close()


def _worker_command(config: CollectConfig, seeds: list[int], index: int, tmpdir: Path) -> list[str]:
    spec = {
        "task": config.task, "variant": config.variant, "cameras": list(config.cameras),
        "image_size": config.image_size, "threshold": config.threshold, "seeds": seeds[index :: config.workers],
        "tmpdir": str(tmpdir),
        "perturbation": asdict(config.perturbation),
    }
    return [sys.executable, "-m", "services.simulator.demos", json.dumps(spec)]


def _worker_lines(procs: list[subprocess.Popen]) -> Iterator[dict]:
    """JSON lines from all workers, as they come, until every worker has finished."""
    import selectors

    sel = selectors.DefaultSelector()
    for proc in procs:
        sel.register(proc.stdout, selectors.EVENT_READ, proc)
    open_count = len(procs)
    while open_count:
        for key, _ in sel.select():
            line = key.fileobj.readline()
            if not line:
                sel.unregister(key.fileobj)
                open_count -= 1
                continue
            yield json.loads(line)


def _parallel(config: CollectConfig, seeds: list[int], writer: DemoWriter, bar: tqdm, summary: CollectSummary) -> None:
    env_vars = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory(prefix="phoenix-demos-", dir=config.out.parent) as tmp:
        procs = [
            subprocess.Popen(_worker_command(config, seeds, i, Path(tmp)), stdout=subprocess.PIPE, text=True, env=env_vars)
            for i in range(config.workers)
        ]
        try:
            for msg in _worker_lines(procs):
                if summary.kept >= config.n:
                    break
                summary.attempted += 1
                if msg["success"]:
                    summary.steps += writer.add_from(Path(msg["path"]))
                    summary.kept += 1
                    bar.update(1)
                else:
                    summary.failed_seeds.append(msg["seed"])
                    writer.note_failure(msg["seed"])
                if msg.get("path"):
                    Path(msg["path"]).unlink(missing_ok=True)
                bar.set_postfix(tried=summary.attempted, kept=summary.kept)
        finally:
            for proc in procs:
                proc.kill()
                proc.wait()
    failed = [p.returncode for p in procs if p.returncode not in (0, -9)]
    if failed and summary.kept < config.n:
        raise RuntimeError(f"demo workers exited with codes {failed}")


def collect(config: CollectConfig) -> CollectSummary:
    start = time.perf_counter()
    config.perturbation.validate()
    metadata = env_args(config.task, config.variant, config.cameras, config.image_size)
    if config.perturbation.active:
        metadata["phoenix"]["perturbation"] = asdict(config.perturbation)
    writer = DemoWriter(config.out, metadata, config.threshold, config.seed, resume=config.resume and config.out.exists())
    tried = writer.tried_seeds
    seeds = [s for s in range(config.seed, config.seed + config.attempts) if s not in tried]
    summary = CollectSummary(kept=writer.count, resumed=writer.count)
    try:
        with tqdm(total=config.n, initial=min(writer.count, config.n), desc=f"{config.task} demos", unit="demo") as bar:
            if summary.kept < config.n:
                run = _serial if config.workers == 1 else _parallel
                run(config, seeds, writer, bar, summary)
    finally:
        writer.close()
        summary.seconds = time.perf_counter() - start
    return summary


def worker_main(spec: dict) -> None:
    """Subprocess worker: run the given seeds, one small HDF5 per success, a JSON line each."""
    env = TaskEnv(spec["task"], variant=spec["variant"], cameras=tuple(spec["cameras"]), image_size=spec["image_size"])
    xml = env.model_xml()
    perturbation = Perturbation.from_dict(spec.get("perturbation") or {})
    for seed in spec["seeds"]:
        episode = run_episode(env, seed, perturbation)
        path = ""
        if episode.success:
            path = str(Path(spec["tmpdir"]) / f"seed_{seed}.hdf5")
            with h5py.File(path, "w") as f:
                write_episode(f.create_group("demo"), episode, spec["threshold"], xml)
        print(json.dumps({"seed": seed, "success": episode.success, "path": path, "steps": episode.length}), flush=True)

