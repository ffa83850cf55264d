"""robosuite's log lines stay out of our commands unless `phoenix --verbose` (PHOENIX_VERBOSE)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from phoenix import cli
from services.simulator import robosuite_log

ROOT = Path(__file__).resolve().parents[1]
MAKE_ENV = "from services.simulator.environment import TaskEnv; TaskEnv('Lift', cameras=()).close()"


def _stderr_of_making_an_env(verbose: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != robosuite_log.VERBOSE_ENV}
    if verbose is not None:
        env[robosuite_log.VERBOSE_ENV] = verbose
    done = subprocess.run([sys.executable, "-c", MAKE_ENV], cwd=ROOT, env={**env, "MUJOCO_GL": "egl"},
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stderr


def test_making_an_environment_prints_nothing_of_robosuite_unless_verbose():
    assert "[robosuite" not in _stderr_of_making_an_env(None)
    loud = _stderr_of_making_an_env("1")
    assert "[robosuite INFO] Loading controller configuration" in loud
    assert 'The config has defined for the controller "left"' in loud
    assert "No private macro file found" in loud  # an import-time line: the filter came first


def test_errors_always_pass(monkeypatch):
    monkeypatch.delenv(robosuite_log.VERBOSE_ENV, raising=False)
    robosuite_log.quiet_robosuite()
    robosuite_log.quiet_robosuite()  # idempotent
    logger = logging.getLogger(robosuite_log.LOGGER_NAME)
    assert logger.filters.count(robosuite_log._FILTER) == 1

    def record(level):
        return logging.LogRecord(robosuite_log.LOGGER_NAME, level, __file__, 1, "m", None, None)

    assert not robosuite_log._FILTER.filter(record(logging.WARNING))
    assert robosuite_log._FILTER.filter(record(logging.ERROR))
    monkeypatch.setenv(robosuite_log.VERBOSE_ENV, "0")
    assert not robosuite_log._FILTER.filter(record(logging.INFO))
    monkeypatch.setenv(robosuite_log.VERBOSE_ENV, "1")
    assert robosuite_log._FILTER.filter(record(logging.INFO))


def test_the_root_verbose_option_sets_the_variable_workers_inherit(monkeypatch):
    monkeypatch.delenv(robosuite_log.VERBOSE_ENV, raising=False)  # restored after the test
    assert cli.VERBOSE_ENV == robosuite_log.VERBOSE_ENV
    result = CliRunner().invoke(cli.app, ["tasks", "list"])
    assert result.exit_code == 0 and robosuite_log.VERBOSE_ENV not in os.environ
    result = CliRunner().invoke(cli.app, ["--verbose", "tasks", "list"])
    assert result.exit_code == 0, result.output
    assert "Stack_D0" in result.output and os.environ[robosuite_log.VERBOSE_ENV] == "1"
