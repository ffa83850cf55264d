"""MCM training data: the conversation export of a correction dataset
(`phoenix corrections export`), read back as samples with their images.

Every record gives a turn-1 sample (the question about its proposal, answered "No." or
"Yes. {reflection} I need to {goal}."); a failure also gives a turn-2 sample (the MPM question
about the goal, answered with the corrected instruction), each a single-turn sample over the same
frame, as the two turns are asked at run time. With `turn2="all"` every record whose oracle
instruction was recorded gives a turn-2 sample (the question about its goal, answered with the
oracle's instruction: what the corrector would have answered had it been asked there), so
turn 2 learns from every tick, not only from the few failures.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phoenix.mllm.batching import Sample
from phoenix.mllm.correction import NO, mcm_question, turn1_answer, turn2_human_turn
from phoenix.mllm.prompting import user_prompt
from phoenix.vocabulary import VOCABULARY, VOCABULARY_SIZE, vocabulary_hash


class MCMDataError(ValueError):
    """An export that cannot be used; the message names the file and entry."""


@dataclass(frozen=True)
class MCMItem:
    id: str
    episode: str
    image: np.ndarray
    task_text: str
    proposal: int
    failure: bool
    corrected: int
    goal: str | None
    reflection: str | None
    failure_type: str | None
    source: str
    mpm: str | None
    oracle: int | None = None  # the oracle look-ahead's instruction at this tick, when recorded
    previous: tuple[int, ...] = ()  # the instructions that ran at the ticks before (an export --history), oldest first

    def samples(self, turn2: str = "failures", turn2_history: bool = False, turn2_context: bool = False) -> list[Sample]:
        """Turn 1's sample, and turn 2's where it is asked; `turn2_history`: turn 2's question carries
        the instructions that ran too, as turn 1's does; `turn2_context`: a failure's turn 2 is asked
        after its first exchange (the other ticks' turn 2 of `turn2="all"` stay alone: they have no
        "Yes." answer to follow)."""
        shown = [VOCABULARY[i] for i in self.previous]
        question = mcm_question(self.task_text, VOCABULARY[self.proposal], shown)
        first = Sample(self.image, user_prompt(question), turn1_answer(self.failure, self.reflection, self.goal))
        if self.failure:
            answer = self.corrected
        elif turn2 == "all" and self.oracle is not None and self.goal:
            answer = self.oracle
        else:
            return [first]
        goal = self.goal or self.task_text
        context = (first.human, first.answer) if turn2_context and self.failure else None
        human = turn2_human_turn(goal, shown if turn2_history else (), context)
        return [first, Sample(self.image, human, VOCABULARY[answer])]


def read_export_meta(directory: Path) -> dict:
    path = Path(directory) / "meta.json"
    if not path.is_file():
        raise MCMDataError(f"{directory}: no meta.json; make the data with `phoenix corrections export DATASET --out DIR`")
    meta = json.loads(path.read_text())
    if meta.get("vocabulary_hash") != vocabulary_hash():
        raise MCMDataError(f"{path}: exported for another motion vocabulary")
    return meta


def load_items(directory: Path, split: str) -> list[MCMItem]:
    from PIL import Image

    directory = Path(directory)
    meta = read_export_meta(directory)
    root = Path(meta["image_root"])
    path = directory / f"{split}.json"
    if not path.is_file():
        raise MCMDataError(f"{path}: no such file")
    items = []
    for i, entry in enumerate(json.loads(path.read_text())):
        try:
            r = entry["record"]
            proposal, corrected = int(r["proposal"]), int(r["corrected"])
            oracle = None if r.get("oracle") is None else int(r["oracle"])
            previous = tuple(int(i) for i in r.get("previous") or ())
            if not all(0 <= i < VOCABULARY_SIZE for i in (proposal, corrected, oracle if oracle is not None else 0, *previous)):
                raise ValueError("instruction index out of range")
            with Image.open(root / entry["image"]) as img:
                image = np.asarray(img.convert("RGB"))
            items.append(MCMItem(str(entry["id"]), str(r["episode"]), image, str(r["task_text"]), proposal,
                                 bool(r["failure"]), corrected, r.get("goal"), r.get("reflection"), r.get("failure_type"),
                                 str(entry.get("source", "")), r.get("mpm"), oracle, previous))
        except (KeyError, TypeError, ValueError, OSError) as exc:
            raise MCMDataError(f"{path}: entry {i}: {type(exc).__name__}: {exc}") from None
    return items


def turn1_answers(items: list[MCMItem]) -> list[str]:
    """Every turn-1 answer seen: the scored decoding's candidates ("No." first)."""
    yes = sorted({turn1_answer(True, it.reflection, it.goal) for it in items if it.failure})
    return [NO, *yes]
