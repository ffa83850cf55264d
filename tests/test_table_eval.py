"""`phoenix eval table`: Algorithm 1 over the four servers, tasks x methods, episodes in parallel
worker threads, every tick logged, an interrupted evaluation resumed from the log."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from orchestrator.correction_log import open_log
from orchestrator.table_eval import Servers
from phoenix.cli import app

cli = CliRunner()


def _table(servers, out, trials):
    args = ["eval", "table", "--tasks", "Lift", "--methods", "motion,phoenix,oracle", "--trials", str(trials),
            "--max-steps", "8", "--workers", "2", "--out", str(out)]
    for name, url in servers.items():
        args += [f"--{name}", url]
    return cli.invoke(app, args, env={"COLUMNS": "200"})


def test_the_table_runs_every_method_through_the_servers_and_resumes(servers, tmp_path):
    out = tmp_path / "run"
    result = _table(servers, out, 2)
    assert result.exit_code == 0, result.output
    table = (out / "table.md").read_text()
    assert "Phoenix (MPM + MCM)" in table and "n=2" in table and (out / "table.png").is_file()
    log = open_log(out)
    episodes = log.episodes()
    assert sorted((e["method"], e["seed"]) for e in episodes) == sorted(
        (m, s) for m in ("motion", "phoenix", "oracle") for s in (100_000, 100_001))
    ticks = log.ticks()
    # A short episode means one ended early: say how (it flaked once as 11 ticks under load).
    assert len(ticks) == 6 * 2, [(e["method"], e["seed"], e["steps"], e["reason"]) for e in episodes]
    assert all(t["frame"] for t in ticks)
    # Cut at 8 steps, every episode failed; the privileged simulator says in which expert phase.
    assert all(e["end_phase"] for e in episodes if not e["success"]), episodes
    phoenix = [t for t in ticks if "corrector" in t["latency"]]
    assert len(phoenix) == 4  # only the phoenix episodes ask the MCM
    (run,) = log.runs()  # every server's /v1/info: checkpoints, and the threshold the MCM applied
    assert run["servers"]["mpm"]["checkpoint_id"] and run["servers"]["policy"]["checkpoint_id"]
    assert run["servers"]["mcm"]["info"]["details"]["failure_threshold"] == 0.5
    log.close()
    again = _table(servers, out, 3)  # one more seed: only three new episodes run
    assert again.exit_code == 0, again.output
    log = open_log(out)
    assert len(log.episodes()) == 9 and "n=3" in (out / "table.md").read_text()
    log.close()


def test_addresses_come_from_flags_environment_or_a_file(tmp_path, monkeypatch):
    config = tmp_path / "servers.json"
    config.write_text('{"simulator": "http://sim:1", "mpm": "http://mpm:2"}')
    monkeypatch.setenv("PHOENIX_MPM_URL", "http://env-mpm:3")
    resolved = Servers.resolve(config, policy="http://flag-policy:4")
    assert (resolved.simulator, resolved.mpm, resolved.policy) == ("http://sim:1", "http://env-mpm:3", "http://flag-policy:4")
    config.write_text('{"simulatr": "x"}')
    with pytest.raises(ValueError, match="unknown key"):
        Servers.resolve(config)
    result = cli.invoke(app, ["eval", "table", "--tasks", "Lift", "--methods", "motion,magic"])
    assert result.exit_code == 2 and "--methods" in result.output
