"""The motion correction module end to end on a synthetic correction task: training (a tiny MCM
learns it in seconds), evaluation, the server's /v1/correct and OpenAI-compatible routes (the
official `openai` SDK holding the two-turn conversation), the `openai` backend relaying to a
second instance of our own server, bad input, and Phoenix (MPM + MCM) in the closed loop."""

from __future__ import annotations

import json
import re

import httpx
import numpy as np
import openai
import pytest
from conftest import RunningServer
from support.mcm import TASK_TEXT, WRONG, train_tiny_mcm, write_mcm_export
from support.mpm import CLASS_ANSWERS, class_image, shared_tiny_checkpoint
from support.policy_data import write_untrained_checkpoint
from typer.testing import CliRunner

from phoenix.cli import app
from phoenix.imaging import encode_png
from phoenix.mllm.correction import mcm_question
from phoenix.mllm.motion import mpm_question
from phoenix.vocabulary import index_of, vocabulary_hash

cli = CliRunner()
RNG = np.random.default_rng(3)
IMAGES = [class_image(k, rng=RNG) for k in range(4)]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("mcm")
    export = write_mcm_export(root, rule="opposite,missing_axis")  # not Lift's frozen rule: the judge must take it
    return export, train_tiny_mcm(root / "run", export)


@pytest.fixture(scope="module")
def server(trained):
    s = RunningServer(["serve", "mcm", "--checkpoint", str(trained[1])])
    yield s
    s.stop()


def _correct(server, image, proposal, **extra) -> httpx.Response:
    body = {"image": encode_png(image), "task": TASK_TEXT, **extra}
    body.update({"proposal_index": proposal} if isinstance(proposal, int) else {"proposal": proposal})
    return httpx.post(f"{server.url}/v1/correct", json=body, timeout=120)


