"""Many robots, one model server: throughput and latency with and without batching, side by side.

    .venv/bin/python benchmarks/server_batching.py --policy DIR --mpm DIR --mcm DIR [--seconds 15]

For each server (policy `/v1/act`, MPM `/v1/motion`, MCM `/v1/correct`, scored decoding) a real
`phoenix serve` subprocess is started twice: `--max-batch 1` (one request at a time, as before
batching) and the default batching (32, 2 ms window). A load generator in this process runs N
threads, each with its own keep-alive connection (and its own policy session), calling the
route back to back for `--seconds`; frames are encoded once beforehand. Every policy call
carries a frame the server has not seen for longer than its frame cache holds (the server
encodes each frame once and reuses it while it stays in the session's history, so repeating
frames would flatter it): the sessions share a pool of more distinct frames than the cache
holds, each cycling through its own slice. Printed per row:
calls/s, p50/p99 latency, the server's mean batch, the server's CPU (cores, and CPU ms per call),
the model's share of it (wall ms per call inside the batched forward passes, the rest being
HTTP, decoding and scheduling), and the load generator's own CPU use (cores: its process CPU
time over the wall time), which shares the machine's two cores with the server.
Targets: policy at 32 sessions >= 3x the one-session throughput with p99 < 200 ms; MPM and MCM at
8 sessions >= 2x.

`--http auto,h11` repeats every row with the servers on uvicorn's pure-Python h11 parser
(PHOENIX_HTTP=h11) beside the default (httptools and uvloop); `--modes batched` skips the
one-at-a-time servers; `--windows 2,40`, `--threads 1,2`, `--workers 1,2` and (policy)
`--frame-cache 0,4096`, `--inference traced,eager` and `--max-batches 16,32` repeat the rows
with other `--batch-window-ms`, torch thread counts, `--batch-workers`, frame-cache sizes and the policy
server's `--eager` (no TorchScript).
"""

from __future__ import annotations

import argparse
import functools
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


FRESH_POOL = 4200  # more than the policy server's default frame cache (4096)
_pools: dict[int, list[str]] = {}


def fresh_pool(size: int) -> list[str]:
    """Distinct frames, encoded once per run: a new base image per 64 frames, each frame marked
    by its index in the first pixels (encoding 4,200 random frames takes about 5 s)."""
    if size not in _pools:
        rng = np.random.default_rng(1)
        pool = []
        for i in range(FRESH_POOL):
            if i % 64 == 0:
                base = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
            frame = base.copy()
            frame[0, :4] = np.frombuffer(i.to_bytes(12, "little"), dtype=np.uint8).reshape(4, 3)
            pool.append(encode_png(frame))
        _pools[size] = pool
    return _pools[size]


# MCM requests from held-out records of a correction export (`--mcm-data`): real frames,
# proposals and earlier instructions, so the model's verdicts (and how many the bound on P(Yes)
# settles) are the closed loop's, not those of random frames. Encoded once per run.
@functools.lru_cache(maxsize=4)
def mcm_records(export: Path, n: int = 400) -> tuple[dict, ...]:
    from services.mcm.data import load_items

    items = load_items(export, "heldout") or load_items(export, "train")
    return tuple({"image": encode_png(it.image), "task": it.task_text, "proposal_index": it.proposal,
                  "previous": list(it.previous)} for it in items[:n])


