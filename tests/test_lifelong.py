"""Lifelong learning at tiny scale: `phoenix lifelong` runs two stages end to end on Lift with an
untrained policy and tiny MPM/MCM checkpoints (episodes cut at 8 steps, 2 evaluation trials),
keeps every stage's outputs, resumes without redoing a finished stage, labels the steps
between ticks both ways, refuses bad input with exit 2, and reloads a running MPM server;
the MPM server's reload route is checked on real `phoenix serve mpm` processes."""

from __future__ import annotations

import json
import threading

import h5py
import httpx
import numpy as np
import pytest
from conftest import RunningServer
from support.mcm import train_tiny_mcm, write_mcm_export
from support.mpm import class_image, train_tiny_mpm, write_demo_file
from support.policy_data import write_untrained_checkpoint
from typer.testing import CliRunner

from orchestrator.lifelong import tick_labels
from phoenix.annotation import annotate_actions
from phoenix.cli import app
from phoenix.imaging import encode_png
from phoenix.mllm.checkpoint import MLLMMeta

cli = CliRunner()


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("lifelong-models")
    mcm = train_tiny_mcm(root / "mcm", write_mcm_export(root / "corrections"), steps=10)
    return {"policy": write_untrained_checkpoint(root / "policy", tasks=["Lift"]), "mpm": train_tiny_mpm(root / "mpm", steps=10),
            "other_mpm": train_tiny_mpm(root / "mpm2", steps=5), "mcm": mcm, "demos": write_demo_file(root / "demos.hdf5")}


def _args(models, out, rollouts: str, *extra: str) -> list[str]:
    # keep=all: the untrained policy never succeeds, and the MPM must have something to learn from
    return ["lifelong", "--task", "Lift", "--policy", str(models["policy"]), "--mpm", str(models["mpm"]),
            "--mcm", str(models["mcm"]), "--demos", str(models["demos"]), "--rollouts", rollouts, "--out", str(out),
            "--trials", "2", "--max-steps", "8", "--train-steps", "3", "--keep", "all", "--video", "gif", *extra]


@pytest.fixture(scope="module")
def first_stage(models, tmp_path_factory):
    out = tmp_path_factory.mktemp("lifelong") / "run"
    result = cli.invoke(app, _args(models, out, "2"))
    assert result.exit_code == 0, result.output
    return out


def _samples(out, stage: int, source: str) -> dict[tuple[str, int], int]:
    """(demo, step) -> label of a stage dataset's training samples from one source file."""
    train = json.loads((out / f"stage_{stage}" / "data" / "train.json").read_text())
    return {(c["demo"].split("/")[1], c["step"]): c["motion_index"] for c in train if c["demo"].startswith(source + "/")}


def test_tick_labels_give_each_step_its_ticks_decision():
    assert tick_labels([0, 4, 8], [5, 7, 2], 10).tolist() == [5, 5, 5, 5, 7, 7, 7, 7, 2, 2]
    with pytest.raises(ValueError):
        tick_labels([4], [1], 8)


