"""The oracle instruction: what the scripted expert would do next from a given simulator state.

Computed by simulated look-ahead rather than by asking `expert.act` once: a shadow copy of the
environment (same MJCF model, no cameras, so no rendering cost) is set to the state, the
expert runs `window` steps in it, and those actions are annotated exactly as demonstrations
are (sum of xyz deltas, threshold, gripper from the first action). One `act` repeated would
miss phase changes inside the window (e.g. the gripper closing on its third step). The
experts plan from the state alone, so any state is a valid start; the look-ahead differs
from a real expert rollout only by the OSC controller's internal goal, which a state does not
carry.

Two users: instructed rollouts (the paper's "Human Intervention (Oracle)" row, in
`orchestrator/`) and `phoenix demos relabel`, which writes the oracle's instruction for every
stored state of a demo file. For perturbed demos that is the cleaner label: the trajectory
annotation of a perturbed demo depends on pushes still to come, the oracle's only on the state.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from phoenix.annotation import DEFAULT_THRESHOLD, DEFAULT_WINDOW, annotate_actions
from phoenix.robomimic_io import DatasetError, demo_keys, open_data_group, open_dataset, read_env_args

ORACLE_KEY = "motion_index_oracle"


class LookaheadOracle:
    """The annotated direction of the expert's own next `window` actions from a given state."""

    def __init__(
        self,
        task: str,
        model_xml: str | None = None,
        threshold: float = DEFAULT_THRESHOLD,
        window: int = DEFAULT_WINDOW,
        variant: str | None = None,
    ) -> None:
        from services.simulator.environment import TaskEnv
        from services.simulator.experts import make_expert

        self.shadow = TaskEnv(task, variant=variant, cameras=())
        if model_xml is not None:
            self.set_model(model_xml)
        self.expert = make_expert(task)
        self.threshold, self.window = threshold, window

    def set_model(self, model_xml: str) -> None:
        """Use this exact MJCF model (an episode's object sizes and placements)."""
        self.shadow.use_model(model_xml)

    def instruction(self, sim_state: np.ndarray, gripper_command: np.ndarray | None = None) -> int:
        """The look-ahead from MuJoCo state `sim_state` with the gripper's ramped command
        (`TaskEnv.gripper_command`; None: zero). Both set, the answer depends on nothing else:
        not on the states this shadow looked ahead from before (another episode's, another session's)."""
        return self.look(sim_state, gripper_command)[0]

    def look(self, sim_state: np.ndarray, gripper_command: np.ndarray | None = None) -> tuple[int, object]:
        """(`instruction`, the privileged state it started from): one state set serves both."""
        self.shadow.set_sim_state(sim_state, gripper_command)
        seen, actions = [], []
        for _ in range(self.window):
            seen.append(self.shadow.privileged())
            actions.append(self.expert.act(seen[-1]))
            self.shadow.step(actions[-1])
        return int(annotate_actions(np.asarray(actions), self.threshold, self.window)[0]), seen[0]

    def next_instruction(self, env, obs) -> int:
        """The instructor interface of the rollouts: the oracle at the env's current state."""
        return self.instruction(*env.oracle_state())

    def close(self) -> None:
        self.shadow.close()


def write_oracle_labels(oracle: LookaheadOracle, demo: h5py.Group, key: str = ORACLE_KEY) -> np.ndarray:
    """The oracle's instruction for every stored state of one demo group (its `states`,
    `actions` and `model_file`), written into `key` (replacing it); returned."""
    oracle.set_model(str(demo.attrs["model_file"]))
    commands = oracle.shadow.gripper_commands(demo["actions"][()])
    labels = np.array([oracle.instruction(s, c) for s, c in zip(demo["states"][()], commands)], dtype=np.int64)
    if key in demo:
        del demo[key]
    written = demo.create_dataset(key, data=labels)
    written.attrs["source"] = "oracle look-ahead (services/simulator/oracle.py)"
    written.attrs["threshold"], written.attrs["window"] = oracle.threshold, oracle.window
    return labels


@dataclass
class RelabelSummary:
    demos: int
    relabelled: int  # demos written this run (the others held the key already)
    steps: int
    agreement: float  # fraction of relabelled steps where the oracle equals motion_index
    seconds: float


def _file_task(data: h5py.Group, path: Path) -> tuple[str, str | None]:
    phoenix = read_env_args(data)["phoenix"]
    if not phoenix.get("task"):
        raise DatasetError(f"{path}: env_args name no Phoenix task; only demos collected by `phoenix demos collect` can be relabelled")
    return str(phoenix["task"]), phoenix.get("variant")


def relabel_file(
    path: Path, key: str = ORACLE_KEY, overwrite: bool = False, progress: bool = True, first: int | None = None
) -> RelabelSummary:
    """Write the oracle's instruction for every stored state of every demo (of the `first` demos,
    in the file's order: what `corrections collect --source expert --episodes N` reads) into `key`.

    Each demo is written and flushed as soon as it is done, so an interrupted run keeps what it
    finished and a second run continues with the demos that lack `key` (unless `overwrite`).
    `motion_index` (the trajectory annotation) is never touched.
    """
    if not key.startswith("motion_index_"):
        raise DatasetError(f"key {key!r}: must start with 'motion_index_' (motion_index itself is the trajectory annotation)")
    path = Path(path)
    start = time.perf_counter()
    with open_dataset(path, "r+") as f:
        data = open_data_group(f, path)
        task, variant = _file_task(data, path)
        keys = demo_keys(data)[:first] if first is not None else demo_keys(data)
        for k in keys:
            if "states" not in data[k] or "model_file" not in data[k].attrs:
                raise DatasetError(f"{path}: {k} lacks 'states' or the 'model_file' attribute")
        threshold = float(data.attrs.get("motion_threshold", DEFAULT_THRESHOLD))
        window = int(data.attrs.get("motion_window", DEFAULT_WINDOW))
        todo = [k for k in keys if overwrite or key not in data[k]]
        oracle = LookaheadOracle(task, threshold=threshold, window=window, variant=variant)
        steps, agree = 0, 0
        try:
            for k in tqdm(todo, desc=f"relabel {path.name}", unit="demo", disable=not progress):
                demo = data[k]
                labels = write_oracle_labels(oracle, demo, key)
                f.flush()
                steps += len(labels)
                if "motion_index" in demo:
                    agree += int((demo["motion_index"][()] == labels).sum())
        finally:
            oracle.close()
    return RelabelSummary(len(keys), len(todo), steps, agree / max(steps, 1), time.perf_counter() - start)
