"""Scripted-expert demonstrations in robomimic format.

Only successful episodes are kept. Each finished demo is written and flushed at once, with the
file's `total` and metadata updated, so an interrupted run leaves a valid file with the demos
finished so far. Parallel workers are subprocesses that write each successful episode to a
small HDF5 file of their own and report it as a JSON line; the parent copies it into the output.
Nothing crosses a process boundary by pickle.

Perturbed demonstrations (DART-style): with `Perturbation` the *executed* action gets Gaussian
noise and, now and then, a short burst of a random push, while the recorded `actions` stay the
expert's own. The expert is reactive, so the episode then shows it recovering from states off
its nominal path -- exactly the states a learned policy drifts into, and the corrective
instructions (e.g. "backward and upward") that a clean expert never issues. The executed
actions are kept in `actions_executed`, so `states` still replay exactly.

Probes (`probe_prob`): at an instruction tick, now and then, the expert is overridden for one
whole tick (4 steps) by a clean move along one of the vocabulary's 18 directions, gripper held.
The steps are marked in `probes`; the policy's dataset turns each probe into a sample of its
own instruction (hindsight: the instruction is what the executed actions did). Scripted demos
hold almost no "move left with gripper open" from a state where the expert would go down; the
probes give every direction from the states the demos visit, so the codebook has to steer.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np
from tqdm import tqdm

from phoenix.annotation import DEFAULT_THRESHOLD, DEFAULT_WINDOW, annotate_actions
from phoenix.robomimic_io import write_motion_index, write_motion_metadata
from phoenix.vocabulary import DIRECTION_PAIRS, DIRECTIONS, direction_vector, instruction_index
from services.simulator.environment import TaskEnv, env_args

OBS_KEYS = {"eef_pos": "robot0_eef_pos", "eef_quat": "robot0_eef_quat", "gripper_qpos": "robot0_gripper_qpos"}


@dataclass(frozen=True)
class Perturbation:
    """Noise and pushes on the executed translation (never on the gripper, so grasps are the
    expert's), and probes (the gripper held at the expert's command of the probe's first step)."""

    noise: float = 0.0  # std of the Gaussian added to the xyz action every step
    burst_prob: float = 0.0  # chance per step of starting a random push
    burst_steps: tuple[int, int] = (3, 7)  # a push lasts this many steps (low, high exclusive)
    burst_scale: float = 0.5  # xyz action magnitude of a push
    probe_prob: float = 0.0  # chance per instruction tick of a one-tick probe (see module doc)
    probe_scale: tuple[float, float] = (0.3, 0.8)  # xyz action magnitude of a probe, uniform

    @property
    def active(self) -> bool:
        return self.noise > 0 or self.burst_prob > 0 or self.probe_prob > 0

    @classmethod
    def from_dict(cls, raw: dict) -> "Perturbation":
        """The inverse of `dataclasses.asdict` after a JSON round trip (lists back to tuples)."""
        return cls(**{
            **raw,
            "burst_steps": tuple(raw.get("burst_steps", cls.burst_steps)),
            "probe_scale": tuple(raw.get("probe_scale", cls.probe_scale)),
        })

    def validate(self) -> "Perturbation":
        for name in ("noise", "burst_prob", "probe_prob"):
            value = getattr(self, name)
            if not 0 <= value <= 1:
                raise ValueError(f"{name}: must be in [0, 1], got {value}")
        low, high = self.probe_scale
        if not 0 < low <= high <= 1:
            raise ValueError(f"probe_scale: must be 0 < low <= high <= 1, got {self.probe_scale}")
        return self


# The vocabulary's directions as unit vectors: the singles, then the pairs.
_PROBE_SINGLES = np.array([direction_vector(instruction_index((d,), "open")) for d in DIRECTIONS])
_PROBE_PAIRS = np.array([direction_vector(instruction_index(pair, "open")) for pair in DIRECTION_PAIRS]) / np.sqrt(2)


class _Perturber:
    """Turns the expert's action into the executed one, reproducibly from the episode seed."""

    def __init__(self, spec: Perturbation, seed: int) -> None:
        self.spec, self.rng = spec, np.random.default_rng([seed, 0xDA27])
        self.push, self.left = np.zeros(3), 0
        # Probes draw from their own stream, so adding them leaves noise and pushes unchanged.
        self.probe_rng = np.random.default_rng([seed, 0x960BE])
        self.probe, self.probe_left, self.step = np.zeros(7), 0, 0
        self.probing = False  # whether the last executed action was a probe's

    def _maybe_start_probe(self, action: np.ndarray) -> None:
        if self.step % DEFAULT_WINDOW or self.probe_rng.random() >= self.spec.probe_prob:
            return
        # Half single directions (6), half pairs (12): the singles are what a person commands most.
        choices = _PROBE_SINGLES if self.probe_rng.random() < 0.5 else _PROBE_PAIRS
        direction = choices[self.probe_rng.integers(len(choices))]
        self.probe = np.array(action, dtype=np.float64)  # rotation and gripper: the expert's, held
        self.probe[:3] = self.probe_rng.uniform(*self.spec.probe_scale) * direction
        self.probe_left = DEFAULT_WINDOW

    def __call__(self, action: np.ndarray) -> np.ndarray:
        if self.spec.probe_prob > 0 and self.probe_left == 0:
            self._maybe_start_probe(action)
        self.step += 1
        self.probing = self.probe_left > 0
        if self.probing:
            self.probe_left -= 1
            return np.clip(self.probe, -1.0, 1.0)
        out = np.array(action, dtype=np.float64)
        if self.left == 0 and self.rng.random() < self.spec.burst_prob:
            direction = self.rng.normal(size=3)
            self.push = self.spec.burst_scale * direction / (np.linalg.norm(direction) + 1e-9)
            self.left = int(self.rng.integers(*self.spec.burst_steps))
        if self.left > 0:
            out[:3] = self.push
            self.left -= 1
        if self.spec.noise > 0:
            out[:3] += self.rng.normal(0.0, self.spec.noise, size=3)
        return np.clip(out, -1.0, 1.0)


@dataclass(frozen=True)
class CollectConfig:
    task: str
    n: int
    out: Path
    workers: int = 1
    seed: int = 0
    image_size: int = 84
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    variant: str | None = None
    threshold: float = DEFAULT_THRESHOLD
    max_attempts: int | None = None  # default: 2 * n + 20
    perturbation: Perturbation = Perturbation()

    @property
    def attempts(self) -> int:
        return self.max_attempts or 2 * self.n + 20


@dataclass
class Episode:
    seed: int
    success: bool
    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    images: dict[str, np.ndarray]  # camera -> (T, H, W, 3)
    proprio: dict[str, np.ndarray]  # robomimic key -> (T, d)
    subgoals: list[str]
    executed: np.ndarray | None = None  # the executed actions, when they differ (perturbed runs)
    probes: np.ndarray | None = None  # (T,) bool: steps executed by a probe (runs with probes)

    @property
    def length(self) -> int:
        return len(self.actions)


@dataclass
class CollectSummary:
    kept: int = 0
    attempted: int = 0
    steps: int = 0
    seconds: float = 0.0
    failed_seeds: list[int] = field(default_factory=list)


def run_episode(env: TaskEnv, seed: int, perturbation: Perturbation = Perturbation()) -> Episode:
    """One expert episode from reset(seed) until success or the horizon."""
    from services.simulator.experts import make_expert

    expert = make_expert(env.spec.name)
    perturb = _Perturber(perturbation, seed) if perturbation.active else None
    obs = env.reset(seed)
    states, actions, executed, probes, rewards, subgoals = [], [], [], [], [], []
    images: dict[str, list] = {cam: [] for cam in env.cameras}
    proprio: dict[str, list] = {key: [] for key in OBS_KEYS.values()}
    success = False
    while env.step_count < env.horizon:
        state = env.privileged()
        action = expert.act(state)
        states.append(env.sim_state())
        subgoals.append(expert.phase(state).subgoal)
        for cam in env.cameras:
            images[cam].append(obs.images[cam])
        for attr, key in OBS_KEYS.items():
            proprio[key].append(getattr(obs, attr))
        run = perturb(action) if perturb else action
        obs, reward, done, success = env.step(run)
        actions.append(action)
        executed.append(run)
        probes.append(bool(perturb and perturb.probing))
        rewards.append(reward)
        if done:
            break
    return Episode(
        seed=seed,
        success=success,
        states=np.asarray(states),
        actions=np.asarray(actions, dtype=np.float64),
        rewards=np.asarray(rewards, dtype=np.float64),
        images={cam: np.asarray(frames, dtype=np.uint8) for cam, frames in images.items()},
        proprio={key: np.asarray(values, dtype=np.float64) for key, values in proprio.items()},
        subgoals=subgoals,
        executed=np.asarray(executed, dtype=np.float64) if perturb else None,
        probes=np.asarray(probes, dtype=bool) if perturbation.probe_prob > 0 else None,
    )


def write_episode(group: h5py.Group, episode: Episode, threshold: float, model_xml: str) -> None:
    """Write one episode's datasets into an (empty) demo group."""
    dones = np.zeros(episode.length, dtype=np.int64)
    dones[-1] = 1
    group.attrs["num_samples"] = episode.length
    group.attrs["seed"] = episode.seed
    group.attrs["model_file"] = model_xml
    group.create_dataset("states", data=episode.states)
    group.create_dataset("actions", data=episode.actions)
    if episode.executed is not None:
        group.create_dataset("actions_executed", data=episode.executed)
    if episode.probes is not None:
        group.create_dataset("probes", data=episode.probes.astype(np.uint8))
    group.create_dataset("rewards", data=episode.rewards)
    group.create_dataset("dones", data=dones)
    obs = group.create_group("obs")
    for cam, frames in episode.images.items():
        obs.create_dataset(f"{cam}_image", data=frames, compression="gzip", compression_opts=4, chunks=(1, *frames.shape[1:]))
    for key, values in episode.proprio.items():
        obs.create_dataset(key, data=values)
    write_motion_index(group, annotate_actions(episode.actions, threshold, DEFAULT_WINDOW))
    group.create_dataset("subgoal", data=np.array(episode.subgoals, dtype=h5py.string_dtype()))


class DemoWriter:
    """The output file, kept valid after every demo."""

    def __init__(self, path: Path, metadata: dict, threshold: float) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.file = h5py.File(path, "w")
        self.data = self.file.create_group("data")
        self.data.attrs["env_args"] = json.dumps(metadata)
        self.data.attrs["total"] = 0
        write_motion_metadata(self.data, threshold, DEFAULT_WINDOW)
        self.count = 0
        self.file.flush()

    def _commit(self, length: int) -> None:
        self.count += 1
        self.data.attrs["total"] = int(self.data.attrs["total"]) + length
        self.file.flush()

    def add(self, episode: Episode, threshold: float, model_xml: str) -> None:
        name = f"demo_{self.count}"
        try:
            write_episode(self.data.create_group(name), episode, threshold, model_xml)
        except BaseException:
            del self.data[name]  # never leave a half-written demo behind
            raise
        self._commit(episode.length)

    def add_from(self, source: Path) -> int:
        """Copy the single demo of a worker's episode file; returns its length."""
        name = f"demo_{self.count}"
        with h5py.File(source, "r") as src:
            try:
                src.copy(src["demo"], self.data, name=name)
            except BaseException:
                if name in self.data:
                    del self.data[name]
                raise
        length = int(self.data[name].attrs["num_samples"])
        self._commit(length)
        return length

    def close(self) -> None:
        self.file.close()


def _make_env(config: CollectConfig) -> TaskEnv:
    return TaskEnv(config.task, variant=config.variant, cameras=config.cameras, image_size=config.image_size)


def _serial(config: CollectConfig, writer: DemoWriter, bar: tqdm, summary: CollectSummary) -> None:
    env = _make_env(config)
    xml = env.model_xml()
    try:
        for seed in range(config.seed, config.seed + config.attempts):
            if summary.kept >= config.n:
                break
            episode = run_episode(env, seed, config.perturbation)
            summary.attempted += 1
            if episode.success:
                writer.add(episode, config.threshold, xml)
                summary.kept += 1
                summary.steps += episode.length
                bar.update(1)
            else:
                summary.failed_seeds.append(seed)
            bar.set_postfix(tried=summary.attempted, kept=summary.kept)
    finally:
        env.close()


def _worker_command(config: CollectConfig, index: int, tmpdir: Path) -> list[str]:
    seeds = list(range(config.seed + index, config.seed + config.attempts, config.workers))
    spec = {
        "task": config.task, "variant": config.variant, "cameras": list(config.cameras),
        "image_size": config.image_size, "threshold": config.threshold, "seeds": seeds, "tmpdir": str(tmpdir),
        "perturbation": asdict(config.perturbation),
    }
    return [sys.executable, "-m", "services.simulator.demos", json.dumps(spec)]


def _worker_lines(procs: list[subprocess.Popen]) -> Iterator[dict]:
    """JSON lines from all workers, as they come, until every worker has finished."""
    import selectors

    sel = selectors.DefaultSelector()
    for proc in procs:
        sel.register(proc.stdout, selectors.EVENT_READ, proc)
    open_count = len(procs)
    while open_count:
        for key, _ in sel.select():
            line = key.fileobj.readline()
            if not line:
                sel.unregister(key.fileobj)
                open_count -= 1
                continue
            yield json.loads(line)


def _parallel(config: CollectConfig, writer: DemoWriter, bar: tqdm, summary: CollectSummary) -> None:
    env_vars = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory(prefix="phoenix-demos-", dir=config.out.parent) as tmp:
        procs = [
            subprocess.Popen(_worker_command(config, i, Path(tmp)), stdout=subprocess.PIPE, text=True, env=env_vars)
            for i in range(config.workers)
        ]
        try:
            for msg in _worker_lines(procs):
                if summary.kept >= config.n:
                    break
                summary.attempted += 1
                if msg["success"]:
                    summary.steps += writer.add_from(Path(msg["path"]))
                    summary.kept += 1
                    bar.update(1)
                else:
                    summary.failed_seeds.append(msg["seed"])
                if msg.get("path"):
                    Path(msg["path"]).unlink(missing_ok=True)
                bar.set_postfix(tried=summary.attempted, kept=summary.kept)
        finally:
            for proc in procs:
                proc.kill()
                proc.wait()
    failed = [p.returncode for p in procs if p.returncode not in (0, -9)]
    if failed and summary.kept < config.n:
        raise RuntimeError(f"demo workers exited with codes {failed}")


def collect(config: CollectConfig) -> CollectSummary:
    start = time.perf_counter()
    config.perturbation.validate()
    metadata = env_args(config.task, config.variant, config.cameras, config.image_size)
    if config.perturbation.active:
        metadata["phoenix"]["perturbation"] = asdict(config.perturbation)
    writer = DemoWriter(config.out, metadata, config.threshold)
    summary = CollectSummary()
    try:
        with tqdm(total=config.n, desc=f"{config.task} demos", unit="demo") as bar:
            run = _serial if config.workers == 1 else _parallel
            run(config, writer, bar, summary)
    finally:
        writer.close()
        summary.seconds = time.perf_counter() - start
    return summary


def _worker_main(spec: dict) -> None:
    """Subprocess worker: run the given seeds, one small HDF5 per success, a JSON line each."""
    env = TaskEnv(spec["task"], variant=spec["variant"], cameras=tuple(spec["cameras"]), image_size=spec["image_size"])
    xml = env.model_xml()
    perturbation = Perturbation.from_dict(spec.get("perturbation") or {})
    for seed in spec["seeds"]:
        episode = run_episode(env, seed, perturbation)
        path = ""
        if episode.success:
            path = str(Path(spec["tmpdir"]) / f"seed_{seed}.hdf5")
            with h5py.File(path, "w") as f:
                write_episode(f.create_group("demo"), episode, spec["threshold"], xml)
        print(json.dumps({"seed": seed, "success": episode.success, "path": path, "steps": episode.length}), flush=True)


if __name__ == "__main__":
    _worker_main(json.loads(sys.argv[1]))
