"""Policy latency per 4-action chunk: in-process and over HTTP (session mode), side by side.

For 5-step DDPM, 5-step DDIM and 100-step DDPM on the cpu preset (in-process and HTTP), and the
paper preset in-process, all in one run:

    python benchmarks/policy_latency.py [--checkpoint DIR] [--calls 200] [--threads 2]

Without --checkpoint the cpu preset is built with untrained weights (latency does not depend
on the weights). HTTP times are the client's wall time per call (encode PNG, POST, decode).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import RunningServer  # noqa: E402  (the tests' server launcher)

from phoenix.timing import elapsed_ms
from services.policy.client import observation_from_arrays
from services.policy.checkpoint import CheckpointMeta, save_checkpoint  # noqa: E402
from services.policy.configuration import TrainConfig, preset  # noqa: E402
from services.policy.inference import PolicyRunner  # noqa: E402
from services.policy.policy import MotionDiffusionPolicy, Normalizer  # noqa: E402

CONFIGS = (("ddpm", 5), ("ddim", 5), ("ddpm", 100))


def random_checkpoint(name: str, directory: Path) -> Path:
    torch.manual_seed(0)
    cfg, _ = preset(name)
    action, proprio = Normalizer(np.full(7, -1.0), np.full(7, 1.0)), Normalizer(np.full(9, -1.0), np.full(9, 1.0))
    meta = CheckpointMeta(policy=cfg, train=TrainConfig(), action_norm=action, proprio_norm=proprio)
    save_checkpoint(directory, meta, MotionDiffusionPolicy(cfg, action, proprio).net.state_dict())
    return directory


def frames(n: int, size: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(0)
    return [(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), rng.normal(size=9).astype(np.float32)) for _ in range(n)]


def percentiles(ms: list[float]) -> tuple[float, float]:
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def in_process(runner: PolicyRunner, sampler: str, steps: int, calls: int) -> tuple[float, float, float]:
    """Wall p50, wall p99 and the median CPU time of this process per chunk (ms).

    CPU time is what a chunk costs on an idle core; on a shared machine wall time also counts
    the time the scheduler gave to other processes.
    """
    history = runner.new_history()
    data = frames(calls + 3, runner.config.image_size)
    for image, prop in data[:3]:  # warm-up, and a full history
        history.push(image, prop)
        runner.act(history, 5, sampler=sampler, steps=steps)
    times, cpu = [], []
    for image, prop in data[3:]:
        start, start_cpu = time.perf_counter(), time.process_time()
        history.push(image, prop)
        runner.act(history, 5, sampler=sampler, steps=steps)
        times.append(elapsed_ms(start))
        cpu.append((time.process_time() - start_cpu) * 1e3)
    return (*percentiles(times), float(np.median(cpu)))


def over_http(url: str, size: int, sampler: str, steps: int, calls: int) -> tuple[float, float, float]:
    data = frames(calls + 3, size)
    with httpx.Client(base_url=url, timeout=120) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
        times, server = [], []
        for i, (image, prop) in enumerate(data):
            start = time.perf_counter()
            body = {"session_id": sid, "instruction_index": 5, "sampler": sampler, "steps": steps,
                    "observations": [observation_from_arrays({"agentview": image}, prop).model_dump(mode="json")]}
            r = http.post("/v1/act", json=body)
            elapsed = elapsed_ms(start)
            r.raise_for_status()
            if i >= 3:
                times.append(elapsed)
                server.append(r.json()["server_ms"])
        http.delete(f"/v1/sessions/{sid}")
    p50, p99 = percentiles(times)
    return p50, p99, float(np.median(server))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, default=None, help="a cpu-preset checkpoint (default: untrained)")
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--calls-100", type=int, default=50, help="calls for the 100-step sampler")
    parser.add_argument("--paper-calls", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        cpu_dir = args.checkpoint or random_checkpoint("cpu", Path(tmp) / "cpu")
        paper_dir = random_checkpoint("paper", Path(tmp) / "paper")
        cpu = PolicyRunner.from_checkpoint(cpu_dir)
        paper = PolicyRunner.from_checkpoint(paper_dir)
        rows = []
        server = RunningServer(["serve", "policy", "--checkpoint", str(cpu_dir), "--threads", str(args.threads)])
        try:
            for sampler, steps in CONFIGS:
                n = args.calls if steps <= 10 else args.calls_100
                local = in_process(cpu, sampler, steps, n)
                remote = over_http(server.url, cpu.config.image_size, sampler, steps, n)
                big = in_process(paper, sampler, steps, args.paper_calls if steps <= 10 else max(3, args.paper_calls // 4))
                rows.append((f"{steps}-step {sampler.upper()}", n, local, remote, big))
        finally:
            server.stop()

    load = os.getloadavg()[0]
    print(f"\npolicy chunk latency (ms), torch threads {args.threads}, load average {load:.1f} on {os.cpu_count()} cores, "
          f"{time.strftime('%Y-%m-%d %H:%M')}")
    print("| sampler | calls | cpu preset in-process p50 / p99 (CPU ms p50) | cpu preset HTTP session p50 / p99 (server_ms p50) "
          "| paper preset in-process p50 / p99 (CPU ms p50) |")
    print("|---|---|---|---|---|")
    for name, n, local, remote, big in rows:
        print(f"| {name} | {n} | {local[0]:.1f} / {local[1]:.1f} ({local[2]:.1f}) | {remote[0]:.1f} / {remote[1]:.1f} ({remote[2]:.1f}) "
              f"| {big[0]:.1f} / {big[1]:.1f} ({big[2]:.1f}) |")


if __name__ == "__main__":
    main()
