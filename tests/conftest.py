"""Shared fixtures: real servers started as uvicorn subprocesses on free loopback ports."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from phoenix.launcher import ServiceProcess

os.environ.setdefault("MUJOCO_GL", "egl")
# pytest-xdist's workers start with COLUMNS=80, and rich fixes a console's width from COLUMNS when
# it is made (at import): the CLI tests' own COLUMNS would not reach it. Serial runs have none.
os.environ.pop("COLUMNS", None)
# Policies run eager here, in process and in the policy servers the tests start (so the two still
# give the same chunks): tracing and checking one costs seconds at every load, and
# tests/test_policy_model.py checks the traced path against eager.
os.environ.setdefault("PHOENIX_POLICY_EAGER", "1")


class RunningServer(ServiceProcess):
    """A service on a free loopback port for the duration of a test session."""

    def __init__(self, args: list[str], timeout_s: float = 120.0) -> None:
        super().__init__(args, timeout_s=timeout_s)


@pytest.fixture(scope="session", autouse=True)
def _shared_models_root(tmp_path_factory) -> None:
    """Where models every test module may read are trained once per run: under xdist, the run's
    directory above the workers' own (pytest keeps the last few runs' and removes older ones)."""
    import support.mpm

    base = tmp_path_factory.getbasetemp()
    support.mpm.SHARED_ROOT = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def simulator_server() -> Iterator[RunningServer]:
    server = RunningServer(["serve", "simulator", "--max-sessions", "3", "--idle-timeout", "600"])
    yield server
    server.stop()


@pytest.fixture(scope="session")
def privileged_server() -> Iterator[RunningServer]:
    server = RunningServer(["serve", "simulator", "--max-sessions", "2", "--idle-timeout", "3", "--privileged"])
    yield server
    server.stop()


@pytest.fixture(scope="session")
def servers(tmp_path_factory) -> Iterator[dict[str, str]]:
    """The four servers with tiny models (an untrained Lift policy, the shared tiny MPM, an MCM
    trained for 40 steps), for whatever drives them: the table, the orchestrator, the console."""
    from support.mcm import train_tiny_mcm, write_mcm_export
    from support.mpm import shared_tiny_checkpoint
    from support.policy_data import write_untrained_checkpoint

    root = tmp_path_factory.mktemp("table")
    policy = write_untrained_checkpoint(root / "policy", tasks=["Lift"])
    mcm = train_tiny_mcm(root / "mcm", write_mcm_export(root / "data"), steps=40)
    started = {
        "simulator": RunningServer(["serve", "simulator", "--privileged", "--max-sessions", "4"]),
        "policy": RunningServer(["serve", "policy", "--checkpoint", str(policy)]),
        "mpm": RunningServer(["serve", "mpm", "--checkpoint", str(shared_tiny_checkpoint())]),
        "mcm": RunningServer(["serve", "mcm", "--checkpoint", str(mcm)]),
    }
    yield {k: s.url for k, s in started.items()}
    for s in started.values():
        s.stop()
