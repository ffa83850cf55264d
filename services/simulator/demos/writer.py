"""The robomimic-format HDF5 output: one episode into a demo group (`write_episode`), and the
file kept valid after every demo (`DemoWriter`), which can also reopen an interrupted file to go on
collecting into it (`resume=True`)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from phoenix.annotation import DEFAULT_WINDOW, annotate_actions
from phoenix.robomimic_io import DatasetError, demo_keys, open_dataset, write_motion_index, write_motion_metadata
from services.simulator.demos.episode import Episode

# What a resumed run must share with the run that wrote the file, beyond `env_args`.
COLLECTION_ATTR = "phoenix_collection"  # JSON: first_seed, failed_seeds (the seeds tried and lost)
# Written last by write_episode: a demo without it was cut mid-write (a SIGKILL) and is dropped.
LAST_DATASET = "subgoal"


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
    group.create_dataset(LAST_DATASET, data=np.array(episode.subgoals, dtype=h5py.string_dtype()))


class DemoWriter:
    """The output file, kept valid after every demo. `resume=True` reopens a file an interrupted
    collection wrote instead of replacing it (`_reopen`); either way the writer's state (the demo
    count, the seeds tried) is read from the file."""

    def __init__(self, path: Path, metadata: dict, threshold: float, first_seed: int = 0, resume: bool = False) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        opener = _reopen if resume else _create
        self.file = opener(path, metadata, threshold, first_seed)
        self.data = self.file["data"]
        self.collection = json.loads(self.data.attrs[COLLECTION_ATTR])
        self.count = len(self.data)
        self.kept_seeds = {int(self.data[k].attrs["seed"]) for k in self.data}

    @property
    def tried_seeds(self) -> set[int]:
        return self.kept_seeds | set(self.collection["failed_seeds"])

    def _next_name(self) -> str:
        i = self.count
        while f"demo_{i}" in self.data:
            i += 1
        return f"demo_{i}"

    def _commit(self, length: int, seed: int) -> None:
        self.count += 1
        self.kept_seeds.add(seed)
        self.data.attrs["total"] = int(self.data.attrs["total"]) + length
        self.file.flush()

    def add(self, episode: Episode, threshold: float, model_xml: str) -> None:
        name = self._next_name()
        try:
            write_episode(self.data.create_group(name), episode, threshold, model_xml)
        except BaseException:
            del self.data[name]  # never leave a half-written demo behind
            raise
        self._commit(episode.length, episode.seed)

    def add_from(self, source: Path) -> int:
        """Copy the single demo of a worker's episode file; returns its length."""
        name = self._next_name()
        with h5py.File(source, "r") as src:
            try:
                src.copy(src["demo"], self.data, name=name)
            except BaseException:
                if name in self.data:
                    del self.data[name]
                raise
        demo = self.data[name]
        length = int(demo.attrs["num_samples"])
        self._commit(length, int(demo.attrs["seed"]))
        return length

    def note_failure(self, seed: int) -> None:
        """Record a seed the expert failed, so a resumed run does not try it again."""
        self.collection["failed_seeds"].append(int(seed))
        self.data.attrs[COLLECTION_ATTR] = json.dumps(self.collection)
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def _create(path: Path, metadata: dict, threshold: float, first_seed: int) -> h5py.File:
    file = h5py.File(path, "w")
    data = file.create_group("data")
    data.attrs["env_args"] = json.dumps(metadata)
    data.attrs["total"] = 0
    write_motion_metadata(data, threshold, DEFAULT_WINDOW)
    data.attrs[COLLECTION_ATTR] = json.dumps({"first_seed": int(first_seed), "failed_seeds": []})
    file.flush()
    return file


def _reopen(path: Path, metadata: dict, threshold: float, first_seed: int) -> h5py.File:
    """The file an interrupted collection wrote, after checking it was collected with the same
    settings; a demo cut mid-write is dropped, the finished ones are kept."""
    try:
        file = h5py.File(path, "a")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot reopen to resume ({exc}); collect afresh with --overwrite") from exc
    try:
        data = file.get("data")
        if data is None or COLLECTION_ATTR not in data.attrs:
            raise DatasetError(f"{path}: not a file `phoenix demos collect` can resume (no data/{COLLECTION_ATTR}); "
                               "collect afresh with --overwrite")
        collection = json.loads(data.attrs[COLLECTION_ATTR])
        _check_same(path, "env_args (task, variant, cameras, image size, perturbation)",
                    json.loads(data.attrs["env_args"]), json.loads(json.dumps(metadata)))
        _check_same(path, "--threshold", float(data.attrs["motion_threshold"]), float(threshold))
        _check_same(path, "--seed", int(collection["first_seed"]), int(first_seed))
    except BaseException:
        file.close()
        raise
    for name in [k for k in data if LAST_DATASET not in data[k]]:
        del data[name]
    data.attrs["total"] = sum(int(data[k].attrs["num_samples"]) for k in data)
    file.flush()
    return file


def _check_same(path: Path, what: str, stored: object, requested: object) -> None:
    if stored != requested:
        raise DatasetError(
            f"{path} was collected with other settings ({what}: {stored!r} there, {requested!r} now); "
            "resume with the same settings, or collect afresh with --overwrite"
        )


def write_first_demos(source: Path, out: Path, first: int, overwrite: bool = False) -> tuple[int, int]:
    """Copy the first `first` demos of a collected file (in numeric order, with every attribute)
    to `out` as demo_0 .. demo_{first-1}; returns (demos, steps). A file with gaps in its
    numbering (a resume after a demo cut mid-write) gets its demos renumbered, the renaming
    recorded in `phoenix_subset`. The copy reads as a collection interrupted after those demos:
    its failed seeds are the ones tried before the last kept demo's seed, so `phoenix demos
    collect --resume` on it would try the seeds the full collection tried next."""
    if out.resolve() == source.resolve():
        raise DatasetError(f"--out {out} is the source file itself")
    if out.exists() and not overwrite:
        raise DatasetError(f"{out} exists; pass --overwrite to replace it")
    with open_dataset(source) as src:
        data = src.get("data")
        if data is None or COLLECTION_ATTR not in data.attrs:
            raise DatasetError(f"{source}: not a file `phoenix demos collect` wrote (no data/{COLLECTION_ATTR})")
        keys = demo_keys(data)
        if first > len(keys):
            raise DatasetError(f"{source} holds {len(keys)} demos; --first {first} asks for more")
        names = {key: f"demo_{i}" for i, key in enumerate(keys[:first])}
        seeds = [int(data[k].attrs["seed"]) for k in keys[:first]]
        collection = json.loads(data.attrs[COLLECTION_ATTR])
        collection["failed_seeds"] = [s for s in collection["failed_seeds"] if s < max(seeds)]
        out.parent.mkdir(parents=True, exist_ok=True)
        partial = out.with_name(out.name + ".partial")  # never a half-written file under OUT's name
        with h5py.File(partial, "w") as dst:
            for name, value in src.attrs.items():
                dst.attrs[name] = value
            group = dst.create_group("data")
            for name, value in data.attrs.items():
                group.attrs[name] = value
            for key, name in names.items():
                src.copy(data[key], group, name=name)
            steps = sum(int(group[name].attrs["num_samples"]) for name in names.values())
            group.attrs["total"] = steps
            group.attrs[COLLECTION_ATTR] = json.dumps(collection)
            renamed = {key: name for key, name in names.items() if key != name}
            group.attrs["phoenix_subset"] = json.dumps({"source": str(source), "first": first,
                                                        **({"renamed": renamed} if renamed else {})})
        partial.replace(out)
    return first, steps
