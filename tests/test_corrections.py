"""The correction dataset: collecting from the three sources (with an untrained policy and the
tiny MPM, episodes cut short), resuming, reading back, balancing, inspecting and the LLaVA
chain-of-thought export."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from support.mpm import shared_tiny_checkpoint, write_demo_file
from support.policy_data import write_untrained_checkpoint
from typer.testing import CliRunner

from phoenix.cli import app
from phoenix.correction_data import (
    CorrectionDataError,
    CorrectionDataset,
    CorrectionRecord,
    balance,
    conversation,
    decider_scores,
    mcm_answer,
    split_by_episode,
)
from phoenix.vocabulary import VOCABULARY

cli = CliRunner()


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    return write_untrained_checkpoint(tmp_path_factory.mktemp("corr_policy"), tasks=["Lift"])


def _collect(out, source, policy=None, extra=()):
    args = ["corrections", "collect", "--source", source, "--task", "Lift", "--out", str(out)]
    if policy is not None:
        args += ["--policy", str(policy), "--mpm", str(shared_tiny_checkpoint())]
    return cli.invoke(app, [*args, *extra])


def test_online_collection_records_every_tick_and_resumes(tmp_path, policy):
    out = tmp_path / "corr"
    result = _collect(out, "online", policy, ["--episodes", "2", "--max-steps", "12"])
    assert result.exit_code == 0, result.output
    records = CorrectionDataset(out).records()
    assert len(records) == 6 and {r.episode for r in records} == {"online-Lift-200000", "online-Lift-200001"}
    for r in records:
        assert (out / r.image).is_file() and r.source == "online" and r.corrector == "script"
        assert r.policy and r.mpm and r.goal and r.phase  # the expert's subgoal is every record's goal
        assert r.failure == (r.corrected != r.proposal)
        assert r.oracle is not None and (r.corrected == r.oracle if r.failure else True)  # kept, failure or not
        if r.failure:
            assert r.reflection and r.failure_type and r.disagreement
    # A rerun with more episodes keeps the two and adds one.
    again = _collect(out, "online", policy, ["--episodes", "3", "--max-steps", "12"])
    assert again.exit_code == 0 and "1 episodes collected (2 already there)" in " ".join(again.output.split())
    assert len(CorrectionDataset(out).records()) == 9


def test_phoenix_source_runs_the_mcms_decisions_and_records_the_correctors_labels(tmp_path, policy):
    from support.mcm import train_tiny_mcm, write_mcm_export

    mcm = train_tiny_mcm(tmp_path / "mcm", write_mcm_export(tmp_path / "data", rule="opposite"), steps=5)
    out = tmp_path / "dagger"
    result = _collect(out, "phoenix", policy, ["--episodes", "1", "--max-steps", "12", "--mcm", str(mcm)])
    assert result.exit_code == 0, result.output
    # The corrector labels under the rule the MCM learned, not the task's frozen one.
    assert [row["rule"] for row in CorrectionDataset(out).finished_episodes().values()] == ["opposite"]
    records = CorrectionDataset(out).records()
    assert len(records) == 3 and all(r.source == "phoenix" and r.corrector == "script" for r in records)
    for r in records:  # the corrector's label, the MCM's decision beside it
        assert r.failure == (r.corrected != r.proposal) and r.oracle is not None
        assert isinstance(r.extra["decider_failure"], bool) and 0 <= r.extra["decided"] < len(VOCABULARY)
        assert r.extra["decided"] == r.proposal or r.extra["decider_failure"]
        assert r.extra["decider"]
    shown = cli.invoke(app, ["corrections", "inspect", str(out)])
    assert shown.exit_code == 0 and "the decider (MCM) on its own ticks" in shown.output, shown.output
    # Phoenix's records train the co-trained MPM like the online ones, and split on their own.
    train, held = split_by_episode(records, heldout=0.5)
    assert len(train) == 3 and not held  # one episode of a source stays in training


def test_an_unfinished_episode_is_ignored_when_read(tmp_path, policy):
    out = tmp_path / "corr"
    assert _collect(out, "online", policy, ["--episodes", "1", "--max-steps", "8"]).exit_code == 0
    dataset = CorrectionDataset(out)
    good = dataset.records()[0]
    with dataset.writer("killed") as writer:  # a run killed mid-episode: records, no finish line
        writer.add(CorrectionRecord(**{**good.__dict__, "episode": "online-Lift-999"}))
    with (out / "records" / "killed.jsonl").open("a") as f:
        f.write('{"task": "Lift", "episo')  # and a line cut by the kill
    assert len(dataset.records()) == 2


def test_offline_collection_judges_every_nth_step(tmp_path, policy):
    out = tmp_path / "offline"
    result = _collect(out, "offline", policy, ["--episodes", "1", "--max-steps", "20", "--every", "8"])
    assert result.exit_code == 0, result.output
    records = CorrectionDataset(out).records()
    assert [r.step for r in records] == [0, 8, 16] and all(r.source == "offline" for r in records)


def test_an_extra_view_is_kept_beside_each_record(tmp_path, policy):
    out = tmp_path / "views"
    result = _collect(out, "offline", policy, ["--episodes", "1", "--max-steps", "8", "--every", "4",
                                              "--view", "robot0_eye_in_hand"])
    assert result.exit_code == 0, result.output
    records = CorrectionDataset(out).records()
    assert len(records) == 2
    for r in records:
        wrist = out / r.extra["views"]["robot0_eye_in_hand"]
        assert wrist.is_file() and wrist.parent.name == "robot0_eye_in_hand"
        assert wrist.read_bytes() != (out / r.image).read_bytes()  # another camera, not a copy
    # Exported through the wrist: the conversations' images are the view, and meta says which.
    result = cli.invoke(app, ["corrections", "export", str(out), "--out", str(tmp_path / "x"), "--camera",
                              "robot0_eye_in_hand", "--heldout", "0"])
    assert result.exit_code == 0, result.output
    exported = json.loads((tmp_path / "x" / "train.json").read_text())
    assert [e["image"] for e in exported] == [r.extra["views"]["robot0_eye_in_hand"] for r in records]
    assert json.loads((tmp_path / "x" / "meta.json").read_text())["camera"] == "robot0_eye_in_hand"
    result = cli.invoke(app, ["corrections", "export", str(out), "--out", str(tmp_path / "y"), "--camera", "agentview"])
    assert result.exit_code == 2 and "no record has the view 'agentview'" in result.output


def test_expert_source_uses_the_oracle_labels(tmp_path):
    demos = write_demo_file(tmp_path / "demos.hdf5", n_demos=2, steps=12, image_size=32)
    result = _collect(tmp_path / "exp", "expert", extra=["--demos", str(demos)])
    assert result.exit_code == 2 and "demos relabel" in " ".join(result.output.split())  # no oracle labels yet
    with h5py.File(demos, "a") as f:
        for key in ("demo_0", "demo_1"):
            n = len(f[f"data/{key}/actions"])
            f[f"data/{key}"].create_dataset("motion_index_oracle", data=np.arange(n) % 37)
            f[f"data/{key}"].create_dataset("subgoal", data=np.array(["lift the red cube"] * n, dtype=h5py.string_dtype()))
    result = _collect(tmp_path / "exp", "expert", extra=["--demos", str(demos)])
    assert result.exit_code == 0, result.output
    records = CorrectionDataset(tmp_path / "exp").records()
    assert [r.proposal for r in records[:3]] == [0, 4, 8] and not any(r.failure for r in records)
    assert all(r.corrected == r.proposal == r.oracle and r.goal == "lift the red cube" for r in records)


def _rec(episode: str, tick: int, failure: bool, kind: str | None = None) -> CorrectionRecord:
    return CorrectionRecord(
        task="Stack_D0", task_text="stack the red cube on the green cube", episode=episode, tick=tick, step=4 * tick,
        source="online", image="x.png", proposal=3, failure=failure, corrected=5 if failure else 3,
        goal="grasp the red cube", failure_type=kind, reflection="The gripper is not above the red cube." if failure else None,
    )


def test_decider_scores_count_recall_fixes_and_false_alarms_by_the_correctors_failure_type():
    from dataclasses import replace

    def ran(record: CorrectionRecord, flagged: bool, decided: int) -> CorrectionRecord:
        return replace(record, source="phoenix", extra={"decided": decided, "decider_failure": flagged})

    records = [ran(_rec("p", 0, True, "idle"), True, 5),  # caught, fixed right (the corrector's 5)
               ran(_rec("p", 1, True, "idle"), True, 7),  # caught, fixed wrong
               ran(_rec("p", 2, True, "idle"), False, 3),  # missed
               ran(_rec("p", 3, True, "grasp_missed"), True, 5),
               ran(_rec("p", 4, False), True, 9),  # a false alarm
               ran(_rec("p", 5, False), False, 3),
               _rec("o", 0, True, "idle")]  # an online record: no decider, not counted
    scores = decider_scores(records)
    idle, alls, fine = scores["idle"], scores["all"], scores["no failure"]
    assert (idle.failures, idle.caught, idle.fixed) == (3, 2, 1)
    assert (alls.failures, alls.caught, alls.fixed, alls.fine, alls.false_alarms) == (4, 3, 2, 2, 1)
    assert (fine.failures, fine.fine, fine.false_alarms) == (0, 2, 1)
    assert decider_scores([_rec("o", 0, True, "idle")]) == {}


def test_the_chain_of_thought_export_format():
    wrong = conversation(_rec("e1", 0, True, "not_above_object"))
    turns = [t["value"] for t in wrong["conversations"]]
    assert turns[0] == f"<image>\nTo stack the red cube on the green cube, {VOCABULARY[3]} Is there anything wrong?"
    assert turns[1] == "Yes. The gripper is not above the red cube. I need to grasp the red cube."
    assert turns[2] == "Suppose you are the robot to grasp the red cube, what would you do next?"
    assert turns[3] == VOCABULARY[5]
    right = conversation(_rec("e1", 1, False))
    assert [t["value"] for t in right["conversations"]][1] == "No." and len(right["conversations"]) == 2
    assert mcm_answer(_rec("e", 0, True, "x")).rsplit("I need to ", 1)[1] == "grasp the red cube."


def test_balance_caps_types_and_split_keeps_episodes_whole():
    records = [_rec(f"e{i % 5}", i, True, "common") for i in range(40)]
    records += [_rec("e9", 100 + i, True, t) for i, t in enumerate(["rare_a", "rare_b", "rare_c"])]
    records += [_rec(f"e{i % 3}", 200 + i, False) for i in range(100)]
    kept = balance(records, cap=3.0)
    kinds = [r.failure_type for r in kept if r.failure]
    assert kinds.count("common") == 3 and kinds.count("rare_a") == 1
    assert sum(not r.failure for r in kept) == sum(r.failure for r in kept)
    train, held = split_by_episode(records, heldout=0.3, seed=1)
    assert not {r.episode for r in train} & {r.episode for r in held} and held



def test_adding_a_source_leaves_the_other_sources_split_as_it_was():
    from dataclasses import replace

    online = [_rec(f"online-{i}", t, t % 3 == 0) for i in range(10) for t in range(3)]
    expert = [replace(_rec(f"demo-{i}", t, False), source="expert") for i in range(6) for t in range(3)]
    _, held_alone = split_by_episode(online, heldout=0.2)
    _, held_both = split_by_episode(online + expert, heldout=0.2)
    assert {r.episode for r in held_alone} == {r.episode for r in held_both if r.source != "expert"}
    assert {r.source for r in held_both} == {"online", "expert"}


def test_adding_episodes_leaves_every_episode_on_its_side():
    """More rollouts of a source must not move a held-out episode into training: a model trained on
    the extended export is then scored on the smaller export's held-out side without a twin."""
    first = [_rec(f"online-{i}", t, t % 3 == 0) for i in range(80) for t in range(2)]
    more = [_rec(f"online-{i}", t, t % 3 == 0) for i in range(80, 160) for t in range(2)]
    train_a, held_a = split_by_episode(first, heldout=0.2)
    train_b, held_b = split_by_episode(first + more, heldout=0.2)
    episodes = lambda rs: {r.episode for r in rs}  # noqa: E731
    assert episodes(held_a) <= episodes(held_b) and episodes(train_a) <= episodes(train_b)
    assert 16 <= len(episodes(held_b)) <= 48  # about a fifth of 160
    assert episodes(split_by_episode(first, heldout=0.2, seed=1)[1]) != episodes(held_a)


