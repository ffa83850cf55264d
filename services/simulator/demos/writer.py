"""The robomimic-format HDF5 output: one episode into a demo group (`write_episode`), and the
file kept valid after every demo (`DemoWriter`)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from phoenix.annotation import DEFAULT_WINDOW, annotate_actions
from phoenix.robomimic_io import write_motion_index, write_motion_metadata
from services.simulator.demos.episode import Episode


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
