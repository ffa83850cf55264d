"""MPM `/v1/motion` latency: both decoding modes, in-process and over HTTP, in one run.

    .venv/bin/python benchmarks/mpm_latency.py --checkpoint runs/mpm_cpu --data data/mpm/ds_main --calls 200

In-process times `LocalBackend.predict` on decoded images, and separately PNG decode +
predict (what the server does per request). Over HTTP, a real `phoenix serve mpm` subprocess
on loopback and a keep-alive httpx client: client-side round trip and the server's own
`server_ms`. The target for the cpu preset on 2 cores is p50 < 100 ms over HTTP (the MPM and
the MCM share a 200 ms tick). Timings on a shared machine are noisy: the load average is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
from phoenix.timing import elapsed_ms

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def percentiles(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)),
            "mean": float(a.mean()), "n": len(a)}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def load_images(data: Path | None, n: int) -> tuple[list[np.ndarray], list[str]]:
    """Held-out images and their task texts (or random images for a quick smoke run)."""
    if data is None:
        rng = np.random.default_rng(0)
        return [rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for _ in range(n)], ["lift the red cube"] * n
    from services.mpm.data import load_split
    from services.mpm.evaluation import _task_of

    samples = load_split(data, "heldout")
    picks = [samples[i % len(samples)] for i in range(n)]
    return [s.image for s in picks], [_task_of(s) for s in picks]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--data", type=Path, default=None, help="dataset dir: use its held-out images")
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = parser.parse_args()

    import torch

    from phoenix.imaging import decode_image, encode_png
    from services.mpm.backends import LocalBackend

    torch.set_num_threads(args.threads)
    images, tasks = load_images(args.data, args.calls)
    encoded = [encode_png(im) for im in images]
    results: dict[str, dict] = {"calls": args.calls, "threads": args.threads, "checkpoint": str(args.checkpoint),
                                "load_average_start": os.getloadavg()}

    backend = LocalBackend(args.checkpoint, "scored", args.threads)
    for mode in ("scored", "greedy"):
        for i in range(args.warmup):
            backend.predict(images[i % len(images)], tasks[i % len(tasks)], mode)
        model_ms, request_ms = [], []
        for image, png, task in zip(images, encoded, tasks):
            t0 = time.perf_counter()
            backend.predict(image, task, mode)
            t1 = time.perf_counter()
            backend.predict(decode_image(png), task, mode)
            t2 = time.perf_counter()
            model_ms.append((t1 - t0) * 1e3)
            request_ms.append((t2 - t1) * 1e3)
        results[f"in_process/{mode}/predict"] = percentiles(model_ms)
        results[f"in_process/{mode}/decode+predict"] = percentiles(request_ms)
    del backend

    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "phoenix.cli", "serve", "mpm", "--checkpoint", str(args.checkpoint), "--host", "127.0.0.1",
         "--port", str(port), "--threads", str(args.threads)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                raise SystemExit("the MPM server did not start")
            time.sleep(0.3)
        with httpx.Client(base_url=url, timeout=30) as client:
            for mode in ("scored", "greedy"):
                for i in range(args.warmup):
                    client.post("/v1/motion", json={"image": encoded[i % len(encoded)], "task": tasks[0], "decoding": mode})
                round_trip, server_ms = [], []
                for png, task in zip(encoded, tasks):
                    t0 = time.perf_counter()
                    r = client.post("/v1/motion", json={"image": png, "task": task, "decoding": mode})
                    round_trip.append(elapsed_ms(t0))
                    r.raise_for_status()
                    server_ms.append(r.json()["server_ms"])
                results[f"http/{mode}/round_trip"] = percentiles(round_trip)
                results[f"http/{mode}/server_ms"] = percentiles(server_ms)
    finally:
        server.terminate()
        server.wait(10)
    results["load_average_end"] = os.getloadavg()

    print(f"MPM /v1/motion latency, {args.calls} calls per row, torch threads {args.threads}, "
          f"load average {results['load_average_start'][0]:.1f} -> {results['load_average_end'][0]:.1f} "
          f"on {os.cpu_count()} cores")
    print(f"{'row':34s} {'p50 ms':>8s} {'p90 ms':>8s} {'p99 ms':>8s} {'mean ms':>8s}")
    for key, value in results.items():
        if isinstance(value, dict):
            print(f"{key:34s} {value['p50']:8.1f} {value['p90']:8.1f} {value['p99']:8.1f} {value['mean']:8.1f}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