def test_inspect_and_export_commands(tmp_path, policy):
    out = tmp_path / "corr"
    assert _collect(out, "online", policy, ["--episodes", "2", "--max-steps", "12"]).exit_code == 0
    result = cli.invoke(app, ["corrections", "inspect", str(out), "--contact-sheet", str(tmp_path / "sheet.png")])
    failures = sum(r.failure for r in CorrectionDataset(out).records())
    if failures:
        assert result.exit_code == 0 and (tmp_path / "sheet.png").is_file(), result.output
    assert "records from 2 episodes" in " ".join(result.output.split()) and "failure_type" in result.output
    # Each rollout keeps the rule its scripted corrector applied (the CLI's default: the frozen rule).
    from services.simulator.correction import frozen_rule

    rows = CorrectionDataset(out).finished_episodes().values()
    assert {row["rule"] for row in rows} == {frozen_rule("Lift", "agentview")}
    assert frozen_rule("Lift", "agentview") in result.output and "succeeded" in result.output
    result = cli.invoke(app, ["corrections", "export", str(out), "--out", str(tmp_path / "llava"), "--heldout", "0.5"])
    assert result.exit_code == 0, result.output
    train = json.loads((tmp_path / "llava" / "train.json").read_text())
    held = json.loads((tmp_path / "llava" / "heldout.json").read_text())
    assert len(train) == len(held) == 3 and train[0]["conversations"][0]["value"].startswith("<image>\nTo lift")
    # the split is named, so `make demo` can tell an export of the old shuffle (scripts/demo.sh greps it)
    assert '"split": "episode_draw"' in (tmp_path / "llava" / "meta.json").read_text()