def request_maker(service: str, url: str, client: httpx.Client, worker: int, workers: int, info: dict,
                  exact: bool = False, mcm_data: Path | None = None):
    """A function that sends one request of this worker and returns the response body. `exact`
    (MCM): ask for P(Yes) on every call, the full scoring every call had before the bound."""
    details = info["details"]
    if service == "policy":
        session = client.post(f"{url}/v1/sessions").json()["session_id"]
        pool = fresh_pool(details["image_size"])
        mine = pool[worker * len(pool) // workers:(worker + 1) * len(pool) // workers]
        camera = details["camera"]

        def call(i: int) -> dict:
            obs = {"images": {camera: mine[i % len(mine)]}, "proprio": PROPRIO}
            return client.post(f"{url}/v1/act", json={"session_id": session, "observations": [obs],
                                                      "instruction_index": (worker + i) % 37}).raise_for_status().json()
        return call
    if service == "mcm" and mcm_data is not None:
        records = mcm_records(mcm_data)
        mine = records[worker * len(records) // workers:(worker + 1) * len(records) // workers]
        return lambda i: client.post(f"{url}/v1/correct", json={**mine[i % len(mine)], "decoding": "scored",
                                                                "exact_probability": exact}).raise_for_status().json()
    pngs = frames(4, details["image_size"])
    task = "stack the red cube on the green cube"
    if service == "mpm":
        return lambda i: client.post(f"{url}/v1/motion", json={"image": pngs[(worker + i) % 4], "task": task,
                                                               "decoding": "scored"}).raise_for_status().json()
    return lambda i: client.post(f"{url}/v1/correct", json={"image": pngs[(worker + i) % 4], "task": task,
                                                            "proposal_index": (worker + i) % 37, "decoding": "scored",
                                                            "exact_probability": exact}).raise_for_status().json()


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def load(service: str, url: str, sessions: int, seconds: float, server_pid: int | None = None, exact: bool = False,
         mcm_data: Path | None = None) -> dict:
    info = httpx.get(f"{url}/v1/info").json()
    deadline = time.monotonic() + 180  # an MLLM server loads its snapping embedder in the background:
    while info["details"].get("embedder_ready") is False and time.monotonic() < deadline:  # not in the first row
        time.sleep(0.5)
        info = httpx.get(f"{url}/v1/info").json()
    clients = [httpx.Client(timeout=60) for _ in range(sessions)]
    calls = [request_maker(service, url, c, w, sessions, info, exact, mcm_data) for w, c in enumerate(clients)]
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
    server0 = process_cpu_s(server_pid) if server_pid else 0.0
    cpu0, wall0 = time.process_time(), time.perf_counter()
    deadline[0] = wall0 + seconds
    start_gate.wait()
    for t in threads:
        t.join()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    server_cpu = process_cpu_s(server_pid) - server0 if server_pid else float("nan")
    after = httpx.get(f"{url}/v1/info").json()["details"]["batching"]
    for c in clients:
        c.close()
    ms = np.concatenate([np.asarray(x) for x in latencies])
    batches = after["batches"] - before["batches"]
    items = after["items"] - before["items"]
    row = {"calls_per_s": len(ms) / wall, "p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
           "mean_batch": items / batches if batches else float("nan"), "client_cores": cpu / wall, "calls": len(ms),
           "server_cores": server_cpu / wall, "server_cpu_ms": server_cpu / len(ms) * 1e3 if len(ms) else float("nan"),
           "model_ms": (after["busy_s"] - before["busy_s"]) / len(ms) * 1e3 if len(ms) and "busy_s" in after else float("nan")}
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
        shape = (cfg.image_size, cfg.image_size, 3)

        def batch(b: int):
            # Each call moves every history on by one new frame, as a robot's session does.
            histories = [[rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(cfg.history)] for _ in range(b)]

            def items():
                for h in histories:
                    h.pop(0)
                    h.append(rng.integers(0, 256, shape, dtype=np.uint8))
                return [ChunkRequest(np.stack(h), rng.normal(size=(cfg.history, cfg.proprio_dim)).astype(np.float32),
                                     i % 37, None, None, i) for i, h in enumerate(histories)]
            return items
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
            fixed = [ScoreRequest(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), turn, tuple(VOCABULARY)) for _ in range(b)]
            return lambda: fixed

        def run(items):
            return score_candidates_many(mllm, items)
    out = {}
    for b in sizes:
        items = batch(b)
        run(items())  # warm
        elapsed = 0.0
        for _ in range(repeats):
            ready = items()
            start = time.perf_counter()
            run(ready)
            elapsed += time.perf_counter() - start
        out[b] = elapsed / repeats / b * 1e3
    return out


def serve_args(service: str, checkpoint: Path, max_batch: int | None, window_ms: str | None = None,
               threads: int = 1, frame_cache: str | None = None, workers: str | None = None,
               inference: str | None = None) -> list[str]:
    args = ["serve", service, "--checkpoint", str(checkpoint), "--threads", str(threads)]
    args += ["--eager"] if inference == "eager" and service == "policy" else []
    args += ["--batch-workers", workers] if workers is not None else []
    args += ["--frame-cache", frame_cache] if frame_cache is not None and service == "policy" else []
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
    parser.add_argument("--mcm-data", type=Path, help="a `phoenix corrections export` directory: the MCM is asked about "
                                                       "its held-out records (frames, proposals, earlier instructions) "
                                                       "instead of random frames")
    parser.add_argument("--mcm-scoring", default="bounded", help="MCM turn 1 to compare, e.g. bounded,exact: settled by "
                                                                 "the bound on P(Yes) where it can be (the default) or "
                                                                 "every answer scored on every call (exact_probability)")
    parser.add_argument("--http", default="auto", help="uvicorn HTTP parsers to compare, e.g. auto,h11 (PHOENIX_HTTP)")
    parser.add_argument("--modes", default="one,batched", help="one (--max-batch 1) and/or batched")
    parser.add_argument("--threads", default="1", help="the servers' torch threads to compare, e.g. 1,2")
    parser.add_argument("--windows", default="", help="batched servers' --batch-window-ms values to compare, e.g. 2,20 "
                                                      "(default: the server's own)")
    parser.add_argument("--max-batches", default="", help="batched servers' --max-batch values to compare, e.g. 16,32 "
                                                          "(default: the server's own)")
    parser.add_argument("--workers", default="", help="batched servers' --batch-workers values to compare, e.g. 1,2 "
                                                      "(default: the server's own)")
    parser.add_argument("--inference", default="", help="policy servers' inference to compare: traced,eager "
                                                        "(default: the server's own, traced)")
    parser.add_argument("--frame-cache", default="", help="policy servers' --frame-cache values to compare, e.g. 0,4096 "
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
    caches = [c for c in args.frame_cache.split(",") if c] or [None]
    workers = [w for w in args.workers.split(",") if w] or [None]
    inferences = [i for i in args.inference.split(",") if i] or [None]
    batched = [int(b) for b in args.max_batches.split(",") if b] or [None]
    modes = [(name, max_batch, window, int(threads), cache, worker, inference) for threads in args.threads.split(",")
             for inference in inferences
             for name, max_batches, key in (("one at a time", [1], "one"), ("batched", batched, "batched"))
             if key in args.modes.split(",") for max_batch in max_batches
             for window in ([None] if max_batch == 1 else windows) for cache in caches
             for worker in ([None] if max_batch == 1 else workers)]
    print("| server | HTTP | mode | sessions | calls/s | p50 ms | p99 ms | mean batch | server cores | server CPU ms / call "
          "| model ms / call | load generator cores |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for service, checkpoint, sessions in plan:
        for http in args.http.split(","):
            os.environ["PHOENIX_HTTP"] = http  # the servers started below inherit it
            for name, max_batch, window, threads, cache, worker, inference in modes:
                if service != "policy" and ((cache is not None and cache != caches[0]) or inference not in (None, inferences[0])):
                    continue  # only the policy server has a frame cache and an eager mode
                mode = name + (f" (max {max_batch})" if max_batch not in (None, 1) else "")
                mode += (f", window {window} ms" if window else "") + (f", {threads} torch threads" if threads != 1 else "")
                mode += f", frame cache {cache}" if cache is not None and service == "policy" else ""
                mode += f", {worker} workers" if worker is not None else ""
                mode += f", {inference}" if inference is not None and service == "policy" else ""
                server = ServiceProcess(serve_args(service, checkpoint, max_batch, window, threads, cache, worker, inference),
                                        timeout_s=300)
                try:
                    scorings = args.mcm_scoring.split(",") if service == "mcm" else [""]
                    for scoring, n in ((sc, int(k)) for sc in scorings for k in sessions.split(",")):
                        row = load(service, server.url, n, args.seconds, server.proc.pid, exact=scoring == "exact",
                                   mcm_data=args.mcm_data)
                        extra = f" (two-turn {row['two_turn_share']:.0%})" if "two_turn_share" in row else ""
                        extra += f", {scoring}" if scoring else ""
                        print(f"| {service}{extra} | {http} | {mode} | {n} | {row['calls_per_s']:.1f} | {row['p50']:.1f} | "
                              f"{row['p99']:.1f} | {row['mean_batch']:.2f} | {row['server_cores']:.2f} | "
                              f"{row['server_cpu_ms']:.1f} | {row['model_ms']:.1f} | {row['client_cores']:.2f} |", flush=True)
                finally:
                    server.stop()


if __name__ == "__main__":
    main()
