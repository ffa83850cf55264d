"""Simulator steps per second, in-process vs over HTTP, with and without one 84x84 camera.

All four are measured in one run, side by side, on the same task and actions:

    python benchmarks/simulator_speed.py [--task Lift] [--steps 200]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import RunningServer  # noqa: E402  (the tests' server launcher)

from services.simulator.environment import TaskEnv  # noqa: E402


def actions(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.3, 0.3, size=(n, 7))
    a[:, 6] = -1
    return a


def in_process(task: str, cameras: tuple[str, ...], n: int) -> float:
    env = TaskEnv(task, cameras=cameras)
    env.reset(seed=0)
    for a in actions(5):
        env.step(a)  # warm-up
    start = time.perf_counter()
    for a in actions(n):
        env.step(a)
    elapsed = time.perf_counter() - start
    env.close()
    return n / elapsed


def over_http(url: str, task: str, cameras: list[str], n: int) -> float:
    with httpx.Client(base_url=url, timeout=60) as client:
        sid = client.post("/v1/sessions", json={"task": task, "seed": 0, "cameras": cameras}).json()["session_id"]
        for a in actions(5):
            client.post(f"/v1/sessions/{sid}/step", json={"actions": [a.tolist()]})
        start = time.perf_counter()
        for a in actions(n):
            r = client.post(f"/v1/sessions/{sid}/step", json={"actions": [a.tolist()]})
            r.raise_for_status()
        elapsed = time.perf_counter() - start
        client.delete(f"/v1/sessions/{sid}")
    return n / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    server = RunningServer(["serve", "simulator"])
    try:
        rows = []
        for label, cams in (("no camera", ()), ("agentview 84x84", ("agentview",))):
            local = in_process(args.task, cams, args.steps)
            remote = over_http(server.url, args.task, list(cams), args.steps)
            rows.append((label, local, remote))
    finally:
        server.stop()
    print(f"task {args.task}, {args.steps} single-action steps each")
    print("| observation | in-process steps/s | HTTP steps/s | HTTP slowdown |")
    print("|---|---|---|---|")
    for label, local, remote in rows:
        print(f"| {label} | {local:.1f} | {remote:.1f} | {local / remote:.2f}x |")


if __name__ == "__main__":
    main()
