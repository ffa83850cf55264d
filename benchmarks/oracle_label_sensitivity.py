"""How much object-position error the oracle's exact label tolerates (issue 12: the 70% corrected top-1).

    .venv/bin/python benchmarks/oracle_label_sensitivity.py --demos cache/demo/Stack_D0_200_perturbed_probes.hdf5 [--demos-used 40] [--radii 0,2,5,10,20]

The corrector's instruction is the look-ahead oracle's: the expert's next 4 actions from the
state, summed, with each axis dominant past a threshold. A model that reads the scene from a
camera sees each object's position only to within some error. This script asks how often the
exact label survives such an error: for every 5 Hz tick of the first demos of a robomimic file,
each object not in the hand is moved by `r` mm horizontally (a random direction, independently
per object), and the oracle labels the moved state again. The share of ticks whose label stays
the same is the best exact top-1 any perceiver with that much error can reach on these states,
whatever it is trained on; the same share for the gripper state alone and for the directions
alone says which part of the label the error breaks. Grouped by the expert's subgoal.

A tick whose unmoved relabel differs from the label stored in the file is counted and left out
(it should be none: the oracle is deterministic in the state).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from phoenix.vocabulary import decompose  # noqa: E402
from services.simulator.oracle import ORACLE_KEY, LookaheadOracle, _file_task  # noqa: E402


def moved_state(oracle: LookaheadOracle, state: np.ndarray, command: np.ndarray, radius_m: float,
                rng: np.random.Generator) -> np.ndarray:
    """`state` with every object that is not grasped shifted by `radius_m` in a random horizontal direction."""
    shadow = oracle.shadow
    shadow.set_sim_state(state, command)
    grasped = {short: pose.grasped for short, pose in shadow.privileged().objects.items()}
    sim = shadow.env.sim
    for short, name in shadow.spec.objects.items():
        if grasped[short]:
            continue
        for joint in shadow._objects[name].joints:
            start, _ = sim.model.get_joint_qpos_addr(joint)
            angle = rng.uniform(0, 2 * np.pi)
            sim.data.qpos[start:start + 2] += radius_m * np.array([np.cos(angle), np.sin(angle)])
    sim.forward()
    return shadow.sim_state()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--demos", type=Path, required=True)
    parser.add_argument("--demos-used", type=int, default=40, help="the file's first N demos")
    parser.add_argument("--radii", default="0,2,5,10,20", help="object-position errors in mm")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    radii = [float(r) for r in args.radii.split(",")]
    rng = np.random.default_rng(args.seed)
    with h5py.File(args.demos, "r") as f:
        data = f["data"]
        task, variant = _file_task(data, args.demos)
        threshold, window = float(data.attrs["motion_threshold"]), int(data.attrs["motion_window"])
        names = sorted(data.keys(), key=lambda k: int(k.split("_")[-1]))[:args.demos_used]
        oracle = LookaheadOracle(task, threshold=threshold, window=window, variant=variant)
        same = defaultdict(lambda: np.zeros(3))  # (radius, subgoal) -> [exact, gripper, directions]
        counts: dict[tuple, int] = defaultdict(int)
        mismatched, t0 = 0, time.perf_counter()
        try:
            for name in tqdm(names, desc="demos"):
                demo = data[name]
                oracle.set_model(str(demo.attrs["model_file"]))
                states, stored = demo["states"][()], demo[ORACLE_KEY][()]
                commands = oracle.shadow.gripper_commands(demo["actions"][()])
                subgoals = [s.decode() if isinstance(s, bytes) else str(s) for s in demo["subgoal"][()]]
                for step in range(0, len(states), window):
                    if oracle.instruction(states[step], commands[step]) != stored[step]:
                        mismatched += 1
                        continue
                    directions, gripper = decompose(int(stored[step]))
                    for r in radii:
                        moved = oracle.instruction(moved_state(oracle, states[step], commands[step], r / 1000, rng),
                                                   commands[step])
                        moved_directions, moved_gripper = decompose(moved)
                        hit = np.array([moved == stored[step], moved_gripper == gripper,
                                        set(moved_directions) == set(directions)], dtype=float)
                        for group in (subgoals[step], "all"):
                            same[(r, group)] += hit
                            counts[(r, group)] += 1
        finally:
            oracle.close()
    groups = ["all"] + sorted({g for _, g in counts if g != "all"}, key=lambda g: -counts[(radii[0], g)])
    print(f"{task}: {counts[(radii[0], 'all')]} ticks of {len(names)} demos ({args.demos.name}), "
          f"{mismatched} whose relabel differed from the file's; {time.perf_counter() - t0:.0f} s")
    print("| subgoal | ticks | " + " | ".join(f"{r:g} mm: exact / gripper / directions" for r in radii) + " |")
    print("|---|---|" + "---|" * len(radii))
    for g in groups:
        n = counts[(radii[0], g)]
        cells = [" / ".join(f"{v / counts[(r, g)]:.0%}" for v in same[(r, g)]) for r in radii]
        print(f"| {g} | {n} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