def test_training_records_what_scoring_needs_and_eval_reports_it(trained, tmp_path):
    from phoenix.mllm.checkpoint import MLLMMeta

    export, model = trained
    meta = MLLMMeta.load(model)
    assert meta.purpose == "mcm" and meta.extra["turn1_answers"][0] == "No." and meta.extra["mpm"] == ["mpm-test"]
    assert meta.extra["failure_rule"] == "opposite,missing_axis"  # from the export, from the collected episodes
    result = cli.invoke(app, ["eval", "mcm", "--checkpoint", str(model), "--data", str(export), "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "mcm_eval_heldout_scored.json").read_text())
    held_out = json.loads((export / "meta.json").read_text())["heldout"]
    assert report["records"] == held_out > 0 and report["f1"] >= 0.8 and report["corrected_top1"] >= 0.7
    assert (tmp_path / "mcm_confusion_heldout_scored.png").is_file() and "detection precision" in result.output
    # the misses by kind add up with the exact ones to every true failure, exact being top-1
    misses = report["correction_misses"]
    assert abs(sum(misses.values()) - 1.0) < 1e-9 and abs(misses.get("exact", 0.0) - report["corrected_top1"]) < 1e-9
    assert "by how they differ" in result.output and 0.0 <= report["gripper_only_top1"] <= 1.0
    # the threshold curve comes from the same pass: at the threshold used it is the report's detection
    curve = {p["threshold"]: p for p in report["detection_curve"]}
    assert len(curve) == 19 and curve[0.5]["f1"] == report["f1"] and curve[0.5]["recall"] == report["recall"]
    assert (tmp_path / "mcm_detection_heldout.png").is_file() and "best F1 on this split" in result.output
    # a perfect detector can only add right corrections
    assert report["corrected_top1"] <= report["corrected_top1_forced"] <= 1.0
    # one source here: its detection is the whole split's
    (source, d), = report["per_source"].items()
    assert source == "online" and d["records"] == held_out and d["f1"] == report["f1"]


def test_the_detection_curve_flags_at_or_above_each_threshold():
    from services.mcm.evaluation import detection_curve

    truths, probabilities = [True, True, False, False], [0.9, 0.4, 0.6, 0.1]
    curve = {p["threshold"]: p for p in detection_curve(truths, probabilities, (0.05, 0.4, 0.5, 0.95))}
    assert curve[0.05]["recall"] == 1.0 and curve[0.05]["precision"] == 0.5
    assert curve[0.4]["recall"] == 1.0 and abs(curve[0.4]["precision"] - 2 / 3) < 1e-12  # 0.4 itself flags
    assert curve[0.5]["recall"] == 0.5 and curve[0.5]["precision"] == 0.5
    assert curve[0.95] == {"threshold": 0.95, "precision": None, "recall": 0.0, "f1": 0.0}


def test_detection_is_scored_per_source_as_well_as_overall():
    from services.mcm.evaluation import _Detection

    online, expert, both = _Detection(), _Detection(), _Detection()
    for truth, flagged in [(True, True), (True, False), (False, False), (True, True)]:
        online.add(truth, flagged)
        both.add(truth, flagged)
    for flagged in (True, False, False, False):  # expert ticks are never failures: only false alarms
        expert.add(False, flagged)
        both.add(False, flagged)
    assert online.scores() == (1.0, 2 / 3, 0.8)
    assert expert.to_json() == {"records": 4, "failures": 0, "false_alarms": 1, "precision": 0.0, "recall": None, "f1": 0.0}
    precision, recall, f1 = both.scores()
    assert (precision, recall) == (2 / 3, 2 / 3) and abs(f1 - 2 / 3) < 1e-12


def test_the_model_free_reference_keeps_the_directions_and_takes_the_grippers_state():
    from phoenix.vocabulary import SLIGHT_ADJUSTMENT_INDEX, instruction_index
    from services.mcm.evaluation import with_gripper_of

    right_open, right_closed = instruction_index(("right",), "open"), instruction_index(("right",), "closed")
    down_closed = instruction_index(("downward",), "closed")
    assert with_gripper_of(right_open, down_closed) == right_closed
    assert with_gripper_of(right_closed, down_closed) == right_closed
    assert with_gripper_of(SLIGHT_ADJUSTMENT_INDEX, down_closed) == SLIGHT_ADJUSTMENT_INDEX
    assert with_gripper_of(right_open, SLIGHT_ADJUSTMENT_INDEX) == right_open


def test_the_server_names_the_camera_its_mcm_learned_from(server):
    from orchestrator.remote import RemoteMCMCorrector
    from services.mcm.client import MCMClient

    # The synthetic export names no view: the records' own frames, agentview.
    assert MCMClient(server.url).camera() == "agentview"
    assert RemoteMCMCorrector(MCMClient(server.url), TASK_TEXT).camera == "agentview"
    assert RemoteMCMCorrector(MCMClient(server.url), TASK_TEXT, camera="robot0_eye_in_hand").camera == "robot0_eye_in_hand"


def test_correct_flags_the_wrong_proposal_and_fixes_it(server):
    for k in range(4):
        right = _correct(server, IMAGES[k], index_of(CLASS_ANSWERS[k])).json()
        assert right["failure"] is False and right["instruction"]["index"] == index_of(CLASS_ANSWERS[k])
        assert right["turn1_text"] == "No." and right["decoding"] == "scored" and right["server_ms"] > 0
        wrong_text, kind, goal = WRONG[k]
        wrong = _correct(server, IMAGES[k], wrong_text).json()  # the proposal as text
        assert wrong["proposal"]["match"] == "exact" and wrong["failure"] is True
        assert wrong["failure_type"] == kind and wrong["goal"] == goal and "red cube" in wrong["reflection"]
        assert wrong["instruction"]["text"] == CLASS_ANSWERS[k] and wrong["turn2_text"] == CLASS_ANSWERS[k]
    info = httpx.get(f"{server.url}/v1/info").json()
    assert info["service"] == "mcm" and info["vocabulary_hash"] == vocabulary_hash()
    assert info["details"]["trained_against_mpm"] == ["mpm-test"] and info["details"]["backend"] == "local"


def test_concurrent_corrections_are_batched_and_each_gets_its_own_verdict(server):
    from concurrent.futures import ThreadPoolExecutor

    jobs = [(k, index_of(CLASS_ANSWERS[k]), False) for k in range(4)] + [(k, index_of(WRONG[k][0]), True) for k in range(4)]
    with ThreadPoolExecutor(8) as pool:
        bodies = list(pool.map(lambda job: _correct(server, IMAGES[job[0]], job[1]).json(), jobs * 2))
    assert [b["failure"] for b in bodies] == [failure for _, _, failure in jobs * 2]
    assert [b["instruction"]["text"] for b in bodies] == [CLASS_ANSWERS[k] for k, _, _ in jobs * 2]
    batching = httpx.get(f"{server.url}/v1/info").json()["details"]["batching"]
    assert batching["batches"] >= 1 and batching["mean_batch"] >= 1


@pytest.mark.parametrize(
    "body, field",
    [
        ({"image": "not base64!", "task": TASK_TEXT, "proposal_index": 1}, "body.image"),
        ({"image": None, "task": "  ", "proposal_index": 1}, "task"),
        ({"image": None, "task": TASK_TEXT}, "proposal"),
        ({"image": None, "task": TASK_TEXT, "proposal_index": 37}, "proposal_index"),
        ({"image": None, "task": TASK_TEXT, "proposal": "bake a cake at two hundred degrees"}, "proposal"),
        ({"image": None, "task": TASK_TEXT, "proposal_index": 1, "decoding": "beam"}, "decoding"),
    ],
)
def test_bad_input_is_4xx_naming_the_field(server, body, field):
    body = {**body, "image": body["image"] if body["image"] is not None else encode_png(IMAGES[0])}
    r = httpx.post(f"{server.url}/v1/correct", json=body, timeout=60)
    assert r.status_code == 422, r.text
    assert field in r.json()["detail"]


def test_the_openai_sdk_holds_the_two_turn_conversation(server):
    client = openai.OpenAI(base_url=f"{server.url}/v1", api_key="x", max_retries=0, timeout=120)
    name = client.models.list().data[0].id
    uri = f"data:image/png;base64,{encode_png(IMAGES[2])}"
    wrong_text, _, goal = WRONG[2]
    first = [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": uri}},
                                          {"type": "text", "text": mcm_question(TASK_TEXT, wrong_text)}]}]
    answer = client.chat.completions.create(model=name, messages=first, max_tokens=64).choices[0].message.content
    assert answer.startswith("Yes.") and answer.endswith(f"I need to {goal}.")
    second = first + [{"role": "assistant", "content": answer},
                      {"role": "user", "content": mpm_question(goal)}]
    fix = client.chat.completions.create(model=name, messages=second, max_tokens=32).choices[0].message.content
    assert fix == CLASS_ANSWERS[2]


