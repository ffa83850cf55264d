"""The correction log: every tick committed as it happens (a SIGKILLed run loses at most the
tick in flight and opens cleanly), `phoenix log show`, and `phoenix log export` to training data."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest
from support.mpm import shared_tiny_checkpoint
from support.policy_data import write_untrained_checkpoint
from typer.testing import CliRunner

from orchestrator.correction_log import CorrectionLog, LogError, TickRow, open_log
from phoenix.cli import app
from phoenix.correction_data import CorrectionDataset

cli = CliRunner()


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    return write_untrained_checkpoint(tmp_path_factory.mktemp("log_policy"), tasks=["Lift"])


def _eval(policy, out, trials=1, max_steps=12):
    return ["eval", "policy", "--checkpoint", str(policy), "--task", "Lift", "--trials", str(trials), "--max-steps",
            str(max_steps), "--out", str(out), "--video", "gif", "--instructions", "mpm", "--mpm",
            str(shared_tiny_checkpoint()), "--corrector", "scripted"]


def test_an_evaluation_logs_every_tick_and_exports_it(tmp_path, policy):
    out = tmp_path / "run"
    assert cli.invoke(app, _eval(policy, out)).exit_code == 0
    log = open_log(out)
    (episode,) = log.episodes()
    ticks = log.ticks(episode["id"])
    assert episode["method"] == "mpm+scripted-all" and episode["success"] == 0 and episode["reason"] == "max_steps"
    assert len(ticks) == 3 and [t["step"] for t in ticks] == [0, 4, 8]
    assert all((out / t["frame"]).is_file() and {"instructor", "corrector", "actor", "env"} <= set(t["latency"]) for t in ticks)
    assert all(t["decided_by"] == ("corrector" if t["failure"] else "instructor") for t in ticks)
    (run,) = log.runs()
    assert run["servers"]["policy"]["checkpoint_id"] and run["servers"]["mpm"]["checkpoint_id"]
    log.close()
    shown = cli.invoke(app, ["log", "show", str(out)], env={"COLUMNS": "200"})
    assert shown.exit_code == 0 and "mpm+scripted-all" in shown.output and "instructor" in shown.output
    exported = cli.invoke(app, ["log", "export", str(out), "--to", "corrections", "--out", str(tmp_path / "corr")])
    assert exported.exit_code == 0, exported.output
    records = CorrectionDataset(tmp_path / "corr").records()
    assert [(r.proposal, r.corrected, r.failure) for r in records] == [(t["proposal"], t["decided"], bool(t["failure"])) for t in ticks]
    none = cli.invoke(app, ["log", "export", str(out), "--to", "mpm", "--out", str(tmp_path / "m")])
    assert none.exit_code == 2 and "no finished successful episodes" in " ".join(none.output.split())


def test_mpm_export_keeps_successful_episodes_decided_instructions(tmp_path):
    log = CorrectionLog(tmp_path / "run")
    run = log.start_run({"task": "Lift", "task_text": "lift the red cube"}, {})
    for success in (True, False):
        e = log.start_episode(run, "Lift", 7, "phoenix")
        frame = log.save_frame(e, 0, np.zeros((8, 8, 3), np.uint8))
        log.log_tick(e, TickRow(0, 0, 3, 5, "corrector", True, "not_above_object", "The gripper is not above the red cube.",
                                "grasp the red cube", "missing_axis", "approach", None, {}, frame, success))
        log.end_episode(e, success, 4, "success" if success else "horizon")
    log.close()
    result = cli.invoke(app, ["log", "export", str(tmp_path / "run"), "--to", "mpm", "--out", str(tmp_path / "m")])
    assert result.exit_code == 0, result.output
    (record,) = CorrectionDataset(tmp_path / "m").records()
    assert record.corrected == 5 and not record.failure and record.task_text == "lift the red cube"


def test_a_killed_run_loses_at_most_the_tick_in_flight(tmp_path, policy):
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "phoenix.cli", *_eval(policy, out, trials=3, max_steps=40)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 180
    ticks = 0
    while time.monotonic() < deadline and ticks < 4:
        time.sleep(0.5)
        if (out / "log.sqlite").is_file():
            try:
                with sqlite3.connect(out / "log.sqlite", timeout=5) as db:
                    ticks = db.execute("SELECT COUNT(*) FROM ticks").fetchone()[0]
            except sqlite3.OperationalError:
                ticks = 0
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert ticks >= 4, "the run never logged four ticks"
    log = open_log(out)
    assert log.db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    rows = log.ticks()
    assert len(rows) >= ticks and all((out / t["frame"]).is_file() for t in rows)
    assert any(e["success"] is None for e in log.episodes())  # the episode in flight never ended
    log.close()


def test_a_missing_or_foreign_log_is_refused(tmp_path):
    with pytest.raises(LogError, match="no log.sqlite"):
        open_log(tmp_path)
    (tmp_path / "log.sqlite").write_bytes(b"not a database at all" * 100)
    result = cli.invoke(app, ["log", "show", str(tmp_path)])
    assert result.exit_code == 2 and "not a correction log" in " ".join(result.output.split())


def test_a_version_1_log_gains_the_console_and_control_tables_and_a_newer_one_is_refused(tmp_path):
    old = tmp_path / "v1"
    old.mkdir()
    db = sqlite3.connect(old / "log.sqlite")
    from orchestrator.correction_log import SCHEMA

    v1_ticks = SCHEMA[SCHEMA.index("CREATE TABLE IF NOT EXISTS ticks"):SCHEMA.index("-- The operator")].replace(
        "    late INTEGER, UNIQUE", "    UNIQUE")
    db.executescript("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);"
                     "INSERT INTO meta VALUES ('schema_version', '1');" + v1_ticks)
    db.execute("INSERT INTO ticks (episode_id, tick, step, proposal, decided, decided_by, failure, latency, "
               "success_so_far, time) VALUES (1, 0, 0, 3, 3, 'instructor', 0, '{}', 0, 0.0)")
    db.commit()
    db.close()
    log = open_log(old)
    tables = {r[0] for r in log.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"runs", "episodes", "ticks", "human_actions", "control_chunks"} <= tables
    assert log.ticks()[0]["late"] is None and log.ticks()[0]["proposal"] == 3  # the old row kept, the column added
    assert log.db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0] == "2"
    log.close()
    future = tmp_path / "v9"
    CorrectionLog(future).close()
    db = sqlite3.connect(future / "log.sqlite")
    db.execute("UPDATE meta SET value='9' WHERE key='schema_version'")
    db.commit()
    db.close()
    with pytest.raises(LogError, match="schema version 9, this reader knows 2"):
        open_log(future)


def test_a_realtime_tick_records_whether_it_was_late(tmp_path):
    log = CorrectionLog(tmp_path)
    episode = log.start_episode(log.start_run({}, {}), "Lift", 0, "motion")
    for tick, late in enumerate((True, False, None)):
        log.log_tick(episode, TickRow(tick, 4 * tick, 1, 1, "instructor", False, None, None, None, None, None, None, {},
                                      None, False, late=late))
    assert [t["late"] for t in log.ticks(episode)] == [1, 0, None]
