"""SIGKILL `phoenix demos collect` and `phoenix demos relabel` at random moments: does the file
they leave open, hold only whole demos, and let the command go on?

    .venv/bin/python benchmarks/sigkill_resume.py [--trials 8 --task Lift --seed 0]

Each collect trial starts a 20-demo collection, kills it with SIGKILL after 10-30 s (no handler
runs), checks the file (it opens, `total` matches the demos, every demo has its datasets) and
runs `--resume` to a few more demos than it holds. Each relabel trial copies a finished file,
kills `demos relabel` after 4-14 s, checks the file the same way and relabels the rest. Prints
one line per trial and the counts. Lift keeps it short; the writing code is the same for every
task. A SIGKILL during HDF5's own write can in principle leave a file HDF5 cannot open; this
counts how often that happens here.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

ROOT = Path(__file__).resolve().parents[1]
PHOENIX = [sys.executable, "-m", "phoenix.cli"]
ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "COLUMNS": "1000"}


def _check(path: Path, key: str | None = None) -> tuple[int, int]:
    """(demos, demos holding `key`); raises if the file is not whole."""
    with h5py.File(path) as f:
        data = f["data"]
        for name in data:
            demo = data[name]
            assert demo["actions"].shape[0] == demo["states"].shape[0] == int(demo.attrs["num_samples"]), name
            demo["subgoal"][()]
        assert int(data.attrs["total"]) == sum(int(data[n].attrs["num_samples"]) for n in data), "total"
        return len(data), sum(key in data[n] for n in data) if key else 0


def _killed(command: list[str], after: float) -> None:
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV, cwd=ROOT)
    time.sleep(after)
    proc.kill()
    proc.wait()


def _collect(task: str, out: Path, n: int, *extra: str) -> list[str]:
    return [*PHOENIX, "demos", "collect", "--task", task, "--n", str(n), "--out", str(out), "--image-size", "32",
            "--cameras", "agentview", *extra]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--seed", type=int, default=0, help="seeds the kill times")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    counts = {"collect": [0, 0], "relabel": [0, 0]}  # [whole and resumed, not]
    with tempfile.TemporaryDirectory(prefix="sigkill-") as tmp:
        root = Path(tmp)
        finished = None
        for trial in range(args.trials):
            out = root / f"collect{trial}.hdf5"
            after = rng.uniform(10, 30)
            _killed(_collect(args.task, out, 20), after)
            try:
                held, _ = _check(out)
                done = subprocess.run(_collect(args.task, out, held + 2, "--resume"), capture_output=True, text=True,
                                      env=ENV, cwd=ROOT)
                assert done.returncode == 0, done.stderr[-500:]
                after_resume, _ = _check(out)
                assert after_resume == held + 2, f"{after_resume} demos after resuming to {held + 2}"
                counts["collect"][0] += 1
                finished = finished or out
                print(f"collect {trial}: killed after {after:.1f} s with {held} demos; resumed to {after_resume}")
            except Exception as exc:  # noqa: BLE001 - every way a file can be lost is the figure
                counts["collect"][1] += 1
                print(f"collect {trial}: killed after {after:.1f} s; NOT resumable: {exc}")
        for trial in range(args.trials if finished else 0):
            copy = root / f"relabel{trial}.hdf5"
            shutil.copy(finished, copy)
            after = rng.uniform(4, 14)
            _killed([*PHOENIX, "demos", "relabel", str(copy)], after)
            try:
                demos, labelled = _check(copy, "motion_index_oracle")
                done = subprocess.run([*PHOENIX, "demos", "relabel", str(copy)], capture_output=True, text=True, env=ENV,
                                      cwd=ROOT)
                assert done.returncode == 0, done.stderr[-500:]
                assert _check(copy, "motion_index_oracle") == (demos, demos), "not every demo relabelled"
                counts["relabel"][0] += 1
                print(f"relabel {trial}: killed after {after:.1f} s with {labelled}/{demos} relabelled; finished")
            except Exception as exc:  # noqa: BLE001
                counts["relabel"][1] += 1
                print(f"relabel {trial}: killed after {after:.1f} s; NOT whole: {exc}")
    for what, (ok, bad) in counts.items():
        print(f"{what}: {ok}/{ok + bad} killed runs left a whole file that went on")


if __name__ == "__main__":
    main()