def test_the_openai_backend_relays_both_turns_to_another_server(server):
    name = httpx.get(f"{server.url}/v1/models").json()["data"][0]["id"]
    relay = RunningServer(["serve", "mcm", "--backend", "openai", "--base-url", f"{server.url}/v1", "--model", name,
                           "--timeout", "30"])
    try:
        for k in (0, 3):
            remote = _correct(relay, IMAGES[k], WRONG[k][0]).json()
            assert remote["failure"] and remote["decoding"] == "remote" and remote["backend"] == "openai"
            assert remote["instruction"]["index"] == index_of(CLASS_ANSWERS[k]) and remote["goal"] == WRONG[k][2]
            right = _correct(relay, IMAGES[k], index_of(CLASS_ANSWERS[k])).json()
            assert right["failure"] is False and right["turn1_text"] == "No."
    finally:
        relay.stop()


def test_phoenix_in_the_closed_loop_and_a_missing_mcm_is_survived(trained, tmp_path):
    import csv

    policy = write_untrained_checkpoint(tmp_path / "policy", tasks=["Lift"])
    out = tmp_path / "eval"
    result = cli.invoke(app, ["eval", "policy", "--checkpoint", str(policy), "--task", "Lift", "--trials", "1",
                              "--max-steps", "8", "--out", str(out), "--video", "gif", "--instructions", "phoenix",
                              "--mpm", str(shared_tiny_checkpoint()), "--mcm", str(trained[1])])
    assert result.exit_code == 0, result.output
    assert "Lift: Phoenix-instruction success 0/1" in result.output
    ticks = list(csv.DictReader((out / "Lift_phoenix_ticks.csv").open()))
    assert len(ticks) == 2 and all((t["failure"] == "1") or t["decided"] == t["proposal"] for t in ticks)
    # Every verdict was also judged by the scripted corrector at the privileged state, by default under
    # the rule the MCM's labels followed (its checkpoint's), not the task's frozen one (gripper).
    assert all(t["judged"] in ("0", "1") and t["oracle"] != "" and t["phase"] for t in ticks)
    assert "MCM against the scripted judge (opposite,missing_axis) over 2 ticks" in " ".join(result.output.split())
    # An MCM that flags everything but is never sure enough of its fix changes nothing.
    picky = tmp_path / "picky"
    result = cli.invoke(app, ["eval", "policy", "--checkpoint", str(policy), "--task", "Lift", "--trials", "1",
                              "--max-steps", "8", "--out", str(picky), "--video", "gif", "--instructions", "phoenix",
                              "--mpm", str(shared_tiny_checkpoint()), "--mcm", str(trained[1]), "--mcm-threshold", "0.01",
                              "--mcm-fix-threshold", "0.99"])
    assert result.exit_code == 0, result.output
    ticks = list(csv.DictReader((picky / "Lift_phoenix_ticks.csv").open()))
    assert all(t["failure"] == "0" and t["decided"] == t["proposal"] for t in ticks)
    assert re.search(r"the MCM let \d+ flagged proposals stand \(turn 2 under --mcm-fix-threshold 0.99\)",
                     " ".join(result.output.split()))
    from orchestrator.correction_log import open_log

    log = open_log(picky)
    assert log.runs()[0]["config"]["mcm_fix_threshold"] == 0.99
    log.close()

    from orchestrator.remote import RemoteMCMCorrector
    from orchestrator.rollout import Frame
    from phoenix.launcher import free_port
    from services.mcm.client import MCMClient

    down = RemoteMCMCorrector(MCMClient(f"http://127.0.0.1:{free_port()}", timeout_s=1, retries=0), TASK_TEXT)
    frame = Frame(images={"agentview": IMAGES[0]}, proprio=np.zeros(9, np.float32), step=0)
    verdict = down.check(None, frame, 7)
    assert not verdict.failure and verdict.instruction == 7 and "cannot reach" in verdict.error


