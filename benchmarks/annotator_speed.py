"""Annotator speed: 160,000 actions (the paper's dataset size), as one array and as 800 demos.

    python benchmarks/annotator_speed.py
"""

from __future__ import annotations

import time

import numpy as np

from phoenix.annotation import annotate_actions

N_ACTIONS = 160_000


def best_of(fn, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(N_ACTIONS, 7)) * [0.3, 0.3, 0.3, 0.1, 0.1, 0.1, 1.0]
    demos = np.split(actions, 800)  # 200 steps each, annotated one demo at a time
    whole = best_of(lambda: annotate_actions(actions))
    per_demo = best_of(lambda: [annotate_actions(d) for d in demos])
    print(f"annotate {N_ACTIONS} actions, one array : {whole * 1e3:8.1f} ms")
    print(f"annotate {N_ACTIONS} actions, 800 demos : {per_demo * 1e3:8.1f} ms  (target < 5000 ms)")


if __name__ == "__main__":
    main()
