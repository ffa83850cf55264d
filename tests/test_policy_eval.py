"""Oracle-instruction evaluation: the look-ahead oracle, the eval command's outputs and errors.

A trained policy's success rates are measured by benchmarks/policy_success.py (slow); here
the checkpoint is untrained and episodes are cut short, to test the machinery.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest
from PIL import Image
from support.policy_data import write_untrained_checkpoint
from typer.testing import CliRunner

from orchestrator.evaluation import paired_outcomes, sign_test, wilson_interval
from orchestrator.following import follows
from phoenix.annotation import annotate_actions
from phoenix.cli import app
from services.simulator.oracle import LookaheadOracle

cli = CliRunner()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_untrained_checkpoint(tmp_path_factory.mktemp("eval_ckpt"), panda_proprio=False)


def test_oracle_look_ahead_matches_the_experts_real_next_four_actions():
    """Along a real expert episode, the oracle's instruction at each tick (computed in the
    shadow env from the state and the gripper's command alone) agrees with the annotation of what
    the expert then did."""
    from services.simulator.environment import TaskEnv
    from services.simulator.experts import make_expert

    env = TaskEnv("Lift", cameras=())
    oracle = LookaheadOracle("Lift", env.model_xml())
    expert = make_expert("Lift")
    try:
        env.reset(3)
        states, commands, actions, done = [], [], [], False
        while not done:
            states.append(env.sim_state())
            commands.append(env.gripper_command())
            action = expert.act(env.privileged())
            actions.append(action)
            _, _, done, success = env.step(action)
        assert success
        truth = annotate_actions(np.asarray(actions))[::4]
        predicted = [oracle.instruction(states[t], commands[t]) for t in range(0, len(states), 4)]
        agree = np.mean(np.asarray(predicted) == truth)
        assert agree >= 0.85, (predicted, truth.tolist())
        assert len(set(truth.tolist())) >= 3  # the episode has several different instructions
    finally:
        env.close()
        oracle.close()


def test_wilson_interval_known_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    low, high = wilson_interval(45, 50)
    assert low == pytest.approx(0.7864, abs=1e-3) and high == pytest.approx(0.9565, abs=1e-3)


def test_paired_outcomes_and_the_sign_test():
    before = {1: True, 2: False, 3: False, 4: True, 9: True}
    after = {1: False, 2: True, 3: False, 4: True, 5: True}  # seeds 5 and 9 ran in one row only
    assert paired_outcomes(before, after) == (1, 1)
    # exact binomial values: 10 won and 4 lost is P(X <= 4 | 14, 1/2) doubled = 2 * 1471 / 16384
    assert sign_test(10, 4) == pytest.approx(2 * 1471 / 16384)
    assert sign_test(4, 10) == sign_test(10, 4)
    assert sign_test(0, 0) == 1.0 and sign_test(3, 3) == 1.0
    assert sign_test(6, 0) == pytest.approx(2 / 64)
    # the table cell: a small p keeps its digits instead of printing 0.00
    from orchestrator.evaluation import paired_cell

    assert paired_cell(10, 4) == "10 / 4 (p = 0.18)" and paired_cell(23, 2) == "23 / 2 (p = 1.9e-05)"


def test_follows_checks_direction_and_dominant_axis():
    assert follows("upward", np.array([0.001, -0.002, 0.02]))
    assert not follows("upward", np.array([0.001, 0.0, -0.02]))
    assert not follows("left", np.array([0.0, -0.005, 0.02]))  # moved left, but mostly up
    assert follows("left", np.array([0.0, -0.02, 0.005]))


def test_eval_command_writes_csv_and_a_video(tmp_path, checkpoint):
    out = tmp_path / "eval"
    result = cli.invoke(
        app,
        ["eval", "policy", "--checkpoint", str(checkpoint), "--task", "Lift", "--trials", "2", "--max-steps", "8",
         "--out", str(out), "--video", "gif", "--threads", "1"],
    )
    assert result.exit_code == 0, result.output
    assert "Lift: oracle-instruction success 0/2 = 0% (95% CI 0%-66%)" in result.output
    rows = list(csv.DictReader((out / "Lift_oracle_trials.csv").open()))
    assert [r["seed"] for r in rows] == ["100000", "100001"]
    assert all(r["success"] == "False" and r["steps"] == "8" and r["ticks"] == "2" for r in rows)
    assert all(len(r["instructions"].split()) == 2 for r in rows)
    videos = sorted(p.name for p in out.glob("*.gif"))
    assert videos == ["Lift_oracle_failure_seed100000.gif"] and "failure video" in result.output
    from PIL import Image

    with Image.open(out / videos[0]) as gif:
        assert gif.n_frames == 9 and gif.size[0] == 84 * 3


def test_eval_runs_a_variant_and_names_its_files_by_it(tmp_path, checkpoint):
    out = tmp_path / "eval_color"
    result = cli.invoke(
        app,
        ["eval", "policy", "--checkpoint", str(checkpoint), "--task", "Stack_D0", "--variant", "color", "--trials", "1",
         "--max-steps", "4", "--out", str(out), "--video", "gif"],
    )
    assert result.exit_code == 0, result.output
    assert "Stack_D0-color: oracle-instruction success 0/1" in result.output
    assert (out / "Stack_D0-color_oracle_trials.csv").is_file()
    with Image.open(next(out.glob("Stack_D0-color_oracle_failure_*.gif"))) as gif:
        gif.seek(0)
        frame = np.asarray(gif.convert("RGB"))
    # The colour variant really is what ran: the scene shows a blue cube and no red one.
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    blue, red = (b > r + 40) & (b > g + 20), (r > b + 50) & (r > g + 50)
    assert blue.sum() > 50 and red.sum() == 0


def test_eval_with_mpm_instructions_asks_the_mpm_every_tick(tmp_path, checkpoint):
    from support.mpm import shared_tiny_checkpoint

    out = tmp_path / "eval_mpm"
    result = cli.invoke(
        app,
        ["eval", "policy", "--checkpoint", str(checkpoint), "--task", "Lift", "--trials", "1", "--max-steps", "12",
         "--out", str(out), "--video", "gif", "--instructions", "mpm", "--mpm", str(shared_tiny_checkpoint())],
    )
    assert result.exit_code == 0, result.output
    assert "Lift: MPM-instruction success 0/1" in result.output
    rows = list(csv.DictReader((out / "Lift_mpm_trials.csv").open()))
    ticks = [int(i) for i in rows[0]["instructions"].split()]
    assert len(ticks) == 3  # one MPM call per 4-step tick
    # The first tick's instruction is the MPM's answer for the trial's first frame.
    from phoenix.mllm.checkpoint import load_mllm
    from phoenix.mllm.motion import predict_motion
    from services.simulator.environment import TaskEnv

    env = TaskEnv("Lift", cameras=("agentview",), image_size=84)
    try:
        first = env.reset(int(rows[0]["seed"])).images["agentview"]
    finally:
        env.close()
    assert ticks[0] == predict_motion(load_mllm(shared_tiny_checkpoint()), first, "lift the red cube").index


def test_eval_with_the_scripted_corrector_records_every_verdict(tmp_path, checkpoint):
    from support.mpm import shared_tiny_checkpoint

    out = tmp_path / "eval_corrected"
    result = cli.invoke(
        app,
        ["eval", "policy", "--checkpoint", str(checkpoint), "--task", "Lift", "--trials", "1", "--max-steps", "16",
         "--out", str(out), "--video", "gif", "--instructions", "mpm", "--mpm", str(shared_tiny_checkpoint()),
         "--corrector", "scripted"],
    )
    assert result.exit_code == 0, result.output
    assert "Lift: MPM+scripted-all-instruction success 0/1" in result.output and "corrections per episode" in result.output
    trial = next(csv.DictReader((out / "Lift_mpm+scripted-all_trials.csv").open()))
    ticks = list(csv.DictReader((out / "Lift_mpm+scripted-all_ticks.csv").open()))
    assert len(ticks) == 4 and trial["end_phase"]  # a failed episode says the phase it ended in
    for row in ticks:
        # every disagreement is a failure under rule 'all', replaced by the oracle's instruction
        assert (row["failure"] == "1") == bool(row["disagreement"]) == (row["decided"] != row["proposal"])
        assert row["phase"] and (row["failure_type"] != "") == (row["failure"] == "1")
    assert int(trial["corrections"]) == sum(r["failure"] == "1" for r in ticks)
    assert trial["instructions"].split() == [r["decided"] for r in ticks]


@pytest.mark.parametrize(
    "args,message",
    [
        (["--task", "Nope"], "unknown task 'Nope'"),
        (["--task", "Lift", "--video", "avi"], "--video"),
        (["--task", "Lift", "--sampler", "euler"], "--sampler"),
        (["--task", "Lift", "--steps", "500"], "--steps"),
        (["--task", "Lift", "--instructions", "mpm"], "--instructions mpm needs --mpm"),
        (["--task", "Lift", "--variant", "color"], "--variant: task 'Lift' has no variant 'color'"),
        (["--task", "Lift", "--instructions", "human"], "--instructions"),
        (["--task", "Lift", "--corrector", "mcm"], "--corrector"),
        (["--task", "Lift", "--corrector", "scripted", "--correct-kinds", "sideways"], "--correct-kinds"),
        (["--task", "Lift", "--instructions", "mpm", "--mpm", "/nonexistent"], "--mpm"),
    ],
)
def test_eval_bad_options_exit_2(checkpoint, args, message):
    result = cli.invoke(app, ["eval", "policy", "--checkpoint", str(checkpoint), "--trials", "1", *args])
    assert result.exit_code == 2 and message in result.output, result.output


def test_eval_missing_checkpoint_exits_2(tmp_path):
    result = cli.invoke(app, ["eval", "policy", "--checkpoint", str(tmp_path / "none"), "--task", "Lift"])
    assert result.exit_code == 2 and "not a directory" in result.output



@pytest.mark.parametrize("broken", ["--mpm", "--mcm"])
def test_eval_names_the_checkpoint_that_cannot_be_loaded(checkpoint, tmp_path, broken):
    from support.mcm import train_tiny_mcm, write_mcm_export
    from support.mpm import shared_tiny_checkpoint

    empty = tmp_path / "empty"
    empty.mkdir()
    good = {"--mpm": shared_tiny_checkpoint(), "--mcm": train_tiny_mcm(tmp_path / "mcm", write_mcm_export(tmp_path / "data"), steps=2)}
    paths = {**good, broken: empty}
    result = cli.invoke(app, ["eval", "policy", "--checkpoint", str(checkpoint), "--trials", "1", "--task", "Lift",
                              "--instructions", "phoenix", *[str(x) for kv in paths.items() for x in kv],
                              "--out", str(tmp_path / "out")])
    other = "--mcm" if broken == "--mpm" else "--mpm"
    assert result.exit_code == 2, result.output
    assert f"{broken}:" in result.output and f"{other}:" not in result.output, result.output


def test_eval_workers_merge_into_the_run_one_process_gives(tmp_path, checkpoint):
    """`--workers 2`: two processes over shares of the seeds, each building the simulator from the
    run's first seed, merged into the files one process writes (same trials, same ticks); a rerun
    keeps the finished parts."""
    common = ["eval", "policy", "--checkpoint", str(checkpoint), "--task", "Lift", "--trials", "3", "--max-steps", "8",
              "--video", "gif", "--threads", "1", "--corrector", "scripted"]
    one = cli.invoke(app, [*common, "--out", str(tmp_path / "one")])
    assert one.exit_code == 0, one.output
    two = cli.invoke(app, [*common, "--out", str(tmp_path / "two"), "--workers", "2"])
    assert two.exit_code == 0, two.output
    said = " ".join(two.output.split())
    assert "seeds 100000-100001" in said and "seeds 100002-100002" in said

    def rows(run: str, name: str) -> list[dict]:
        found = list(csv.DictReader((tmp_path / run / name).open()))
        return [{k: v for k, v in r.items() if k != "seconds"} for r in found]

    trials, ticks = "Lift_oracle+scripted-all_trials.csv", "Lift_oracle+scripted-all_ticks.csv"
    assert rows("two", trials) == rows("one", trials) and [r["trial"] for r in rows("two", trials)] == ["0", "1", "2"]
    assert rows("two", ticks) == rows("one", ticks) and len(rows("two", ticks)) == 6
    assert "success 0/3 = 0% (95% CI 0%-56%)" in said and "success 0/3 = 0% (95% CI 0%-56%)" in " ".join(one.output.split())
    assert sorted(p.name for p in (tmp_path / "two").glob("*.gif")) == sorted(p.name for p in (tmp_path / "one").glob("*.gif"))
    # One correction log in OUT with every part's episodes, its frames left in the parts.
    from orchestrator.correction_log import open_log

    log = open_log(tmp_path / "two")
    try:
        assert [e["seed"] for e in log.episodes()] == [100000, 100001, 100002] and len(log.runs()) == 2
        frames = [t["frame"] for t in log.ticks()]
        assert len(frames) == 6 and all(f.startswith("parts/") and (tmp_path / "two" / f).is_file() for f in frames)
    finally:
        log.close()
    table = cli.invoke(app, ["eval", "compare", f"one={tmp_path / 'one'}", f"two={tmp_path / 'two'}", "--against", "one",
                             "--out", str(tmp_path / "table")])
    assert table.exit_code == 0 and "0 / 0" in table.output, table.output
    # A directory a single process wrote is not merged over.
    refused = cli.invoke(app, [*common, "--out", str(tmp_path / "one"), "--workers", "2"])
    assert refused.exit_code == 2 and "--workers did not merge" in " ".join(refused.output.split()), refused.output
    again = cli.invoke(app, [*common, "--out", str(tmp_path / "two"), "--workers", "2"])
    assert again.exit_code == 0 and "part 0 finished before, kept" in " ".join(again.output.split()), again.output
    assert rows("two", trials) == rows("one", trials)


def test_eval_workers_refuse_the_realtime_clock_and_name_a_failed_worker(tmp_path, checkpoint):
    import sys

    from orchestrator.parallel_eval import ParallelEvalError, Part, run_parts

    result = cli.invoke(app, ["eval", "policy", "--checkpoint", str(checkpoint), "--task", "Lift", "--workers", "2",
                              "--clock", "realtime", "--out", str(tmp_path / "rt")])
    assert result.exit_code == 2 and "--workers: the realtime clock" in " ".join(result.output.split())
    broken = Part(0, 7, 2, tmp_path / "parts" / "0", [sys.executable, "-c", "print('no such policy'); raise SystemExit(3)"])
    broken.out.mkdir(parents=True)
    (broken.out / "Lift_oracle_trials.csv").write_text("trial\n0\n")  # what an interrupted worker left
    with pytest.raises(ParallelEvalError, match=r"worker 0 \(seeds 7-8\) exited with 3(.|\n)*no such policy"):
        run_parts([broken], progress=False, poll_s=0.05)
    assert not broken.finished()
    kept = list((tmp_path / "parts").glob("0.interrupted-*/Lift_oracle_trials.csv"))
    assert len(kept) == 1 and not any(broken.out.iterdir())  # moved aside, not mixed into the rerun