@pytest.mark.parametrize(
    "args, words",
    [
        (["--source", "sideways"], "--source"),
        (["--source", "online", "--corrector", "human"], "--operator"),
        (["--source", "online"], "needs --policy DIR and --mpm DIR"),
        (["--source", "online", "--correct-kinds", "upside"], "--correct-kinds"),
        (["--source", "expert"], "--demos"),
        (["--source", "online", "--view", "ceiling"], "--view: unknown camera"),
        (["--source", "phoenix"], "--mcm DIR goes with --source phoenix"),
        (["--source", "online", "--mcm", "."], "--mcm DIR goes with --source phoenix"),
    ],
)
def test_collect_errors_exit_2(tmp_path, args, words):
    result = cli.invoke(app, ["corrections", "collect", "--task", "Lift", "--out", str(tmp_path / "x"), *args])
    assert result.exit_code == 2 and words in " ".join(result.output.split()), result.output


def test_a_bad_dataset_is_refused(tmp_path):
    with pytest.raises(CorrectionDataError, match="no meta.json"):
        CorrectionDataset(tmp_path).records()
    result = cli.invoke(app, ["corrections", "inspect", str(tmp_path)])
    assert result.exit_code == 2 and "not a correction dataset" in " ".join(result.output.split())
    # a meta.json that is not JSON, text or bytes, is named, not a decoder's traceback
    for content in (b"{half", b"\xff\xfe\x00"):
        (tmp_path / "meta.json").write_bytes(content)
        with pytest.raises(CorrectionDataError, match="meta.json: not JSON"):
            CorrectionDataset(tmp_path).records()


