"""Scripted-expert demonstrations in robomimic format.

    perturbation.py  Perturbation (noise, pushes, probes) and the Perturber that applies it
    episode.py       run_episode -> Episode (one expert episode and what it recorded)
    writer.py        write_episode and DemoWriter (the HDF5 file, valid after every demo)
    collection.py    CollectConfig, collect(): serial or parallel worker subprocesses

Only successful episodes are kept. `python -m services.simulator.demos SPEC_JSON` is a worker.
"""

from services.simulator.demos.collection import CollectConfig, CollectSummary, collect, worker_main
from services.simulator.demos.episode import OBS_KEYS, Episode, run_episode
from services.simulator.demos.perturbation import Perturbation, Perturber
from services.simulator.demos.writer import DemoWriter, write_episode

__all__ = [
    "OBS_KEYS",
    "CollectConfig",
    "CollectSummary",
    "DemoWriter",
    "Episode",
    "Perturbation",
    "Perturber",
    "collect",
    "run_episode",
    "worker_main",
    "write_episode",
]
