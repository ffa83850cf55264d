"""MCM `/v1/correct` latency, in-process and over HTTP side by side, in the closed loop's
decoding mode (scored) and threshold, each call with its record's earlier instructions, split
into one-turn answers ("No.") and two-turn corrections.

    .venv/bin/python benchmarks/mcm_latency.py --checkpoint runs/mcm/cpu/model --data EXPORT_DIR --calls 200

Held-out records of a correction export give the frames and proposals (their own mix of right
and wrong proposals; each call is counted under the turns the model actually ran). In-process
times `LocalBackend.correct` on decoded frames; over HTTP a real `phoenix serve mcm` subprocess
on loopback and a keep-alive client: the client's round trip and the server's `server_ms`.
Targets for the cpu preset on 2 cores: p50 < 60 ms one-turn, < 120 ms two-turn, so MPM + MCM fit
the 200 ms tick. The load average is printed: this machine is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from phoenix.imaging import encode_png  # noqa: E402
from phoenix.launcher import ServiceProcess  # noqa: E402
from phoenix.timing import elapsed_ms  # noqa: E402


def percentiles(ms: list[float]) -> dict:
    if not ms:
        return {"n": 0}
    a = np.asarray(ms)
    return {"p50": round(float(np.percentile(a, 50)), 1), "p90": round(float(np.percentile(a, 90)), 1),
            "p99": round(float(np.percentile(a, 99)), 1), "n": len(a)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="a `phoenix corrections export` directory")
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--decoding", default="scored")
    parser.add_argument("--threshold", type=float, default=0.5,
                        help="scored decoding's failure threshold: the closed loop's --mcm-threshold")
    args = parser.parse_args()

    import torch

    from services.mcm.backends import LocalBackend
    from services.mcm.data import load_items

    torch.set_num_threads(1)
    items = load_items(args.data, "heldout") or load_items(args.data, "train")
    picks = [items[i % len(items)] for i in range(args.calls)]
    backend = LocalBackend(args.checkpoint, args.decoding)
    backend.warm_up()
    local = {"one-turn": [], "two-turn": []}
    for it in picks:
        start = time.perf_counter()
        r = backend.correct(it.image, it.task_text, it.proposal, threshold=args.threshold, previous=it.previous)
        local["two-turn" if r.failure else "one-turn"].append(elapsed_ms(start))

    server = ServiceProcess(["serve", "mcm", "--checkpoint", str(args.checkpoint), "--decoding", args.decoding])
    remote = {"one-turn": [], "two-turn": []}
    server_ms = {"one-turn": [], "two-turn": []}
    try:
        with httpx.Client(base_url=server.url, timeout=60) as http:
            encoded = [encode_png(it.image) for it in picks]
            for it, png in zip(picks, encoded):
                start = time.perf_counter()
                r = http.post("/v1/correct", json={"image": png, "task": it.task_text, "proposal_index": it.proposal,
                                                   "failure_threshold": args.threshold, "previous": list(it.previous)})
                ms = elapsed_ms(start)
                r.raise_for_status()
                kind = "two-turn" if r.json()["failure"] else "one-turn"
                remote[kind].append(ms)
                server_ms[kind].append(r.json()["server_ms"])
    finally:
        server.stop()
    report = {
        "checkpoint": str(args.checkpoint), "calls": args.calls, "decoding": args.decoding,
        "threshold": args.threshold, "history": max((len(it.previous) for it in picks), default=0),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        **{f"in_process_{k}": percentiles(v) for k, v in local.items()},
        **{f"http_{k}": percentiles(v) for k, v in remote.items()},
        **{f"server_ms_{k}": percentiles(v) for k, v in server_ms.items()},
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