def test_an_mpm_dataset_co_trained_on_the_corrections(tmp_path, policy):
    """`phoenix data mpm --corrections`: the rollout records join training with their fix."""
    out = tmp_path / "corr"
    assert _collect(out, "online", policy, ["--episodes", "1", "--max-steps", "12"]).exit_code == 0
    demos = write_demo_file(tmp_path / "demos.hdf5", n_demos=3, steps=8, image_size=32)
    result = cli.invoke(app, ["data", "mpm", "--demos", str(demos), "--out", str(tmp_path / "mpm"), "--corrections", str(out)])
    assert result.exit_code == 0, result.output
    train = json.loads((tmp_path / "mpm" / "train.json").read_text())
    fixes = [c for c in train if c["id"].startswith("corrections/")]
    records = CorrectionDataset(out).records()
    assert len(fixes) == len(records) == 3
    assert [c["conversations"][1]["value"] for c in fixes] == [VOCABULARY[r.corrected] for r in records]
    held = json.loads((tmp_path / "mpm" / "heldout.json").read_text())
    assert not any(c["id"].startswith("corrections/") for c in held)  # held-out stays the demos' ticks


@pytest.mark.slow  # two collector subprocesses (~30 s); `make demo` runs this path on every fresh clone
def test_parallel_workers_share_the_seeds(tmp_path, policy):
    out = tmp_path / "corr"
    result = _collect(out, "online", policy, ["--episodes", "3", "--max-steps", "8", "--workers", "2"])
    assert result.exit_code == 0, result.output
    episodes = {r.episode for r in CorrectionDataset(out).records()}
    assert episodes == {f"online-Lift-{200_000 + i}" for i in range(3)}
    assert "3 episodes collected (0 already there)" in " ".join(result.output.split())
    assert sorted(p.name for p in (out / "records").glob("*.jsonl")) == ["online-200000.jsonl", "online-200002.jsonl"]