def test_bad_commands_exit_2(tmp_path, trained):
    result = cli.invoke(app, ["train", "mcm", "--data", str(tmp_path), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "not a correction export" in " ".join(result.output.split())
    result = cli.invoke(app, ["serve", "mcm", "--checkpoint", str(shared_tiny_checkpoint())])
    assert result.exit_code == 2 and "not an MCM" in " ".join(result.output.split())
    result = cli.invoke(app, ["eval", "policy", "--checkpoint", str(tmp_path), "--task", "Lift", "--instructions", "phoenix",
                              "--mpm", str(shared_tiny_checkpoint())])
    assert result.exit_code == 2 and "--mcm" in result.output


def test_training_data_without_a_failure_is_refused_before_training(tmp_path):
    """A toy `make demo` collected two episodes without one failure: the MCM trained, then its
    server refused to start (no turn-1 answers to score). Now training says why, first."""
    export = write_mcm_export(tmp_path, failure_rate=0.0)
    result = cli.invoke(app, ["train", "mcm", "--data", str(export), "--out", str(tmp_path / "run")])
    output = " ".join(result.output.split())
    assert result.exit_code == 2 and "none of its" in output and "is a failure" in output
    assert not (tmp_path / "run" / "model").exists()


def test_turn2_all_learns_the_oracle_at_every_tick_that_recorded_it():
    from services.mcm.data import MCMItem

    def item(failure: bool, oracle: int | None) -> MCMItem:
        return MCMItem("e-0", "e", IMAGES[0], TASK_TEXT, proposal=3, failure=failure, corrected=7 if failure else 3,
                       goal="grasp the red cube", reflection="The gripper is closing before it reached the red cube."
                       if failure else None, failure_type="closing_too_early" if failure else None, source="online",
                       mpm=None, oracle=oracle)

    failure, right, unknown = item(True, 7), item(False, 5), item(False, None)
    assert [len(x.samples()) for x in (failure, right, unknown)] == [2, 1, 1]  # the paper's: turn 2 on failures
    assert [len(x.samples("all")) for x in (failure, right, unknown)] == [2, 2, 1]
    from phoenix.vocabulary import VOCABULARY

    assert failure.samples("all")[1].answer == VOCABULARY[7]
    assert right.samples("all")[1].answer == VOCABULARY[5]  # the oracle's, not the proposal that stood


def test_judged_scores_count_recall_fixes_and_false_alarms():
    from orchestrator.evaluation import judged_scores

    def tick(judged, failure, decided, oracle):
        return {"judged": judged, "failure": failure, "decided": decided, "oracle": oracle}

    ticks = [tick(1, 1, 5, 5), tick(1, 1, 6, 5), tick(1, 0, 3, 5), tick(1, 0, 3, 5),  # 4 failures: 2 caught, 1 fixed
             tick(0, 1, 9, 3), tick(0, 0, 3, 3), tick(0, 0, 3, 3), tick(0, 0, 3, 3)]  # 4 right: 1 false alarm
    assert judged_scores(ticks) == {"ticks": 8, "failures": 4, "r": 0.5, "a": 0.5, "f": 0.25}
    from phoenix.vocabulary import instruction_index

    down_open, down_closed = (instruction_index(("downward",), "open"), instruction_index(("downward",), "closed"))
    left_open = instruction_index(("left",), "open")
    gripper = [tick(1, 1, left_open, down_open), tick(1, 1, down_closed, down_open)]  # right gripper, wrong; wrong gripper
    assert judged_scores(gripper, "gripper")["a_rule"] == 0.5 and judged_scores(gripper, "gripper")["a"] == 0.0
    assert judged_scores([{"judged": "", "failure": 0, "decided": 1, "oracle": ""}]) is None


def test_the_failure_threshold_decides_on_the_scored_probability(server):
    wrong_text = WRONG[0][0]
    first = _correct(server, IMAGES[0], wrong_text, exact_probability=True).json()
    p = first["failure_probability"]
    assert first["failure_threshold"] == 0.5 and first["failure"] == (p >= 0.5) and first["failure_bound"] is None
    bounded = _correct(server, IMAGES[0], wrong_text).json()  # the same verdict, maybe from the bound alone
    assert bounded["failure"] == first["failure"] and bounded["failure_bound"] >= p - 1e-6
    above = min(0.99, p + 0.005)
    if above > p:  # a threshold above the model's probability lets the proposal stand
        strict = _correct(server, IMAGES[0], wrong_text, failure_threshold=above).json()
        assert strict["failure"] is False and strict["failure_threshold"] == above
        assert strict["instruction"]["index"] == strict["proposal"]["index"]
    lenient = _correct(server, IMAGES[0], wrong_text, failure_threshold=max(0.01, p - 0.005)).json()
    assert lenient["failure"] is True
    assert _correct(server, IMAGES[0], wrong_text, failure_threshold=1.5).status_code == 422


def test_the_bound_settles_most_verdicts_and_every_verdict_is_the_exact_ones(trained):
    """Without `exact`, turn 1 scores the "Yes." answers only when the bound on P(Yes) from their
    shared opening reaches the threshold: the verdicts, reflections and corrections are the ones
    of exact scoring, and a call settled by the bound reports the bound, not P(Yes)."""
    from phoenix.mllm.checkpoint import load_mllm
    from phoenix.mllm.correction import correct

    mllm = load_mllm(trained[1])
    settled = 0
    for k, image in enumerate(IMAGES):
        for proposal in (index_of(CLASS_ANSWERS[k]), index_of(WRONG[k][0])):
            for threshold in (0.05, 0.5, 0.95):
                exact = correct(mllm, image, TASK_TEXT, proposal, threshold=threshold, exact=True)
                fast = correct(mllm, image, TASK_TEXT, proposal, threshold=threshold)
                assert (fast.failure, fast.turn1_text, fast.instruction) == (exact.failure, exact.turn1_text, exact.instruction)
                assert fast.failure_bound >= exact.failure_probability - 1e-6
                if fast.failure_probability is None:  # settled by the bound
                    settled += 1
                    assert fast.failure_bound < threshold and not fast.failure
                else:
                    assert fast.failure_probability == pytest.approx(exact.failure_probability, abs=1e-5)
    assert settled >= 4  # the right proposals at the higher thresholds at least


def test_a_calibrated_threshold_is_what_correctors_and_the_server_then_use(trained, tmp_path):
    import shutil

    from fastapi.testclient import TestClient

    from orchestrator.local import MCMCorrector
    from phoenix.mllm.checkpoint import MLLMMeta
    from services.mcm.backends import LocalBackend
    from services.mcm.evaluation import calibrate
    from services.mcm.server import MCMServerConfig, create_app

    export, model = trained
    copy = tmp_path / "model"
    shutil.copytree(model, copy)
    result = cli.invoke(app, ["eval", "mcm", "--checkpoint", str(copy), "--data", str(export), "--out", str(tmp_path),
                              "--calibrate"])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "mcm_eval_heldout_scored.json").read_text())

    def f_half(p):  # F0.5, the default --calibrate-beta, written out
        pr, r = p["precision"] or 0.0, p["recall"] or 0.0
        return 1.25 * pr * r / (0.25 * pr + r) if pr + r else 0.0

    best = max(report["detection_curve"], key=lambda p: (f_half(p), -p["threshold"]))
    extra = MLLMMeta.load(copy).extra
    assert extra["failure_threshold"] == best["threshold"] and extra["failure_threshold_chosen_on"]["split"] == "heldout"
    assert extra["failure_threshold_chosen_on"]["beta"] == 0.5
    assert extra["failure_threshold_chosen_on"]["fbeta"] == pytest.approx(f_half(best))
    assert "calibrated" in result.output and MLLMMeta.load(model).extra.get("failure_threshold") is None  # a copy
    # --calibrate-beta 1: the best F1
    result = cli.invoke(app, ["eval", "mcm", "--checkpoint", str(copy), "--data", str(export), "--out", str(tmp_path),
                              "--calibrate", "--calibrate-beta", "1"])
    assert result.exit_code == 0, result.output
    best_f1 = max(report["detection_curve"], key=lambda p: (p["f1"] or 0.0, -p["threshold"]))
    assert MLLMMeta.load(copy).extra["failure_threshold"] == best_f1["threshold"]
    # Another threshold written the same way decides every later verdict that names none.
    calibrate(copy, {"threshold": 0.99, "f1": 0.0, "precision": None, "recall": 0.0}, export, "heldout")
    assert MCMCorrector(copy, TASK_TEXT).threshold == 0.99 and MCMCorrector(copy, TASK_TEXT, threshold=0.3).threshold == 0.3
    backend = LocalBackend(copy)
    with TestClient(create_app(MCMServerConfig(checkpoint=copy), backend=backend)) as client:
        assert client.get("/v1/info").json()["details"]["failure_threshold"] == 0.99
        body = {"image": encode_png(IMAGES[0]), "task": TASK_TEXT, "proposal": WRONG[0][0]}
        verdict = client.post("/v1/correct", json={**body, "exact_probability": True}).json()
        assert verdict["failure_threshold"] == 0.99 and verdict["failure"] == (verdict["failure_probability"] >= 0.99)
        assert client.post("/v1/correct", json={**body, "failure_threshold": 0.01}).json()["failure_threshold"] == 0.01
    # Greedy decoding has no threshold to choose.
    result = cli.invoke(app, ["eval", "mcm", "--checkpoint", str(copy), "--data", str(export), "--decoding", "greedy",
                              "--calibrate"])
    assert result.exit_code == 2 and "only scored decoding" in result.output


