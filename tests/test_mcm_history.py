"""An MCM shown the instructions that ran at the last ticks (`corrections export --history K`):
the export puts them into turn 1's question, training records how many, and the loop (in process
and over HTTP) sends the episode's own; a tiny MCM learns a verdict that only the history shows."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from conftest import RunningServer
from support.mcm import TASK_TEXT, record_turn2_questions, train_tiny_mcm
from support.mpm import class_image
from typer.testing import CliRunner

from orchestrator.recent import RecentInstructions
from phoenix.cli import app
from phoenix.correction_data import CorrectionDataset, CorrectionRecord, earlier_instructions, export_conversations
from phoenix.failures import reflection
from phoenix.imaging import encode_png
from phoenix.mllm.correction import mcm_question
from phoenix.vocabulary import VOCABULARY

cli = CliRunner()
PROPOSAL, FIX, GOAL = 5, 9, "grasp the red cube"


def _record(episode: str, tick: int, failure: bool, source: str = "online", image: str = "x.png") -> CorrectionRecord:
    return CorrectionRecord(
        task="Lift", task_text=TASK_TEXT, episode=episode, tick=tick, step=4 * tick, source=source, image=image,
        proposal=PROPOSAL, failure=failure, corrected=FIX if failure else PROPOSAL, goal=GOAL,
        failure_type="overshooting" if failure else None, reflection=reflection("overshooting", GOAL) if failure else None,
    )


def test_the_instructions_that_ran_come_oldest_first_and_stop_at_a_gap():
    records = [_record("a", 0, False), _record("a", 1, True), _record("a", 2, False), _record("a", 4, False),
               _record("b", 0, False)]
    before = earlier_instructions(records, history=2)
    assert before[("a", 0)] == [] and before[("a", 1)] == [PROPOSAL]
    assert before[("a", 2)] == [PROPOSAL, FIX]  # an online failure ran its correction
    assert before[("a", 4)] == []  # tick 3 was not recorded: no history across a gap
    assert before[("b", 0)] == []  # episodes do not leak into each other
    # the phoenix source ran the MCM's decision, recorded in extra
    decided = _record("c", 0, True, source="phoenix")
    decided.extra["decided"] = 2
    assert earlier_instructions([decided, _record("c", 1, False, source="phoenix")], 1)[("c", 1)] == [2]


def test_recent_instructions_keep_the_last_ones_and_start_again_with_an_episode():
    recent = RecentInstructions(2)
    assert recent.before(0) == []
    for step, instruction in ((0, 1), (4, 2), (8, 3)):
        if step:
            recent.before(step)
        recent.ran(instruction)
    assert recent.before(12) == [2, 3]
    assert recent.before(0) == []  # a step not after the last: a new episode
    none = RecentInstructions(0)
    none.ran(4)
    assert none.before(4) == []
    with pytest.raises(ValueError):
        RecentInstructions(-1)


def _alternating_dataset(root, episodes: int = 12, ticks: int = 8) -> CorrectionDataset:
    """One image for every tick and one proposal: the proposal is wrong exactly when the tick
    before ran it too (so right and wrong alternate), which no single frame can show."""
    rng = np.random.default_rng(0)
    dataset = CorrectionDataset.create(root, "Lift", "online")
    with dataset.writer("synthetic") as writer:
        for e in range(episodes):
            episode = f"online-Lift-{e}"
            for t in range(ticks):
                image = dataset.save_frame(episode, t, class_image(0, rng=rng))
                writer.add(_record(episode, t, failure=t % 2 == 1, image=image))
            writer.finish_episode(episode, success=True, steps=4 * ticks)
    return dataset


@pytest.fixture(scope="module")
def history_mcm(tmp_path_factory):
    root = tmp_path_factory.mktemp("mcm_history")
    dataset = _alternating_dataset(root / "dataset")
    result = cli.invoke(app, ["corrections", "export", str(dataset.root), "--out", str(root / "export"), "--history", "1"])
    assert result.exit_code == 0, result.output
    assert "up to 1 earlier ticks" in " ".join(result.output.split())
    return root / "export", train_tiny_mcm(root / "run", root / "export", steps=300)


def test_the_export_asks_with_the_history_and_training_records_its_length(history_mcm):
    from phoenix.mllm.checkpoint import MLLMMeta

    export, model = history_mcm
    assert json.loads((export / "meta.json").read_text())["history"] == 1
    entry = next(e for e in json.loads((export / "train.json").read_text()) if e["record"]["tick"] == 2)
    assert entry["record"]["previous"] == [FIX]
    question = mcm_question(TASK_TEXT, VOCABULARY[PROPOSAL], [VOCABULARY[FIX]])
    assert entry["conversations"][0]["value"] == f"<image>\n{question}"
    assert question.startswith(f"Earlier: {VOCABULARY[FIX]} Now: To {TASK_TEXT},")
    assert MLLMMeta.load(model).extra["history"] == 1


def test_a_tiny_mcm_learns_what_only_the_history_shows(history_mcm):
    from orchestrator.local import MCMCorrector
    from orchestrator.rollout import Frame

    _, model = history_mcm
    corrector = MCMCorrector(model, TASK_TEXT)
    image = class_image(0, rng=np.random.default_rng(7))
    verdicts = []
    for episode in range(2):  # the second episode starts over: its first tick has no history
        for t in range(6):
            frame = Frame(images={"agentview": image}, proprio=np.zeros(9, np.float32), step=4 * t)
            verdicts.append(corrector.check(None, frame, PROPOSAL))
    assert [v.failure for v in verdicts] == [t % 2 == 1 for t in range(6)] * 2
    assert all(v.instruction == FIX for v in verdicts if v.failure)


def test_the_server_says_its_history_and_takes_the_previous_instructions(history_mcm):
    from orchestrator.remote import RemoteMCMCorrector
    from orchestrator.rollout import Frame
    from services.mcm.client import MCMClient

    server = RunningServer(["serve", "mcm", "--checkpoint", str(history_mcm[1])])
    try:
        image = class_image(0, rng=np.random.default_rng(8))
        body = {"image": encode_png(image), "task": TASK_TEXT, "proposal_index": PROPOSAL}
        assert httpx.get(f"{server.url}/v1/info").json()["details"]["history"] == 1
        after_right = httpx.post(f"{server.url}/v1/correct", json={**body, "previous": [PROPOSAL]}, timeout=60).json()
        after_fix = httpx.post(f"{server.url}/v1/correct", json={**body, "previous": [3, FIX]}, timeout=60).json()
        assert after_right["failure"] is True and after_right["instruction"]["index"] == FIX
        assert after_fix["failure"] is False  # only the last one counts for a history of 1
        bad = httpx.post(f"{server.url}/v1/correct", json={**body, "previous": [37]}, timeout=60)
        assert bad.status_code == 422 and "previous" in bad.json()["detail"]
        # the orchestrator's corrector sends the episode's own decided instructions
        remote = RemoteMCMCorrector(MCMClient(server.url), TASK_TEXT)
        frames = [Frame(images={"agentview": image}, proprio=np.zeros(9, np.float32), step=4 * t) for t in range(4)]
        assert [remote.check(None, f, PROPOSAL).failure for f in frames] == [False, True, False, True]
    finally:
        server.stop()


def test_turn2_asks_with_the_history_only_for_a_checkpoint_trained_so(tmp_path, monkeypatch):
    from types import SimpleNamespace

    import phoenix.mllm.correction as correction
    from phoenix.mllm.motion import mpm_human_turn
    from services.mcm.data import MCMDataError, MCMItem
    from services.mcm.training import MCMTrainConfig, train_mcm

    goal, image = "grasp the red cube", class_image(0, rng=np.random.default_rng(1))
    item = MCMItem("r", "e", image, TASK_TEXT, PROPOSAL, True, FIX, goal, "the gripper is open.", None, "online", None,
                   previous=(FIX, PROPOSAL))
    shown = [VOCABULARY[FIX], VOCABULARY[PROPOSAL]]
    assert item.samples()[1].human == mpm_human_turn(goal)  # the paper's turn 2
    assert item.samples(turn2_history=True)[1].human == f"<image>\nEarlier: {' '.join(shown)} Now: " + mpm_human_turn(goal).split("\n", 1)[1]
    asked, yes = record_turn2_questions(monkeypatch)
    answer = correction.turn1_answer(True, "the gripper is open.", goal)
    for flag in (False, True):
        mllm = SimpleNamespace(meta=SimpleNamespace(extra={"turn1_answers": ["No.", answer], "history": 2, "turn2_history": flag}))
        result = correction.correct(mllm, image, TASK_TEXT, PROPOSAL, scorer=yes, previous=[FIX, PROPOSAL])
        assert result.failure and result.instruction == FIX
    assert asked == [item.samples()[1].human, item.samples(turn2_history=True)[1].human]
    # an export without a history has none to show in turn 2
    dataset = _alternating_dataset(tmp_path / "dataset", episodes=4, ticks=4)
    result = cli.invoke(app, ["corrections", "export", str(dataset.root), "--out", str(tmp_path / "export")])
    assert result.exit_code == 0, result.output
    with pytest.raises(MCMDataError, match="--turn2-history needs an export with a history"):
        train_mcm(MCMTrainConfig(tmp_path / "export", tmp_path / "run", turn2_history=True, progress=False))