def test_export_rejudges_scripted_records_under_another_rule(tmp_path):
    from phoenix.correction_data import rejudge

    wrong_way = _rec("e1", 0, True, "carrying_wrong_way")
    wrong_way.disagreement = "opposite"
    gripper = _rec("e1", 1, True, "released_too_early")
    gripper.disagreement = "gripper"
    unjudged = _rec("e1", 2, False)
    unjudged.disagreement, unjudged.corrected = "gripper", unjudged.proposal
    kept = rejudge([wrong_way, gripper, unjudged], {"gripper"})
    assert [(r.tick, r.failure, r.corrected == r.proposal) for r in kept] == [(0, False, True), (1, True, False)]


@pytest.mark.slow  # ~20 s of rendering; the expert source is not in the default recipe yet
def test_expert_views_are_rendered_from_the_demos_states(tmp_path):
    from services.simulator.demos import CollectConfig as DemoConfig
    from services.simulator.demos import collect as collect_demos
    from services.simulator.oracle import relabel_file

    demos = tmp_path / "lift.hdf5"
    collect_demos(DemoConfig(task="Lift", n=1, out=demos, image_size=32, cameras=("agentview",)))
    relabel_file(demos, progress=False)
    result = _collect(tmp_path / "exp", "expert", extra=["--demos", str(demos), "--view", "robot0_eye_in_hand"])
    assert result.exit_code == 0, result.output
    records = CorrectionDataset(tmp_path / "exp").records()
    with h5py.File(demos) as f:
        recorded = f["data/demo_0/obs/agentview_image"][()]
    from PIL import Image

    for r in records[:3]:
        with Image.open(tmp_path / "exp" / r.extra["views"]["robot0_eye_in_hand"]) as wrist:
            wrist = np.asarray(wrist)
        assert wrist.shape == recorded[r.step].shape and not np.array_equal(wrist, recorded[r.step])
    # The replay is the recorded state: rendered again, the recorded camera gives the recorded frame.
    from orchestrator.corrections import ViewRenderer

    with h5py.File(demos) as f:
        renderer = ViewRenderer("Lift", None, ("agentview",), 32)
        renderer.set_model(str(f["data/demo_0"].attrs["model_file"]))
        again = renderer.render(f["data/demo_0/states"][8])["agentview"]
        renderer.close()
    assert np.abs(again.astype(int) - recorded[8].astype(int)).mean() < 2.0


def test_the_co_trained_mpm_sees_the_corrections_through_its_own_camera(tmp_path, policy):
    from PIL import Image
    from support.mpm import write_demo_file

    from phoenix.mllm.images import square_resize

    out = tmp_path / "views"
    result = _collect(out, "online", policy, ["--episodes", "1", "--max-steps", "8", "--view", "robot0_eye_in_hand"])
    assert result.exit_code == 0, result.output
    records = CorrectionDataset(out).records()
    demos = write_demo_file(tmp_path / "demos.hdf5", n_demos=2, steps=8)
    with h5py.File(demos, "a") as f:  # demos recorded through the wrist too
        for g in f["data"].values():
            g.create_dataset("obs/robot0_eye_in_hand_image", data=g["obs/agentview_image"][()])

    def build(camera, name):
        return cli.invoke(app, ["data", "mpm", "--demos", str(demos), "--corrections", str(out), "--camera", camera,
                                "--heldout-fraction", "0", "--out", str(tmp_path / name)])

    result = build("robot0_eye_in_hand", "wrist")
    assert result.exit_code == 0, result.output
    train = json.loads((tmp_path / "wrist" / "train.json").read_text())
    added = {c["id"]: c for c in train if c["id"].startswith("corrections/")}
    assert len(added) == len(records) == 2
    for r in records:  # each record's wrist frame, not its agentview frame, labelled with its correction
        sample = added[f"corrections/{r.episode}/{r.tick}"]
        with Image.open(tmp_path / "wrist" / sample["image"]) as im:
            got = np.asarray(im.convert("RGB"))
        with Image.open(out / r.extra["views"]["robot0_eye_in_hand"]) as im:
            assert np.array_equal(got, square_resize(np.asarray(im.convert("RGB")), got.shape[0]))
        assert sample["conversations"][1]["value"] == VOCABULARY[r.corrected]
    # A camera the corrections were never recorded through is named, not silently swapped.
    with h5py.File(demos, "a") as f:
        for g in f["data"].values():
            g["obs/frontview_image"] = g["obs/agentview_image"][()]
    result = build("frontview", "front")
    assert result.exit_code == 2 and "collect with --view frontview" in " ".join(result.output.split())


