"""`make demo`'s script end to end at a toy scale: every stage runs, the last one through the
four servers that `phoenix up` starts, and the servers are gone afterwards. Slow (minutes: it
trains a policy, an MPM and an MCM, tiny as they are), so not in the default suite."""

from __future__ import annotations

import os
import socket
import sqlite3
import subprocess
from pathlib import Path

import pytest

from phoenix.correction_data import CorrectionDataset
from phoenix.launcher import DEFAULT_PORTS
from phoenix.mllm.checkpoint import MLLMMeta

ROOT = Path(__file__).resolve().parents[1]


def _listening(port: int) -> bool:
    with socket.socket() as probe:
        return probe.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("mpm_camera", ["agentview", "robot0_eye_in_hand"])
def test_make_demo_runs_every_stage_and_ends_with_a_table_through_the_servers(tmp_path, mpm_camera):
    ports = [DEFAULT_PORTS[name] for name in ("simulator", "policy", "mpm", "mcm")]
    if any(_listening(port) for port in ports):
        pytest.skip(f"one of the servers' ports {ports} is in use")
    runs = tmp_path / "runs"
    # Three online episodes: the export holds out one (seed 200002, by its id's draw) and trains the
    # MCM on two, among which the toy rollouts' rare failures must fall (with two, the one held out
    # was the one with the only failure).
    env = {**os.environ, "DEMO_DEMOS": "4", "DEMO_POLICY_STEPS": "30", "DEMO_CORRECTION_EPISODES": "3", "DEMO_EXPERT_DEMOS": "1",
           "DEMO_DAGGER_EPISODES": "1", "DEMO_TRIALS": "1", "DEMO_MAX_STEPS": "40",
           "DEMO_CACHE": str(tmp_path / "cache"), "DEMO_RUNS": str(runs), "MUJOCO_GL": "egl", "DEMO_MPM_CAMERA": mpm_camera}
    wrist = mpm_camera == "robot0_eye_in_hand"
    # the wrist: and the MCM shown the instructions that ran, its threshold calibrated (Stack_D0's
    # default recipe); agentview: the paper's question at 0.5, set here since it is not the default
    env |= {"DEMO_MCM_HISTORY": "2", "DEMO_MCM_CALIBRATE": "1"} if wrist else {"DEMO_MCM_HISTORY": "0", "DEMO_MCM_CALIBRATE": "0"}
    # One DAgger rollout, each camera taking one of the round's two trainings.
    env["DEMO_DAGGER_TRAINING"] = "retrain" if wrist else "finetune"
    # First only the models (a new task's failure rule is measured on them), then the rest from the caches.
    models = subprocess.run(["bash", "scripts/demo.sh"], cwd=ROOT, env={**env, "DEMO_UNTIL": "models"},
                            capture_output=True, text=True, timeout=3500)
    assert models.returncode == 0, models.stdout[-3000:] + models.stderr[-3000:]
    assert "beside the MPM's training" in models.stdout  # stages 2 and 3 ran at once
    assert "stopping after the policy and the MPM" in models.stdout and "== 4/8" not in models.stdout
    side = (runs / "second_core.log").read_text()
    assert "trained to step 30" in side and "1/1 demos relabelled" in side  # the policy, then the expert demo
    done = subprocess.run(["bash", "scripts/demo.sh"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=3500)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    for cached in ("1/8 demos: cached", "2/8 policy: cached", "3/8 MPM: cached"):
        assert cached in done.stdout
    for stage in range(4, 9):
        assert f"== {stage}/8" in done.stdout
    assert ("trained again from scratch" if wrist else "fine-tuned one epoch") in done.stdout
    table = (runs / "table" / "table.md").read_text()
    for row in ("MPM alone", "Phoenix (MPM + MCM)", "oracle"):
        assert row in table
    with sqlite3.connect(runs / "table" / "log.sqlite") as log:
        methods = sorted(m for (m,) in log.execute("SELECT method FROM episodes WHERE ended IS NOT NULL"))
        ticks = log.execute("SELECT count(*) FROM ticks").fetchone()[0]
    assert methods == ["motion", "oracle", "phoenix"] and ticks >= 3  # every episode logged its ticks
    # The MCM's data holds every source: online corrections, one relabelled demo's ticks and the
    # DAgger round's Phoenix rollout, which the round's MCM learned from.
    (corrections,) = (tmp_path / "cache").glob("corrections_*_3online_1expert_*")
    records = CorrectionDataset(corrections).records()
    assert {r.source for r in records} == {"online", "expert", "phoenix"}
    assert all(not r.failure and r.proposal == r.corrected for r in records if r.source == "expert")
    assert not any(_listening(port) for port in ports), "a server outlived the script"
    (mpm,) = (tmp_path / "cache").glob("mpm_cpu_*/model")
    assert MLLMMeta.load(mpm).camera == mpm_camera  # the MPM learned from, and was shown, that camera
    first, dagger = sorted((tmp_path / "cache").glob("mcm_cpu_*/model"), key=lambda m: "phoenix" in m.parent.name)
    assert "_1phoenix_" in dagger.parent.name and dagger.parent.name.endswith("_retrain") == wrist
    for mcm in (first, dagger):
        assert MLLMMeta.load(mcm).extra.get("history", 0) == (2 if wrist else 0)
    assert first.parent.name.endswith("_history2") == wrist  # cached apart from the paper's-question MCM
    if wrist:  # both calibrated on stage 5's held-out split, or said why not (a toy split may hold no failure)
        calibrated = ["failure_threshold" in MLLMMeta.load(mcm).extra for mcm in (first, dagger)]
        assert " ".join(done.stdout.split()).count("calibrated:") == sum(calibrated)
        assert all(calibrated) or "no threshold calibrated" in done.stderr


def test_make_demo_refuses_an_unknown_dagger_training_before_any_work(tmp_path):
    env = {**os.environ, "DEMO_DAGGER_TRAINING": "twice", "DEMO_CACHE": str(tmp_path / "cache"), "DEMO_RUNS": str(tmp_path / "runs")}
    run = subprocess.run(["bash", "scripts/demo.sh"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert "DEMO_DAGGER_TRAINING must be finetune or retrain, not 'twice'" in run.stderr
    assert not (tmp_path / "cache").exists()  # nothing was started
