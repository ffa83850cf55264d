"""A synthetic correction task a tiny MCM learns in a minute: four image classes (support.mpm),
each with its right instruction; a proposal is either right (no failure) or the class's one
wrong instruction (a failure with the class's failure type, reflection and goal)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from phoenix.correction_data import CorrectionDataset, CorrectionRecord, export_conversations
from phoenix.failures import reflection
from phoenix.vocabulary import index_of
from support.mpm import CLASS_ANSWERS, class_image

TASK_TEXT = "lift the red cube"
WRONG = (  # the one wrong proposal of each class, and why it is wrong
    ("I need to move arm backward with gripper open.", "not_above_object", "grasp the red cube"),
    ("I need to move arm upward with gripper closed.", "not_above_object", "grasp the red cube"),
    ("I need to move arm downward with gripper open.", "not_closing", "grasp the red cube"),
    ("I need to move arm upward with gripper open.", "overshooting", "lift the red cube"),
)


def write_correction_dataset(root: Path, episodes: int = 8, ticks: int = 8, seed: int = 0,
                             failure_rate: float = 0.5, rule: str | None = None) -> CorrectionDataset:
    """`rule`: the failure rule kept with each episode, as `corrections collect` keeps its own."""
    rng = np.random.default_rng(seed)
    dataset = CorrectionDataset.create(root, "Lift", "online")
    with dataset.writer("synthetic") as writer:
        for e in range(episodes):
            episode = f"online-Lift-{e}"
            for t in range(ticks):
                k = int(rng.integers(4))
                image = dataset.save_frame(episode, t, class_image(k, rng=rng))
                right = index_of(CLASS_ANSWERS[k])
                failure = bool(rng.random() < failure_rate)
                wrong, kind, goal = WRONG[k]
                proposal = index_of(wrong) if failure else right
                writer.add(CorrectionRecord(
                    task="Lift", task_text=TASK_TEXT, episode=episode, tick=t, step=4 * t, source="online", image=image,
                    proposal=proposal, failure=failure, corrected=right, goal=goal,
                    failure_type=kind if failure else None, reflection=reflection(kind, goal) if failure else None,
                    mpm="mpm-test", policy="policy-test",
                ))
            writer.finish_episode(episode, success=True, steps=4 * ticks, **({"rule": rule} if rule else {}))
    return dataset


def write_mcm_export(root: Path, **kwargs) -> Path:
    dataset = write_correction_dataset(root / "dataset", **kwargs)
    export_conversations(dataset, root / "export", heldout=0.25)
    return root / "export"


def train_tiny_mcm(out: Path, export: Path, steps: int = 240) -> Path:
    from support.mpm import tiny_preset

    from services.mcm.training import MCMTrainConfig, train_mcm

    preset = tiny_preset(epochs=400, tower_pretrain_epochs=0)
    return train_mcm(MCMTrainConfig(export, out, train_preset=preset, max_steps=steps, overwrite=True, progress=False,
                                    image_size=32)).model_dir


def record_turn2_questions(monkeypatch) -> tuple[list[str], object]:
    """`correct()` made to answer "Yes." and take turn 2 from a fake that records the human turn
    it is asked (and answers instruction 9): the questions list, and the scorer to pass."""
    from types import SimpleNamespace

    import phoenix.mllm.correction as correction
    from phoenix.mllm.decoding import CandidateScores
    from phoenix.mllm.motion import mpm_human_turn

    asked: list[str] = []

    def fake_predict(mllm, image, task, decoding, max_new_tokens, snap=None, scorer=None, human_turn=None):
        asked.append(human_turn or mpm_human_turn(task))
        return SimpleNamespace(index=9)

    def yes(mllm, image, turn, candidates, skip_below=None):  # "Yes." far likelier than "No."
        return CandidateScores(np.array([-9.0, -0.1]), np.array([0.0, 1.0]), 10, np.array([2, 9]))

    monkeypatch.setattr(correction, "predict_motion", fake_predict)
    return asked, yes