def test_the_export_keeps_the_one_rule_its_rollouts_were_judged_by(tmp_path):
    """An MCM's labels follow the rule its rollouts were collected under; the export passes it on
    (`meta.json` failure_rule, then the checkpoint) only when it is one rule, known."""
    from support.mcm import write_correction_dataset

    from phoenix.correction_data import export_conversations

    def exported(dataset, **kwargs):
        export_conversations(dataset, tmp_path / "export", heldout=0.25, **kwargs)
        return json.loads((tmp_path / "export" / "meta.json").read_text())["failure_rule"]

    one = write_correction_dataset(tmp_path / "one", episodes=4, ticks=2, rule="opposite")
    assert exported(one) == "opposite"
    assert exported(one, rule="gripper") == "gripper"  # re-judged: the labels now follow that rule
    assert exported(write_correction_dataset(tmp_path / "old", episodes=4, ticks=2)) is None  # not recorded
    mixed = write_correction_dataset(tmp_path / "mixed", episodes=4, ticks=2, rule="opposite")
    with mixed.writer("more") as writer:
        record = mixed.records()[0]
        record.episode = "online-Lift-99"
        writer.add(record)
        writer.finish_episode("online-Lift-99", success=True, steps=8, rule="gripper")
    assert exported(mixed) is None


def test_export_sources_keeps_each_episode_on_its_side_of_the_split(tmp_path):
    """`--sources online` drops the expert ticks and nothing else: every online episode stays on
    the side it has in the full export, so one held-out set scores MCMs trained either way."""
    from dataclasses import replace

    from support.mcm import write_correction_dataset

    dataset = write_correction_dataset(tmp_path / "data", episodes=10, ticks=2)
    first = dataset.records()[0]
    with dataset.writer("demos") as writer:
        for e in range(6):
            episode = f"expert-Lift-{e}"
            writer.add(replace(first, episode=episode, source="expert", failure=False, corrected=first.proposal,
                               failure_type=None, reflection=None, goal=None))
            writer.finish_episode(episode, success=True, steps=4)
    cli = CliRunner()

    def export(name: str, *extra: str) -> tuple[dict, dict[str, set[str]]]:
        result = cli.invoke(app, ["corrections", "export", str(dataset.root), "--out", str(tmp_path / name),
                                  "--heldout", "0.3", *extra])
        assert result.exit_code == 0, result.output
        sides = {side: {c["id"].rsplit("-", 1)[0] for c in json.loads((tmp_path / name / f"{side}.json").read_text())}
                 for side in ("train", "heldout")}
        return json.loads((tmp_path / name / "meta.json").read_text()), sides

    meta_all, every = export("all")
    meta_online, online = export("online", "--sources", "online")
    assert meta_all["sources"] == ["expert", "online"] and meta_online["sources"] == ["online"]
    for side in ("train", "heldout"):
        assert online[side] == {e for e in every[side] if e.startswith("online-")}
    assert online["heldout"] and online["train"]
    # Unknown sources and sources the dataset lacks are named, and nothing is written.
    for bad, says in (("online,humans", "each one of"), ("phoenix", "holds no record of phoenix")):
        result = cli.invoke(app, ["corrections", "export", str(dataset.root), "--out", str(tmp_path / "bad"),
                                  "--sources", bad])
        assert result.exit_code == 2 and says in " ".join(result.output.split()), result.output
        assert not (tmp_path / "bad").exists()