def test_two_stages_keep_everything_and_a_finished_stage_is_not_redone(models, first_stage, monkeypatch):
    from orchestrator.lifelong import _Run

    out = first_stage
    stage1 = (out / "stage_1" / "stage.json").read_text()
    rollout_file = out / "stage_1" / "rollouts" / "seed_300000.hdf5"
    written = rollout_file.stat().st_mtime_ns

    def interrupted(self, k, init_from):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:  # Ctrl-C in stage 2's training: its rollouts and data stay
        patch.setattr(_Run, "train", interrupted)
        result = cli.invoke(app, _args(models, out, "2,4"))
    assert result.exit_code == 130 and "rerun the same command" in result.output
    assert not (out / "stage_2" / "stage.json").exists() and (out / "stage_2" / "data" / "dataset.json").is_file()
    data_written = (out / "stage_2" / "data" / "dataset.json").stat().st_mtime_ns
    result = cli.invoke(app, _args(models, out, "2,4"))
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "stages run now: [2]" in text and "2 phoenix rollouts (seeds 300002..300003, 2 done before)" in text
    assert (out / "stage_2" / "data" / "dataset.json").stat().st_mtime_ns == data_written
    assert (out / "stage_1" / "stage.json").read_text() == stage1 and rollout_file.stat().st_mtime_ns == written

    record = json.loads((out / "lifelong.json").read_text())
    assert [s["stage"] for s in record["stages"]] == [0, 1, 2] and [s["rollouts"] for s in record["stages"]] == [0, 2, 4]
    ids = [s["mpm_checkpoint_id"] for s in record["stages"]]
    assert len(set(ids)) == 3 and ids[0] == MLLMMeta.load(models["mpm"]).checkpoint_id
    for k in (1, 2):
        s = record["stages"][k]
        assert s["trained"] and s["eval"]["trials"] == 2 and len(s["eval"]["results"]) == 2
        assert s["new_rollouts"] == 2 and s["seeds"] == [300000 + 2 * (k - 1), 300001 + 2 * (k - 1)]
        assert (out / f"stage_{k}" / "mpm" / "model" / "config.json").is_file()
        # mixed one demo frame per rollout frame: 8 steps x 2 rollouts per stage, stage 2 replays stage 1's
        assert s["samples"] == {"rollouts": 16 * k, "demos": 16 * k}
    # each stage starts from the one before
    assert MLLMMeta.load(out / "stage_2" / "mpm" / "model").extra["init_from"] == str(out / "stage_1" / "mpm" / "model")
    assert record["stages"][2]["learned_from_stages"] == [1, 2]
    assert (out / "lifelong.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (out / "lifelong.md").read_text()
    assert table.count("| 0/2 (0%) |") == 3 and "| 2 | 4 | 0/2 | 2 | 32 + 32 |" in table
    assert table.count("| 0 / 0 (p = 1.00) |") == 2  # paired with stage 0, seed by seed
    again = cli.invoke(app, _args(models, out, "2,4"))
    assert again.exit_code == 0 and "none (all finished before)" in again.output


def test_every_step_is_kept_rerendered_and_labelled_by_its_tick(first_stage):
    out = first_stage
    with h5py.File(out / "stage_1" / "rollouts" / "seed_300000.hdf5") as f:
        demo = f["demo"]
        assert demo.attrs["steps"] == 8 and demo["states"].shape[0] == 8 and demo["actions"].shape == (8, 7)
        steps, decided = demo["ticks/step"][()], demo["ticks/decided"][()]
        assert steps.tolist() == [0, 4] and "model_file" in demo.attrs
    with h5py.File(out / "stage_1" / "lifelong_rollouts_stage1.hdf5") as f:
        frames = f["data/demo_0/obs/agentview_image"][()]
    assert frames.shape == (8, 48, 48, 3)  # every control step, at the demos' image size
    labels = _samples(out, 1, "lifelong_rollouts_stage1")
    assert [labels[("demo_0", t)] for t in range(8)] == tick_labels(steps, decided, 8).tolist()
    assert len([key for key in labels if key[0] == "demo_1"]) == 8

    # The re-rendered first frame is the one the rollout started from.
    from orchestrator.local import LocalEnvironment

    env = LocalEnvironment("Lift", image_size=48, seed=300000)
    try:
        seen = env.reset(300000).images["agentview"]
    finally:
        env.close()
    assert np.abs(seen.astype(int) - frames[0].astype(int)).mean() < 2.0

    from orchestrator.correction_log import open_log

    log = open_log(out / "stage_1" / "rollouts")
    try:
        assert [e["seed"] for e in log.episodes()] == [300000, 300001] and len(log.ticks()) == 4
    finally:
        log.close()


def test_hindsight_labels_reuse_the_first_runs_stage_0_and_rollouts_and_reload_the_server(models, first_stage, tmp_path):
    """Another labeling of the same rollouts: stage 0 and stage 1's rollouts are the first run's,
    the steps' labels are the annotation of what was executed, and the running MPM server is
    reloaded with the stage's MPM."""
    server = RunningServer(["serve", "mpm", "--checkpoint", str(models["mpm"]), "--allow-reload"])
    try:
        out = tmp_path / "reusing"
        result = cli.invoke(app, _args(models, out, "2", "--labels", "hindsight", "--reuse-from", str(first_stage),
                                       "--mpm-url", server.url))
        assert result.exit_code == 0, result.output
        info = httpx.get(f"{server.url}/v1/info").json()["details"]
    finally:
        server.stop()
    text = " ".join(result.output.split())
    assert "the stage-0 evaluation and 2 stage-1 rollouts" in text and "(seeds 300000..300001, 2 done before)" in text
    record, theirs = (json.loads((d / "lifelong.json").read_text()) for d in (out, first_stage))
    assert record["reused"] == [{"from": str(first_stage), "stage_0": True, "rollouts": [300000, 300001]}]
    assert record["stages"][0]["eval"] == theirs["stages"][0]["eval"]
    assert record["stages"][0]["reused_from"] == str(first_stage / "stage_0")
    for s in (300000, 300001):
        name = f"stage_1/rollouts/seed_{s}.hdf5"
        assert (out / name).read_bytes() == (first_stage / name).read_bytes()
    from orchestrator.correction_log import open_log

    log = open_log(out / "stage_1" / "rollouts")
    try:
        assert [e["seed"] for e in log.episodes()] == [300000, 300001]
    finally:
        log.close()
    # the labels, and so the fine-tuning and its MPM, are this run's own: what was executed
    assert record["stages"][1]["trained"] and record["config"]["labels"] == "hindsight"
    with h5py.File(out / "stage_1" / "rollouts" / "seed_300001.hdf5") as f:
        actions = f["demo/actions"][()]
    labels = _samples(out, 1, "lifelong_rollouts_stage1")
    assert [labels[("demo_1", t)] for t in range(8)] == annotate_actions(actions, 0.3, 4).tolist()
    assert labels != _samples(first_stage, 1, "lifelong_rollouts_stage1")
    stage = record["stages"][1]
    assert stage["reload"]["answer"]["checkpoint_id"] == stage["mpm_checkpoint_id"] == info["checkpoint_id"]
    assert record["reloads"] == [stage["reload"]] and info["reloads"] == 1

    def refused(args, *needles):
        result = cli.invoke(app, args)
        text = " ".join(result.output.split())
        assert result.exit_code == 2 and all(n in text for n in needles), result.output

    other = tmp_path / "other"
    refused(_args(models, other, "2", "--trials", "3", "--reuse-from", str(first_stage)),
            "--reuse-from", "its stage 0 is not this run's", "trials: 2 there, 3 here", "who rolls out")
    refused(_args(models, other, "2", "--reuse-from", str(tmp_path)), "--reuse-from", "not a lifelong run")
    refused(_args(models, first_stage, "2", "--reuse-from", str(first_stage)), "that is --out itself")
    assert not other.exists()  # refused before anything was written


def _without_mcm(args: list[str]) -> list[str]:
    i = args.index("--mcm")
    return args[:i] + args[i + 2:]


def test_motion_rollouts_are_the_mpm_alone_the_self_training_control(models, first_stage, tmp_path):
    """--rollout-method motion: the same stages on the MPM's own rollouts (no MCM), so what the
    MCM's corrections add can be measured. Who rolls out is not a fine-tuning setting: from a
    Phoenix run it reuses the stage-0 evaluation, never the rollouts."""
    from orchestrator.correction_log import open_log

    out = tmp_path / "motion"
    result = cli.invoke(app, _without_mcm(_args(models, out, "1", "--rollout-method", "motion",
                                                "--reuse-from", str(first_stage))))
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert f"reused from {first_stage}: the stage-0 evaluation" in text and "stage-1 rollouts" not in text
    assert "1 motion rollouts (seeds 300000..300000, 0 done before)" in text and "`motion` rollouts from seed 300000" in text
    record = json.loads((out / "lifelong.json").read_text())
    assert record["config"]["rollout_method"] == "motion" and record["config"]["mcm"] is None
    assert record["reused"][0]["stage_0"] and record["reused"][0]["rollouts"] == []
    assert record["stages"][1]["trained"] and record["stages"][1]["rollout_successes"] == 0
    log = open_log(out / "stage_1" / "rollouts")
    try:
        assert [(e["seed"], e["method"]) for e in log.episodes()] == [(300000, "motion")]
    finally:
        log.close()
    with h5py.File(out / "stage_1" / "rollouts" / "seed_300000.hdf5") as f:
        assert f["demo"].attrs["corrections"] == 0 and f["demo"].attrs["mcm_checkpoint_id"] == ""

    def refused(args, *needles):
        result = cli.invoke(app, args)
        text = " ".join(result.output.split())
        assert result.exit_code == 2 and all(n in text for n in needles), result.output

    other = tmp_path / "other"
    refused(_args(models, other, "1", "--rollout-method", "motion"), "--rollout-method motion runs the MPM alone")
    refused(_args(models, other, "1", "--rollout-method", "corrector"), "--rollout-method corrector runs the MPM with the scripted")
    refused(_without_mcm(_args(models, other, "1")), "--mcm: Phoenix rollouts need the MCM")
    refused(_args(models, other, "1", "--rollout-method", "human"), "--rollout-method 'human'")
    assert not other.exists()


def test_corrector_rollouts_are_corrected_by_the_scripted_corrector_under_the_frozen_rule(models, first_stage, tmp_path):
    """--rollout-method corrector: a perfect MCM, the privileged scripted corrector, checks every
    proposal under the frozen rule of the task and the MPM's camera; its fixes are the decided
    instructions the tick labels teach."""
    from orchestrator.correction_log import open_log
    from orchestrator.local import checkpoint_camera
    from services.simulator.correction import frozen_rule

    def rollouts(out):
        log = open_log(out / "stage_1" / "rollouts")
        try:
            [run] = log.runs()
            assert [e["method"] for e in log.episodes()] == ["corrector", "corrector"]
            return run["config"]["rule"], log.ticks()
        finally:
            log.close()

    out = tmp_path / "corrector"
    result = cli.invoke(app, _without_mcm(_args(models, out, "2", "--rollout-method", "corrector",
                                                "--reuse-from", str(first_stage))))
    assert result.exit_code == 0, result.output
    assert "2 corrector rollouts (seeds 300000..300001" in " ".join(result.output.split())
    record = json.loads((out / "lifelong.json").read_text())
    assert record["config"]["rollout_method"] == "corrector" and record["stages"][1]["trained"]
    assert "`corrector` rollouts (rule: the frozen rule" in (out / "lifelong.md").read_text()
    rule, ticks = rollouts(out)
    assert rule == frozen_rule("Lift", checkpoint_camera(models["mpm"]) or "agentview")
    # every tick was judged at the privileged state (the expert's phase is the scripted corrector's)
    assert ticks and all(t["phase"] for t in ticks)
    assert all((t["decided_by"] == "corrector") == bool(t["failure"]) for t in ticks)
    for seed in (300000, 300001):
        with h5py.File(out / "stage_1" / "rollouts" / f"seed_{seed}.hdf5") as f:
            failure, proposal, decided = (f["demo"]["ticks"][k][()] for k in ("failure", "proposal", "decided"))
            assert f["demo"].attrs["corrections"] == int((decided != proposal).sum())
            assert (decided[~failure] == proposal[~failure]).all()  # no failure: the MPM's own instruction runs

    # --correct-kinds all: every disagreement with the oracle is corrected, so every tick runs the oracle's
    every = tmp_path / "every"
    result = cli.invoke(app, _without_mcm(_args(models, every, "2", "--rollout-method", "corrector", "--correct-kinds",
                                                "all", "--reuse-from", str(out))))
    assert result.exit_code == 0, result.output
    assert "the stage-0 evaluation" in result.output and "`corrector` rollouts (rule: all)" in (every / "lifelong.md").read_text()
    rule, ticks = rollouts(every)
    assert rule == "all" and all(t["failure"] == (t["disagreement"] is not None) for t in ticks)
    for args, needle in ((_args(models, tmp_path / "refused", "2", "--correct-kinds", "all"),
                          "for --rollout-method corrector only"),
                         (_without_mcm(_args(models, tmp_path / "refused", "2", "--rollout-method", "corrector",
                                             "--correct-kinds", "nonsense")), "--correct-kinds: unknown")):
        result = cli.invoke(app, args)
        assert result.exit_code == 2 and needle in " ".join(result.output.split()), result.output
    assert not (tmp_path / "refused").exists()


def test_compare_puts_runs_side_by_side_paired_by_seed_and_refuses_other_evaluations(first_stage, tmp_path):
    """`phoenix lifelong-compare`: one table and one plot of several runs' stages; the second run
    here is the first's record with two evaluation outcomes of its stage 1 flipped to successes."""
    record = json.loads((first_stage / "lifelong.json").read_text())
    record["stages"] = record["stages"][:2]  # stages 0 and 1 (other tests add stages to the shared run)
    (tmp_path / "first").mkdir()
    (tmp_path / "first" / "lifelong.json").write_text(json.dumps(record))
    first_stage = tmp_path / "first"
    other = json.loads(json.dumps(record))
    other["config"].update(rollout_method="corrector", correct_kinds="all")
    results = other["stages"][1]["eval"]["results"]
    for r in results:
        r["success"] = True
    other["stages"][1]["eval"].update(successes=len(results), rate=1.0, low=0.34, high=1.0)
    (tmp_path / "better").mkdir()
    (tmp_path / "better" / "lifelong.json").write_text(json.dumps(other))

    result = cli.invoke(app, ["lifelong-compare", str(first_stage), str(tmp_path / "better"), "--out", str(tmp_path / "cmp"),
                              "--names", "phoenix,corrector"])
    assert result.exit_code == 0, result.output
    table = (tmp_path / "cmp" / "compare.md").read_text()
    assert "| phoenix | phoenix rollouts, tick labels | 0/2 = 0% (0%-66%) | 0/2 = 0% (0%-66%) | +0 points | 0 / 0 (p = 1.00) |" in table
    assert "| corrector | corrector (all) rollouts, tick labels | 0/2 = 0% (0%-66%) | 2/2 = 100% (34%-100%) | +100 points |" in table
    assert "| corrector against phoenix | 2 / 0 (p = 0.50) |" in table
    assert (tmp_path / "cmp" / "compare.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    other["config"]["trials"] = 3
    (tmp_path / "better" / "lifelong.json").write_text(json.dumps(other))
    for args, needle in (([str(first_stage), str(tmp_path / "better")], "trials 3, but"),
                         ([str(first_stage), str(tmp_path)], "not a lifelong run"),
                         ([str(first_stage), "--names", "a,b"], "2 names for 1 runs")):
        result = cli.invoke(app, ["lifelong-compare", *args, "--out", str(tmp_path / "refused")])
        assert result.exit_code == 2 and needle in " ".join(result.output.split()), result.output


def test_the_demos_labels_are_a_fine_tuning_setting_and_the_rest_of_the_run_is_not(tmp_path):
    from orchestrator.lifelong import FINE_TUNING_ONLY, LifelongConfig, differences

    base = LifelongConfig(task="Lift", policy=tmp_path / "p", mpm=tmp_path / "m", mcm=tmp_path / "c",
                          demos=tmp_path / "d.hdf5", rollouts=(10,), out=tmp_path / "run")
    theirs = base.recorded()
    relabelled = LifelongConfig(**{**vars(base), "demo_labels": "motion_index_oracle", "labels": "oracle"})
    # the demos' labels change only what the MPM fine-tunes on: stage 0 and the rollouts stay the same
    assert differences(theirs, relabelled, FINE_TUNING_ONLY) == []
    other_mcm = LifelongConfig(**{**vars(base), "mcm": tmp_path / "other"})
    assert [d[0] for d in differences(theirs, other_mcm, FINE_TUNING_ONLY)] == ["mcm"]


def test_init_base_fine_tunes_every_stage_from_the_starting_mpm(models, first_stage, tmp_path):
    from phoenix.mllm.checkpoint import resolve_model_dir

    out = tmp_path / "from_base"
    result = cli.invoke(app, _args(models, out, "2,4", "--init", "base", "--reuse-from", str(first_stage)))
    assert result.exit_code == 0, result.output
    record = json.loads((out / "lifelong.json").read_text())
    assert record["config"]["init"] == "base" and record["stages"][2]["learned_from_stages"] == [1, 2]
    start = str(resolve_model_dir(models["mpm"]))
    for k in (1, 2):  # stage 2 too: not stage 1's MPM
        assert MLLMMeta.load(out / f"stage_{k}" / "mpm" / "model").extra["init_from"] == start
    bad = cli.invoke(app, _args(models, tmp_path / "bad", "2", "--init", "last"))
    assert bad.exit_code == 2 and "--init 'last'" in " ".join(bad.output.split())


def test_a_recorded_rollouts_oracle_labels_are_what_the_live_oracle_said(models, tmp_path):
    """The stored states and the replayed gripper ramp are enough: relabelling a rollout the oracle
    instructed gives, at every tick, the instruction the live oracle gave there."""
    from orchestrator.lifelong import oracle_label_rollouts, recording, write_rollout
    from orchestrator.local import LocalEnvironment, LocalPolicyActor, oracle_instructor
    from orchestrator.rollout import run_episode
    from phoenix.annotation import DEFAULT_THRESHOLD, DEFAULT_WINDOW
    from services.policy.inference import PolicyRunner
    from services.simulator.oracle import ORACLE_KEY

    runner = PolicyRunner.from_checkpoint(models["policy"])
    env = LocalEnvironment("Lift", cameras=(runner.config.image_key.removesuffix("_image"),),
                           image_size=runner.config.image_size, seed=300000)
    steps_of, oracle = recording(env), oracle_instructor(env, "Lift", DEFAULT_THRESHOLD)
    try:
        episode = run_episode(env, oracle, LocalPolicyActor(runner), 300000, max_steps=24, render="needed")
        path = tmp_path / "seed_300000.hdf5"
        write_rollout(path, episode, steps_of, DEFAULT_THRESHOLD, {"seed": 300000})
    finally:
        oracle.close()
        env.close()
    assert oracle_label_rollouts([path], "Lift", DEFAULT_THRESHOLD, DEFAULT_WINDOW, progress=False) == 1
    with h5py.File(path) as f:
        relabelled, ticks = f[f"demo/{ORACLE_KEY}"][()], f["demo/ticks/step"][()]
        live = f["demo/ticks/decided"][()]
    assert len(ticks) == 6 and relabelled[ticks].tolist() == live.tolist()


def test_oracle_labels_are_the_experts_look_ahead_from_each_stored_state(models, first_stage, tmp_path):
    """--labels oracle: the kept rollouts (copied here from the first run) gain the oracle's label
    of every step before the stage trains on them; the run they came from is not touched."""
    from services.simulator.oracle import ORACLE_KEY, LookaheadOracle

    out = tmp_path / "oracle"
    result = cli.invoke(app, _args(models, out, "2", "--labels", "oracle", "--reuse-from", str(first_stage)))
    assert result.exit_code == 0, result.output
    assert "the oracle's labels for the 2 kept rollouts" in " ".join(result.output.split())
    name = "stage_1/rollouts/seed_300001.hdf5"
    with h5py.File(out / name) as f, h5py.File(first_stage / name) as g:
        assert ORACLE_KEY not in g["demo"] and np.array_equal(f["demo/states"][()], g["demo/states"][()])
        labels, first_state = f[f"demo/{ORACLE_KEY}"][()], f["demo/states"][0]
        model = str(f["demo"].attrs["model_file"])
    oracle = LookaheadOracle("Lift", model_xml=model)
    try:
        assert labels[0] == oracle.instruction(first_state)  # the reset state: no gripper command yet
    finally:
        oracle.close()
    trained = _samples(out, 1, "lifelong_rollouts_stage1")
    assert [trained[("demo_1", t)] for t in range(8)] == labels.tolist()


def test_fine_tuning_runs_at_a_tenth_of_the_presets_rate_and_older_runs_resume_at_theirs(first_stage, models, tmp_path):
    from phoenix.mllm.checkpoint import resolve_model_dir
    from phoenix.mllm.presets import get_preset

    record = json.loads((first_stage / "lifelong.json").read_text())
    assert record["config"]["lr_scale"] == 0.1 and record["config"]["lr"] is None
    preset = get_preset(MLLMMeta.load(resolve_model_dir(models["mpm"])).preset)
    trained = json.loads((first_stage / "stage_1" / "mpm" / "train_log.json").read_text())["preset"]
    assert trained["lr"] == pytest.approx(preset.lr * 0.1)
    # A run recorded before the scale existed fine-tuned at the preset's rate: it resumes only at it.
    old = tmp_path / "old"
    old.mkdir()
    del record["config"]["lr_scale"]
    (old / "lifelong.json").write_text(json.dumps(record))
    refused = cli.invoke(app, _args(models, old, "2"))
    assert refused.exit_code == 2 and "lr_scale: 1.0 -> 0.1" in " ".join(refused.output.split())
    resumed = cli.invoke(app, _args(models, old, "2", "--lr-scale", "1.0"))
    assert resumed.exit_code == 0 and "none (all finished before)" in resumed.output, resumed.output


def test_bad_input_exits_2_with_the_reason(models, first_stage, tmp_path, monkeypatch):
    def refused(args, *needles):
        result = cli.invoke(app, args)
        text = " ".join(result.output.split())
        assert result.exit_code == 2 and all(n in text for n in needles), result.output

    fresh = tmp_path / "fresh"
    refused(_args(models, fresh, "3,2"), "--rollouts 3,2", "increasing")
    refused(_args(models, fresh, "ten"), "comma-separated whole numbers")
    refused(_args(models, fresh, "2", "--mix", "-1"), "--mix")
    refused(_args(models, fresh, "2", "--labels", "bogus"), "--labels", "tick, hindsight, oracle")
    refused(_args(models, fresh, "2", "--rollout-seed", "100001"), "overlap the evaluation")
    refused([a if a != "Lift" else "Lifting" for a in _args(models, fresh, "2")], "--task 'Lifting'")
    refused(_args(models, fresh, "2", "--mcm", str(models["mpm"])), "--mcm", "not an MCM")
    refused([a if a != str(models["policy"]) else str(tmp_path) for a in _args(models, fresh, "2")], "--policy", "not found")
    refused(_args(models, fresh, "2", "--mpm-token-env", "PHOENIX_NO_SUCH_VARIABLE"), "--mpm-token-env")
    not_a_run = tmp_path / "busy"
    not_a_run.mkdir()
    (not_a_run / "notes.txt").write_text("mine")
    refused(_args(models, not_a_run, "2"), "not a lifelong run")
    refused(_args(models, first_stage, "2", "--mix", "0.5"), "other settings", "mix: 1.0 -> 0.5")
    refused(_args(models, first_stage, "3"), "must begin with them")
    stack = [a if a != "Lift" else "Stack_D0" for a in _args(models, fresh, "2")]
    refused(stack, "demonstrations of 'Lift'")
    assert not fresh.exists()  # refused before anything was written


def test_the_mpm_server_reloads_only_when_allowed_and_swaps_between_requests(models, monkeypatch):
    from fastapi.testclient import TestClient

    from services.mpm.server import MPMServerConfig, create_app

    new_id = MLLMMeta.load(models["other_mpm"]).checkpoint_id
    # neither a token nor --allow-reload: refused (in process; the real server comes next)
    with TestClient(create_app(MPMServerConfig(checkpoint=models["mpm"]))) as closed:
        r = closed.post("/v1/admin/reload", json={"checkpoint": str(models["other_mpm"])})
        assert r.status_code == 403 and "--allow-reload" in r.json()["detail"]

    from phoenix.client import ServiceClientError
    from services.mpm.client import MPMClient

    monkeypatch.setenv("PHOENIX_TEST_MPM_TOKEN", "lifelong-secret")
    server = RunningServer(["serve", "mpm", "--checkpoint", str(models["mpm"]), "--auth-token-env", "PHOENIX_TEST_MPM_TOKEN"])
    headers = {"Authorization": "Bearer lifelong-secret"}
    answers: list[int] = []
    stop = threading.Event()

    def ask() -> None:  # motion requests all through the reload: each must be answered
        body = {"image": encode_png(class_image(1)), "task": "lift the red cube"}
        while not stop.is_set():
            answers.append(httpx.post(f"{server.url}/v1/motion", json=body, headers=headers, timeout=60).status_code)

    try:
        with pytest.raises(ServiceClientError) as refused:
            MPMClient(server.url).reload(models["other_mpm"])
        assert refused.value.status == 401
        client = MPMClient(server.url, api_key="lifelong-secret")
        with pytest.raises(ServiceClientError) as bad:
            client.reload(models["mcm"])
        assert bad.value.status == 422 and bad.value.field == "body.checkpoint" and "not an MPM" in bad.value.detail
        with pytest.raises(ServiceClientError) as missing:
            client.reload(models["mpm"].parent / "nowhere")
        assert missing.value.status == 422 and missing.value.field == "body.checkpoint"
        asker = threading.Thread(target=ask)
        asker.start()
        answer = client.reload(models["other_mpm"])
        stop.set()
        asker.join()
        assert answer.checkpoint_id == new_id and answer.previous_checkpoint_id == MLLMMeta.load(models["mpm"]).checkpoint_id
        assert answer.reloads == 1 and answer.trained_steps == 5 and answer.load_ms > 0
        details = client.info()["details"]
        assert details["checkpoint_id"] == new_id and details["checkpoint"] == str(models["other_mpm"]) and details["reloads"] == 1
        assert answers and set(answers) == {200}
        client.close()
    finally:
        stop.set()
        server.stop()


@pytest.mark.slow
def test_workers_give_the_same_rollouts_and_split_the_evaluation(models, first_stage, tmp_path):
    out = tmp_path / "workers"
    result = cli.invoke(app, _args(models, out, "2", "--workers", "2"))
    assert result.exit_code == 0, result.output
    for seed in (300000, 300001):
        with h5py.File(out / "stage_1" / "rollouts" / f"seed_{seed}.hdf5") as f, \
                h5py.File(first_stage / "stage_1" / "rollouts" / f"seed_{seed}.hdf5") as g:
            assert np.array_equal(f["demo/states"][()], g["demo/states"][()])
    record = json.loads((out / "lifelong.json").read_text())
    assert record["config"]["workers"] == 2
    for stage in record["stages"]:
        assert [r["seed"] for r in stage["eval"]["results"]] == [100000, 100001] and len(stage["eval"]["csv"]) == 2
