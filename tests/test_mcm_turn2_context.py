"""An MCM that answers turn 2 in the conversation (`train mcm --turn2-context`): a failure's
second question follows the first exchange, so the correction sees the proposal and the
reflection; training, `correct()` in process, the OpenAI-compatible route and the stock chat
template all lay the turns out the same way."""

from __future__ import annotations

import json
from types import SimpleNamespace

import httpx
import numpy as np
import openai
import pytest
from conftest import RunningServer
from support.mcm import TASK_TEXT, WRONG, record_turn2_questions, write_mcm_export
from support.mpm import CLASS_ANSWERS, class_image, tiny_preset

import phoenix.mllm.correction as correction
from phoenix.imaging import encode_png
from phoenix.mllm.checkpoint import load_mllm
from phoenix.mllm.hf_export import CONVERSATION_TEMPLATE
from phoenix.mllm.motion import mpm_human_turn, mpm_question
from phoenix.mllm.prompting import DEFAULT_PROMPT_FORMAT
from phoenix.vocabulary import VOCABULARY, index_of, vocabulary_hash
from services.mcm.data import MCMDataError, MCMItem
from services.mcm.training import MCMTrainConfig, train_mcm

PROPOSAL, FIX, ORACLE, GOAL = 5, 9, 11, "grasp the red cube"
REFLECTION = "The gripper is not above the red cube."


def _item(failure: bool) -> MCMItem:
    return MCMItem("r", "e", class_image(0, rng=np.random.default_rng(1)), TASK_TEXT, PROPOSAL, failure,
                   FIX if failure else PROPOSAL, GOAL, REFLECTION if failure else None, None, "online", None,
                   oracle=ORACLE, previous=(FIX,))


def test_a_failures_turn2_follows_its_first_exchange_and_other_ticks_stay_alone():
    first, second = _item(True).samples("all", turn2_context=True)
    prompt = DEFAULT_PROMPT_FORMAT.format(prompt=second.human)
    assert prompt == (f"USER: {first.human} ASSISTANT: Yes. {REFLECTION} I need to {GOAL}. "
                      f"USER: {mpm_question(GOAL)} ASSISTANT:")
    assert prompt.count("<image>") == 1 and VOCABULARY[PROPOSAL] in prompt and second.answer == VOCABULARY[FIX]
    # a right tick's turn 2 (turn2 "all") has no "Yes." to follow: asked alone, answered with the oracle
    _, alone = _item(False).samples("all", turn2_context=True)
    assert alone.human == mpm_human_turn(GOAL) and alone.answer == VOCABULARY[ORACLE]
    assert _item(True).samples("all")[1].human == mpm_human_turn(GOAL)  # without the flag: the paper's


def test_correct_asks_turn2_in_the_conversation_only_for_a_checkpoint_trained_so(monkeypatch):
    asked, yes = record_turn2_questions(monkeypatch)
    item = _item(True)
    answer = correction.turn1_answer(True, REFLECTION, GOAL)
    for flag in (False, True):
        mllm = SimpleNamespace(meta=SimpleNamespace(extra={"turn1_answers": ["No.", answer], "history": 1,
                                                           "turn2_context": flag}))
        result = correction.correct(mllm, item.image, TASK_TEXT, PROPOSAL, scorer=yes, previous=[FIX])
        assert result.failure and result.instruction == FIX
    # what it is asked at run time is what it was trained on
    assert asked == [item.samples("all")[1].human, item.samples("all", turn2_context=True)[1].human]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("mcm_context")
    export = write_mcm_export(root)
    preset = tiny_preset(epochs=400, tower_pretrain_epochs=0)
    result = train_mcm(MCMTrainConfig(export, root / "run", train_preset=preset, max_steps=160, overwrite=True,
                                      progress=False, image_size=32, turn2_context=True))
    return export, result.model_dir


