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

`--scoring bounded,exact` times both turn-1 scorings call by call, interleaved (so a change in the
machine's load hits both): `bounded`, the default everywhere but evaluation, settles a verdict by
the bound on P(Yes) where it can; `exact` scores every "Yes." answer on every call.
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
    parser.add_argument("--scoring", default="bounded", help="bounded and/or exact, e.g. bounded,exact (module docstring)")
    args = parser.parse_args()
    scorings = args.scoring.split(",")
    if not scorings or any(sc not in ("bounded", "exact") for sc in scorings):
        parser.error(f"--scoring: bounded and/or exact, got {args.scoring!r}")

    import torch

    from services.mcm.backends import LocalBackend
    from services.mcm.data import load_items

    torch.set_num_threads(1)
    items = load_items(args.data, "heldout") or load_items(args.data, "train")
    picks = [items[i % len(items)] for i in range(args.calls)]
    backend = LocalBackend(args.checkpoint, args.decoding)
    backend.warm_up()
    local = {sc: {"one-turn": [], "two-turn": []} for sc in scorings}
    settled = {sc: 0 for sc in scorings}  # calls whose verdict the bound gave, the answers unscored
    differing = 0  # records whose verdict or decided instruction differs between the scorings
    for it in picks:
        decided = set()
        for sc in scorings:
            start = time.perf_counter()
            r = backend.correct(it.image, it.task_text, it.proposal, threshold=args.threshold, previous=it.previous,
                                exact=sc == "exact")
            local[sc]["two-turn" if r.failure else "one-turn"].append(elapsed_ms(start))
            settled[sc] += r.decoding == "scored" and r.failure_probability is None
            decided.add((r.failure, r.instruction, r.turn1_text))
        differing += len(decided) > 1

    server = ServiceProcess(["serve", "mcm", "--checkpoint", str(args.checkpoint), "--decoding", args.decoding])
    remote = {sc: {"one-turn": [], "two-turn": []} for sc in scorings}
    server_ms = {sc: {"one-turn": [], "two-turn": []} for sc in scorings}
    try:
        with httpx.Client(base_url=server.url, timeout=60) as http:
            encoded = [encode_png(it.image) for it in picks]
            for it, png in zip(picks, encoded):
                for sc in scorings:
                    start = time.perf_counter()
                    r = http.post("/v1/correct", json={"image": png, "task": it.task_text, "proposal_index": it.proposal,
                                                       "failure_threshold": args.threshold, "previous": list(it.previous),
                                                       "exact_probability": sc == "exact"})
                    ms = elapsed_ms(start)
                    r.raise_for_status()
                    kind = "two-turn" if r.json()["failure"] else "one-turn"
                    remote[sc][kind].append(ms)
                    server_ms[sc][kind].append(r.json()["server_ms"])
    finally:
        server.stop()
    report = {
        "checkpoint": str(args.checkpoint), "calls": args.calls, "decoding": args.decoding,
        "threshold": args.threshold, "history": max((len(it.previous) for it in picks), default=0),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "verdicts_differing_between_scorings": differing if len(scorings) > 1 else None,
        **{sc: {"settled_by_bound_in_process": settled[sc], **{f"in_process_{k}": percentiles(v) for k, v in local[sc].items()},
                **{f"http_{k}": percentiles(v) for k, v in remote[sc].items()},
                **{f"server_ms_{k}": percentiles(v) for k, v in server_ms[sc].items()}} for sc in scorings},
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
