"""Shared fixtures: real servers started as uvicorn subprocesses on free loopback ports."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from phoenix.launcher import ServiceProcess

os.environ.setdefault("MUJOCO_GL", "egl")


class RunningServer(ServiceProcess):
    """A service on a free loopback port for the duration of a test session."""

    def __init__(self, args: list[str], timeout_s: float = 120.0) -> None:
        super().__init__(args, timeout_s=timeout_s)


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