def test_a_context_mcm_is_served_and_relayed_with_the_turns_it_learned(trained):
    export, model = trained
    mllm = load_mllm(model, vocabulary_hash())
    assert mllm.meta.extra["turn2_context"] is True
    assert (model / "chat_template.jinja").read_text() == CONVERSATION_TEMPLATE
    images = [class_image(k, rng=np.random.default_rng(7)) for k in range(4)]
    local = [correction.correct(mllm, images[k], TASK_TEXT, index_of(WRONG[k][0]), threshold=0.5) for k in range(4)]
    assert sum(r.failure and r.instruction == index_of(CLASS_ANSWERS[k]) for k, r in enumerate(local)) >= 3
    server = RunningServer(["serve", "mcm", "--checkpoint", str(model)])
    try:
        assert httpx.get(f"{server.url}/v1/info").json()["details"]["turn2_context"] is True
        client = openai.OpenAI(base_url=f"{server.url}/v1", api_key="x", max_retries=0, timeout=120)
        name = client.models.list().data[0].id
        for k, result in enumerate(local):
            if not result.failure:
                continue
            uri = f"data:image/png;base64,{encode_png(images[k])}"
            first = [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": uri}},
                                                  {"type": "text", "text": correction.mcm_question(TASK_TEXT, WRONG[k][0])}]},
                     {"role": "assistant", "content": result.turn1_text},
                     {"role": "user", "content": mpm_question(result.goal)}]
            fix = client.chat.completions.create(model=name, messages=first, max_tokens=32, extra_body={
                "guided_choice": list(VOCABULARY)}).choices[0].message.content
            assert fix == VOCABULARY[result.instruction]  # the served second turn is the in-process one
            served = httpx.post(f"{server.url}/v1/correct", json={
                "image": encode_png(images[k]), "task": TASK_TEXT, "proposal": WRONG[k][0], "decoding": "scored",
                "failure_threshold": 0.5}, timeout=120).json()
            assert served["failure"] and served["instruction"]["index"] == result.instruction
    finally:
        server.stop()


def test_turn2_history_and_context_together_are_refused(tmp_path):
    export = write_mcm_export(tmp_path)
    meta = json.loads((export / "meta.json").read_text())
    meta["history"] = 1  # pass the history check: the refusal is the pair's
    (export / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(MCMDataError, match="--turn2-history and --turn2-context"):
        train_mcm(MCMTrainConfig(export, tmp_path / "run", turn2_history=True, turn2_context=True, progress=False))


def test_the_tower_can_pretrain_on_turn_2s_instructions_alone(tmp_path):
    """`--tower-targets instructions`: the tower classifies what each frame calls for, not turn 1's
    verdict (which depends on the proposal it never sees); it needs turn 2 on every tick."""
    from support.mcm import write_correction_dataset

    from phoenix.correction_data import export_conversations

    dataset = write_correction_dataset(tmp_path / "data", episodes=6, ticks=4)
    export_conversations(dataset, tmp_path / "export", heldout=0.25)
    preset = tiny_preset(epochs=1, tower_pretrain_epochs=1)
    config = MCMTrainConfig(tmp_path / "export", tmp_path / "run", train_preset=preset, max_steps=1, overwrite=True,
                            progress=False, image_size=32, turn2="all", tower_targets="instructions")
    train_mcm(config)
    summary = json.loads((tmp_path / "run" / "train_log.json").read_text())["tower_pretraining"]
    fixes = {VOCABULARY[r.corrected] for r in dataset.records() if r.failure}
    assert summary["epochs"] == 1 and summary["classes"] == len(fixes) >= 2
    assert load_mllm(tmp_path / "run" / "model", vocabulary_hash()).meta.extra["tower_targets"] == "instructions"
    with pytest.raises(MCMDataError, match="needs --turn2 all"):
        train_mcm(MCMTrainConfig(tmp_path / "export", tmp_path / "run2", train_preset=preset, max_steps=1,
                                 progress=False, image_size=32, tower_targets="instructions"))