def test_a_fix_threshold_lets_the_proposal_stand_when_turn_two_is_unsure(trained):
    from orchestrator.local import MCMCorrector
    from orchestrator.rollout import Frame
    from phoenix.mllm.correction import correct

    _, model = trained
    frames = [Frame(images={"agentview": image}, proprio=np.zeros(9, np.float32), step=0) for image in IMAGES]
    from phoenix.vocabulary import index_of

    proposals = [index_of(wrong) for wrong, *_ in WRONG][: len(IMAGES)]
    always = MCMCorrector(model, TASK_TEXT, threshold=0.01)  # flags (nearly) everything: turn 2 always asked
    verdicts = [always.check(None, f, p) for f, p in zip(frames, proposals)]
    assert any(v.failure for v in verdicts)
    sure = [correct(always.mllm, f.images["agentview"], TASK_TEXT, p, threshold=0.01).turn2 for f, p in zip(frames, proposals)]
    cut = float(np.median([t.score for t in sure if t is not None]))
    picky = MCMCorrector(model, TASK_TEXT, threshold=0.01, fix_threshold=cut)
    for frame, proposal, verdict, turn2 in zip(frames, proposals, verdicts, sure):
        got = picky.check(None, frame, proposal)
        if verdict.failure and turn2.score < cut:  # unsure of its fix: no intervention
            assert not got.failure and got.instruction == proposal
        else:
            assert got == verdict
    assert picky.abstained == sum(v.failure and t.score < cut for v, t in zip(verdicts, sure)) > 0
    assert MCMCorrector(model, TASK_TEXT, threshold=0.01, fix_threshold=0.0).check(None, frames[0], proposals[0]) == verdicts[0]


