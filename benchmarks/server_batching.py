"""Many robots, one model server: throughput and latency with and without batching, side by side.

    .venv/bin/python benchmarks/server_batching.py --policy DIR --mpm DIR --mcm DIR [--seconds 15]

For each server (policy `/v1/act`, MPM `/v1/motion`, MCM `/v1/correct`, scored decoding) a real
`phoenix serve` subprocess is started twice: `--max-batch 1` (one request at a time, as before
batching) and the default batching (32, 2 ms window). A load generator in this process runs N
threads, each with its own keep-alive connection (and its own policy session), calling the
route back to back for `--seconds`; frames are encoded once beforehand. Printed per row:
calls/s, p50/p99 latency, the server's mean batch, and the load generator's own CPU use (cores:
its process CPU time over the wall time), which shares the machine's two cores with the server.
Targets: policy at 32 sessions >= 3x the one-session throughput with p99 < 200 ms; MPM and MCM at
8 sessions >= 2x.

`--http auto,h11` repeats every row with the servers on uvicorn's pure-Python h11 parser
(PHOENIX_HTTP=h11) beside the default (httptools and uvloop); `--modes batched` skips the
one-at-a-time servers; `--windows 2,40` and `--threads 1,2` repeat the batched rows with other
`--batch-window-ms` and torch thread counts.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from phoenix.imaging import encode_png  # noqa: E402
from phoenix.launcher import ServiceProcess  # noqa: E402

PROPRIO = {"eef_pos": [0.0, 0.0, 1.0], "eef_quat": [1.0, 0.0, 0.0, 0.0], "gripper_qpos": [0.04, -0.04]}


def frames(n: int, size: int) -> list[str]:
    rng = np.random.default_rng(0)
    return [encode_png(rng.integers(0, 256, (size, size, 3), dtype=np.uint8)) for _ in range(n)]


def request_maker(service: str, url: str, client: httpx.Client, worker: int, info: dict):
    """A function that sends one request of this worker and returns the response body."""
    details = info["details"]
    if service == "policy":
        session = client.post(f"{url}/v1/sessions").json()["session_id"]
        pngs = frames(4, details["image_size"])
        camera = details["camera"]

        def call(i: int) -> dict:
            obs = {"images": {camera: pngs[(worker + i) % len(pngs)]}, "proprio": PROPRIO}
            return client.post(f"{url}/v1/act", json={"session_id": session, "observations": [obs],
                                                      "instruction_index": (worker + i) % 37}).raise_for_status().json()
        return call
    pngs = frames(4, details["image_size"])
    task = "stack the red cube on the green cube"
    if service == "mpm":
        return lambda i: client.post(f"{url}/v1/motion", json={"image": pngs[(worker + i) % 4], "task": task,
                                                               "decoding": "scored"}).raise_for_status().json()
    return lambda i: client.post(f"{url}/v1/correct", json={"image": pngs[(worker + i) % 4], "task": task,
                                                            "proposal_index": (worker + i) % 37,
                                                            "decoding": "scored"}).raise_for_status().json()


def load(service: str, url: str, sessions: int, seconds: float) -> dict:
    info = httpx.get(f"{url}/v1/info").json()
    clients = [httpx.Client(timeout=60) for _ in range(sessions)]
    calls = [request_maker(service, url, c, w, info) for w, c in enumerate(clients)]
    for call in calls:  # one warm call each: sessions exist and connections are open
        call(0)
    before = httpx.get(f"{url}/v1/info").json()["details"]["batching"]
    latencies: list[list[float]] = [[] for _ in range(sessions)]
    turns: list[int] = []
    start_gate = threading.Barrier(sessions + 1)
    deadline = [0.0]

    def worker(w: int) -> None:
        start_gate.wait()
        i = 1
        while time.perf_counter() < deadline[0]:
            t0 = time.perf_counter()
            body = calls[w](i)
            latencies[w].append((time.perf_counter() - t0) * 1e3)
            if service == "mcm":
                turns.append(2 if body["failure"] else 1)
            i += 1

    threads = [threading.Thread(target=worker, args=(w,)) for w in range(sessions)]
    for t in threads:
        t.start()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    deadline[0] = wall0 + seconds
    start_gate.wait()
    for t in threads:
        t.join()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    after = httpx.get(f"{url}/v1/info").json()["details"]["batching"]
    for c in clients:
        c.close()
    ms = np.concatenate([np.asarray(x) for x in latencies])
    batches = after["batches"] - before["batches"]
    items = after["items"] - before["items"]
    row = {"calls_per_s": len(ms) / wall, "p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
           "mean_batch": items / batches if batches else float("nan"), "client_cores": cpu / wall, "calls": len(ms)}
    if turns:
        row["two_turn_share"] = turns.count(2) / len(turns)
    return row


def compute_per_item(service: str, checkpoint: Path, sizes: list[int], repeats: int = 5) -> dict[int, float]:
    """In process, no HTTP: ms per request of one batched forward pass at each batch size (what
    batching can buy at best: the models are small, so past a few requests they are compute-bound)."""
    import torch

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    if service == "policy":
        from services.policy.inference import ChunkRequest, PolicyRunner

        runner = PolicyRunner.from_checkpoint(checkpoint)
        cfg = runner.config

        def batch(b: int):
            return [ChunkRequest(rng.integers(0, 256, (cfg.history, cfg.image_size, cfg.image_size, 3), dtype=np.uint8),
                                 rng.normal(size=(cfg.history, cfg.proprio_dim)).astype(np.float32), i % 37, None, None, i)
                    for i in range(b)]
        run = runner.act_many
    else:
        from phoenix.mllm.checkpoint import load_mllm
        from phoenix.mllm.decoding import ScoreRequest, score_candidates_many
        from phoenix.mllm.motion import mpm_human_turn
        from phoenix.vocabulary import VOCABULARY

        mllm = load_mllm(checkpoint)
        size = mllm.transform.size
        turn = mpm_human_turn("stack the red cube on the green cube")

        def batch(b: int):
            return [ScoreRequest(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), turn, tuple(VOCABULARY)) for _ in range(b)]

        def run(items):
            return score_candidates_many(mllm, items)
    out = {}
    for b in sizes:
        items = batch(b)
        run(items)  # warm
        start = time.perf_counter()
        for _ in range(repeats):
            run(items)
        out[b] = (time.perf_counter() - start) / repeats / b * 1e3
    return out


def serve_args(service: str, checkpoint: Path, max_batch: int | None, window_ms: str | None = None,
               threads: int = 1) -> list[str]:
    args = ["serve", service, "--checkpoint", str(checkpoint), "--threads", str(threads)]
    args += ["--max-batch", str(max_batch)] if max_batch is not None else []
    return args + (["--batch-window-ms", window_ms] if window_ms else [])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", type=Path)
    parser.add_argument("--mpm", type=Path)
    parser.add_argument("--mcm", type=Path)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--policy-sessions", default="1,8,32")
    parser.add_argument("--mllm-sessions", default="1,8")
    parser.add_argument("--compute-only", action="store_true", help="only the in-process cost per batch size")
    parser.add_argument("--http", default="auto", help="uvicorn HTTP parsers to compare, e.g. auto,h11 (PHOENIX_HTTP)")
    parser.add_argument("--modes", default="one,batched", help="one (--max-batch 1) and/or batched")
    parser.add_argument("--threads", default="1", help="the servers' torch threads to compare, e.g. 1,2")
    parser.add_argument("--windows", default="", help="batched servers' --batch-window-ms values to compare, e.g. 2,20 "
                                                      "(default: the server's own)")
    args = parser.parse_args()
    plan = [(name, path, args.policy_sessions if name == "policy" else args.mllm_sessions)
            for name, path in (("policy", args.policy), ("mpm", args.mpm), ("mcm", args.mcm)) if path is not None]
    if not plan:
        parser.error("name at least one of --policy, --mpm, --mcm")
    print(f"load average {os.getloadavg()[0]:.2f}; {args.seconds:g} s per row; {os.cpu_count()} cores")
    sizes = [1, 4, 8, 16, 32]
    print("in process, one forward pass per batch, ms per request (1 torch thread; MCM: its first turn's cost is the MPM's kind):")
    for service, checkpoint, _ in plan:
        if service != "mcm":
            per = compute_per_item(service, checkpoint, sizes)
            print(f"  {service}: " + ", ".join(f"batch {b} {ms:.1f}" for b, ms in per.items()))
    if args.compute_only:
        return
    windows = [w for w in args.windows.split(",") if w] or [None]
    modes = [(name, max_batch, window, int(threads)) for threads in args.threads.split(",")
             for name, max_batch, key in (("one at a time", 1, "one"), ("batched", None, "batched"))
             if key in args.modes.split(",") for window in ([None] if max_batch == 1 else windows)]
    print("| server | HTTP | mode | sessions | calls/s | p50 ms | p99 ms | mean batch | load generator cores |")
    print("|---|---|---|---|---|---|---|---|---|")
    for service, checkpoint, sessions in plan:
        for http in args.http.split(","):
            os.environ["PHOENIX_HTTP"] = http  # the servers started below inherit it
            for name, max_batch, window, threads in modes:
                mode = name + (f", window {window} ms" if window else "") + (f", {threads} torch threads" if threads != 1 else "")
                server = ServiceProcess(serve_args(service, checkpoint, max_batch, window, threads), timeout_s=300)
                try:
                    for n in (int(s) for s in sessions.split(",")):
                        row = load(service, server.url, n, args.seconds)
                        extra = f" (two-turn {row['two_turn_share']:.0%})" if "two_turn_share" in row else ""
                        print(f"| {service}{extra} | {http} | {mode} | {n} | {row['calls_per_s']:.1f} | {row['p50']:.1f} | "
                              f"{row['p99']:.1f} | {row['mean_batch']:.2f} | {row['client_cores']:.2f} |", flush=True)
                finally:
                    server.stop()


if __name__ == "__main__":
    main()