def test_the_fix_confidence_benchmark_counts_what_a_fix_threshold_keeps(trained):
    from support.scripts import load_script

    from phoenix.mllm.checkpoint import load_mllm
    from services.mcm.data import load_items

    bench = load_script("benchmarks/mcm_fix_confidence.py")
    export, model = trained
    items = load_items(export, "heldout")
    failures, fixes, alarms = bench.flagged_fixes(load_mllm(model), items)
    assert failures == sum(it.failure for it in items) and len(fixes) <= failures
    assert all(0.0 <= p <= 1.0 for p, _ in fixes) and all(0.0 <= p <= 1.0 for p in alarms)
    # By hand: three fixes, two right; a threshold of 0.5 keeps the two surer ones.
    table = bench.trade_table(4, [(0.9, True), (0.6, False), (0.3, True)], [0.7, 0.2], thresholds=(0.0, 0.5, 0.95))
    rows = table.splitlines()[2:]
    assert rows == ["| 0 | 0.75 (3) | 0.67 | 2 / 2 |", "| 0.5 | 0.50 (2) | 0.50 | 1 / 2 |", "| 0.95 | 0.00 (0) | - | 0 / 2 |"]


def test_calibration_weighs_precision_over_recall_by_default():
    """The detection curve of session 31's fresh Stack_D0 MCM (held out, 118 failures), four of its
    points: F1 is flat from 0.15 to 0.3 and peaks at the lowest threshold; F0.5 takes 0.45."""
    from services.mcm.evaluation import best_threshold, f_beta

    curve = [{"threshold": 0.15, "precision": 0.439, "recall": 0.492, "f1": 0.464},
             {"threshold": 0.3, "precision": 0.548, "recall": 0.390, "f1": 0.455},
             {"threshold": 0.45, "precision": 0.714, "recall": 0.297, "f1": 0.419},
             {"threshold": 0.9, "precision": None, "recall": 0.0, "f1": 0.0}]
    assert best_threshold(curve)["threshold"] == 0.15
    chosen = best_threshold(curve, 0.5)
    assert chosen["threshold"] == 0.45 and chosen["beta"] == 0.5
    assert chosen["fbeta"] == pytest.approx(1.25 * 0.714 * 0.297 / (0.25 * 0.714 + 0.297))
    assert f_beta(0.5, 0.5, 2.0) == pytest.approx(0.5) and f_beta(None, 0.0, 0.5) == 0.0 and f_beta(0.3, None, 1) is None
    assert best_threshold([{"threshold": 0.5, "precision": None, "recall": None, "f1": None}]) is None
