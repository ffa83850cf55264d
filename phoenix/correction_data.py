"""The correction dataset: what the MCM learns from, from the paper's three sources and Phoenix's own runs.

A dataset is a directory:

    DIR/meta.json                 {"format": 1, "vocabulary_hash": ..., "task": ..., "sources": [...]}
    DIR/records/*.jsonl           one record per line (one file per writer: a worker, a source)
    DIR/episodes/*.jsonl          one line per *finished* episode; records of an episode that never
                                  finished (an interrupted run) are ignored, so a run resumes cleanly
    DIR/frames/<episode>/<tick>.png   the camera frame each record is about

Sources: `online` (MPM + policy rollouts, the corrector checks every tick and its fix is what
runs), `offline` (rollouts without intervention, annotated afterwards every N steps from the
stored state), `expert` (demonstration ticks, no failure, labelled with the same oracle
look-ahead that labels the others) and `phoenix` (rollouts where an MCM decides, as deployed, and
the corrector judges every tick without acting: the states the MCM's own decisions lead to, the
DAgger round an MCM needs after its first training). `corrector` says who judged: `script` or `human`.

The export is LLaVA conversation JSON with the chain of thought (turn 1: is anything wrong with
the proposal? -> "No." or "Yes. {reflection} I need to {goal}."; turn 2, failures only: the
MPM question about the goal -> the corrected instruction), split held-out by episode.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from phoenix.json_files import read_json
from phoenix.mllm.correction import mcm_question, turn1_answer
from phoenix.mllm.motion import mpm_question
from phoenix.mllm.prompting import user_prompt
from phoenix.vocabulary import VOCABULARY, VOCABULARY_SIZE, vocabulary_hash

FORMAT = 1
SOURCES = ("online", "offline", "expert", "phoenix")
ROLLOUT_SOURCES = ("online", "offline", "phoenix")  # the sources whose records are MPM proposals in rollouts
CORRECTORS = ("script", "human")


class CorrectionDataError(ValueError):
    """A dataset directory or record that cannot be used; the message names the file and field."""


@dataclass
class CorrectionRecord:
    task: str
    task_text: str
    episode: str  # unique within the dataset, e.g. "online-100003" or "expert-demo_7"
    tick: int
    step: int
    source: str  # online | offline | expert | phoenix
    image: str  # path of the frame, relative to the dataset directory
    proposal: int  # the instruction under judgement (the MPM's, or the demo's own for expert ticks)
    failure: bool
    corrected: int  # the instruction that should run: the proposal when there is no failure
    goal: str  # the correction goal: the expert's current subgoal
    corrector: str = "script"  # script | human
    failure_type: str | None = None
    reflection: str | None = None
    disagreement: str | None = None
    phase: str | None = None
    operator: str | None = None  # the person, when corrector is human
    mpm: str | None = None  # checkpoint ids that produced the episode
    policy: str | None = None
    seed: int | None = None
    oracle: int | None = None  # scripted records: the oracle look-ahead's instruction at this tick, failure or not
    extra: dict = field(default_factory=dict)

    def validate(self, where: str) -> "CorrectionRecord":
        def bad(name: str, why: str):
            raise CorrectionDataError(f"{where}: {name}: {why}")

        if self.source not in SOURCES:
            bad("source", f"must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if self.corrector not in CORRECTORS:
            bad("corrector", f"must be one of {', '.join(CORRECTORS)}, got {self.corrector!r}")
        for name in ("proposal", "corrected", "oracle"):
            value = getattr(self, name)
            if name == "oracle" and value is None:
                continue
            if not isinstance(value, int) or not 0 <= value < VOCABULARY_SIZE:
                bad(name, f"must be an instruction index 0..{VOCABULARY_SIZE - 1}, got {value!r}")
        if self.failure and not (self.reflection and self.goal):
            bad("reflection", "a failure needs a reflection and a goal")
        if not self.failure and self.corrected != self.proposal:
            bad("corrected", "without a failure the corrected instruction is the proposal")
        return self


def _read_jsonl(path: Path) -> Iterator[tuple[int, dict]]:
    with path.open() as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                yield n, json.loads(line)
            except json.JSONDecodeError:
                # A line cut by a kill mid-write is the last one; anything else is corruption.
                yield n, {"__corrupt__": line[:80]}


class CorrectionDataset:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    # -- writing --------------------------------------------------------------------------------
    @classmethod
    def create(cls, root: Path, task: str, source: str) -> "CorrectionDataset":
        """Open for appending; a new directory gets its meta.json, an existing one must match."""
        dataset = cls(root)
        meta_path = dataset.root / "meta.json"
        if meta_path.exists():
            meta = dataset.meta()
            if meta.get("vocabulary_hash") != vocabulary_hash():
                raise CorrectionDataError(f"{meta_path}: written for another motion vocabulary")
            if source not in meta["sources"]:
                meta["sources"].append(source)
            if task not in meta["tasks"]:
                meta["tasks"].append(task)
        else:
            meta = {"format": FORMAT, "vocabulary_hash": vocabulary_hash(), "tasks": [task], "sources": [source]}
        for sub in ("records", "episodes", "frames"):
            (dataset.root / sub).mkdir(parents=True, exist_ok=True)
        # Written whole and renamed: parallel collectors never leave a half-written meta.json.
        tmp = meta_path.with_name(f".meta.{os.getpid()}.json")
        tmp.write_text(json.dumps(meta, indent=1))
        os.replace(tmp, meta_path)
        return dataset

    def meta(self) -> dict:
        path = self.root / "meta.json"
        meta = read_json(path, CorrectionDataError, f"{self.root}: not a correction dataset (no meta.json)")
        if meta.get("format") != FORMAT:
            raise CorrectionDataError(f"{path}: format {meta.get('format')!r}, this reader knows {FORMAT}")
        return meta

    def frame_path(self, episode: str, tick: int, camera: str | None = None) -> Path:
        """The record's own frame; `camera` names an extra view kept beside it (`extra["views"]`)."""
        folder = self.root / "frames" / episode
        return (folder / camera if camera else folder) / f"{tick:05d}.png"

    def save_frame(self, episode: str, tick: int, image, camera: str | None = None) -> str:
        from PIL import Image

        path = self.frame_path(episode, tick, camera)
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(image).save(path)
        return str(path.relative_to(self.root))

    def writer(self, name: str) -> "RecordWriter":
        return RecordWriter(self, name)

    # -- reading --------------------------------------------------------------------------------
    def finished_episodes(self) -> dict[str, dict]:
        done: dict[str, dict] = {}
        for path in sorted((self.root / "episodes").glob("*.jsonl")):
            for _, row in _read_jsonl(path):
                if "episode" in row:
                    done[row["episode"]] = row
        return done

    def records(self, *, sources: Iterable[str] | None = None) -> list[CorrectionRecord]:
        """Every record of a finished episode (validated), optionally of some sources only."""
        self.meta()
        done = self.finished_episodes()
        wanted = set(sources) if sources is not None else None
        out: list[CorrectionRecord] = []
        known = set(CorrectionRecord.__dataclass_fields__)
        for path in sorted((self.root / "records").glob("*.jsonl")):
            for n, row in _read_jsonl(path):
                if "__corrupt__" in row or row.get("episode") not in done:
                    continue
                unknown = set(row) - known
                if unknown:
                    raise CorrectionDataError(f"{path}:{n}: unknown field(s) {sorted(unknown)}")
                try:
                    record = CorrectionRecord(**row)
                except TypeError as exc:
                    raise CorrectionDataError(f"{path}:{n}: {exc}") from None
                record.validate(f"{path}:{n}")
                if wanted is None or record.source in wanted:
                    out.append(record)
        return out


class RecordWriter:
    """Appends records and finished-episode lines, flushed as they are written."""

    def __init__(self, dataset: CorrectionDataset, name: str) -> None:
        self.dataset = dataset
        self._records = (dataset.root / "records" / f"{name}.jsonl").open("a")
        self._episodes = (dataset.root / "episodes" / f"{name}.jsonl").open("a")

    def add(self, record: CorrectionRecord) -> None:
        record.validate(f"record {record.episode}/{record.tick}")
        self._records.write(json.dumps(asdict(record)) + "\n")
        self._records.flush()

    def finish_episode(self, episode: str, **summary) -> None:
        self._episodes.write(json.dumps({"episode": episode, **summary}) + "\n")
        self._episodes.flush()

    def close(self) -> None:
        self._records.close()
        self._episodes.close()

    def __enter__(self) -> "RecordWriter":
        return self

    def __exit__(self, *_) -> None:
        self.close()


# -- balance, counts, export ------------------------------------------------------------------------
def balance(records: list[CorrectionRecord], cap: float = 3.0, seed: int = 0) -> list[CorrectionRecord]:
    """Cap over-represented failure types (as the paper balances its correction data): no failure
    type keeps more than `cap` times the median count of the failure types; "no failure" records
    are capped at the number of failure records kept. Chosen at random, seeded."""
    rng = random.Random(seed)
    failures = [r for r in records if r.failure]
    by_type: dict[str, list[CorrectionRecord]] = {}
    for r in failures:
        by_type.setdefault(r.failure_type or "unknown", []).append(r)
    if by_type:
        counts = sorted(len(v) for v in by_type.values())
        limit = max(1, int(cap * counts[len(counts) // 2]))
        kept = [r for group in by_type.values() for r in (rng.sample(group, limit) if len(group) > limit else group)]
    else:
        kept = []
    negatives = [r for r in records if not r.failure]
    if kept and len(negatives) > len(kept):
        negatives = rng.sample(negatives, len(kept))
    return sorted(kept + negatives, key=lambda r: (r.episode, r.tick))


def counts(records: list[CorrectionRecord]) -> dict[str, Counter]:
    return {
        "source": Counter(r.source for r in records),
        "task": Counter(r.task for r in records),
        "failure_type": Counter(r.failure_type or "no failure" for r in records),
        "corrector": Counter(r.corrector for r in records),
    }


@dataclass
class DeciderScore:
    """How a decider (the phoenix source's MCM) did against the corrector that labelled its ticks."""

    failures: int = 0  # the corrector's failures
    caught: int = 0  # of them, flagged by the decider
    fixed: int = 0  # of those, with the corrector's instruction
    fine: int = 0  # the corrector's non-failures
    false_alarms: int = 0  # of them, flagged by the decider

    def add(self, record: CorrectionRecord) -> None:
        flagged = bool(record.extra["decider_failure"])
        if record.failure:
            self.failures += 1
            self.caught += flagged
            self.fixed += flagged and int(record.extra["decided"]) == record.corrected
        else:
            self.fine += 1
            self.false_alarms += flagged


def decider_scores(records: list[CorrectionRecord]) -> dict[str, DeciderScore]:
    """Per failure type (the corrector's; "no failure" holds the false alarms) and "all": the
    decider's recall and fix accuracy on the records it ran (those with `extra["decided"]`)."""
    scores: dict[str, DeciderScore] = {}
    for r in records:
        if "decided" not in r.extra or "decider_failure" not in r.extra:
            continue
        for key in ("all", r.failure_type or "no failure"):
            scores.setdefault(key, DeciderScore()).add(r)
    return scores


def mcm_answer(record: CorrectionRecord) -> str:
    """Turn 1's answer: "No." or "Yes. {reflection} I need to {goal}."."""
    return turn1_answer(record.failure, record.reflection, record.goal)


def executed(record: CorrectionRecord) -> int:
    """The instruction that ran at this record's tick: the decider's (`extra["decided"]`, the
    phoenix source's MCM), else an online record's correction (the corrector's fix is what runs
    there), else the proposal (offline and expert ticks run what was proposed)."""
    if "decided" in record.extra:
        return int(record.extra["decided"])
    return record.corrected if record.source == "online" else record.proposal


def earlier_instructions(records: list[CorrectionRecord], history: int) -> dict[tuple[str, int], list[int]]:
    """(episode, tick) -> the instructions that ran at the `history` ticks before, oldest first,
    as far back as the episode's records go without a gap (offline records, every N-th step, have
    none; an episode's first ticks have fewer): what an MCM with a history is shown at run time."""
    ran = {(r.episode, r.tick): executed(r) for r in records}
    out = {}
    for r in records:
        before = []
        for tick in range(r.tick - 1, r.tick - 1 - history, -1):
            if (r.episode, tick) not in ran:
                break
            before.append(ran[(r.episode, tick)])
        out[(r.episode, r.tick)] = before[::-1]
    return out


def record_image(record: CorrectionRecord, camera: str | None, own_camera: str | None = None) -> str | None:
    """The dataset-relative frame of `record` through `camera`: its own frame when `camera` is None
    or the one the dataset was recorded through (`own_camera`), else the extra view kept beside
    it (collect `--view`); None when it has neither."""
    return record.image if camera in (None, own_camera) else record.extra.get("views", {}).get(camera)


def conversation(record: CorrectionRecord, camera: str | None = None, previous: list[int] | None = None) -> dict:
    """One LLaVA-format sample: the chain of thought over one frame (the record's own, or its
    extra view `camera`); `previous`, the instructions that ran before (an export `--history`),
    go into turn 1's question."""
    previous = previous or []
    question = mcm_question(record.task_text, VOCABULARY[record.proposal], [VOCABULARY[i] for i in previous])
    turns = [
        {"from": "human", "value": user_prompt(question)},
        {"from": "gpt", "value": mcm_answer(record)},
    ]
    if record.failure:
        turns += [
            {"from": "human", "value": mpm_question(record.goal)},  # LLaVA: the image only in turn 1
            {"from": "gpt", "value": VOCABULARY[record.corrected]},
        ]
    # The record's fields ride along (LLaVA's loader ignores extra keys): the MCM trainer and its
    # evaluation read them instead of parsing the text back.
    fields = {k: getattr(record, k) for k in ("task", "task_text", "episode", "tick", "proposal", "failure",
                                               "corrected", "goal", "reflection", "failure_type", "disagreement",
                                               "corrector", "mpm", "policy", "oracle")}
    fields["previous"] = previous
    image = record_image(record, camera)
    return {"id": f"{record.episode}-{record.tick}", "image": image, "conversations": turns,
            "source": record.source, "record": fields}


# Named in each export's meta.json: exports with another split (the shuffle before session 36) may
# hold out of one export what another trains on, so tools re-export rather than mix them.
SPLIT = "episode_draw"


def _episode_draw(episode: str, seed: int) -> float:
    """A number in [0, 1) fixed by the episode's id and the seed alone (not Python's salted hash)."""
    digest = hashlib.sha256(f"{seed}:{episode}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def split_by_episode(records: list[CorrectionRecord], heldout: float = 0.2, seed: int = 0
                     ) -> tuple[list[CorrectionRecord], list[CorrectionRecord]]:
    """(train, held-out): whole episodes go to one side, so no held-out frame has a training twin.

    An episode is held out when its own draw (`_episode_draw`) falls under `heldout`, so its side
    never depends on the other episodes: adding episodes or a source to a dataset leaves every
    episode where it was, and a model trained on one export can be evaluated on another export's
    held-out side of the same dataset. (Until session 36 the split shuffled the episode list, and 489
    of the 914 records held out of an 80-episode export were training records of its 160-episode
    extension.) Per source, so online, offline and expert episodes are all held out in about that
    proportion; a source with two or more episodes keeps at least one on each side, which moves an
    episode only when a tiny source's draw put all of them, or none, on one side."""
    held: set[str] = set()
    for source in sorted({r.source for r in records}):
        draws = {e: _episode_draw(e, seed) for e in {r.episode for r in records if r.source == source}}
        if len(draws) < 2 or heldout <= 0:
            continue
        episodes = sorted(draws, key=draws.__getitem__)
        out = [e for e in episodes if draws[e] < heldout]
        held.update(out or episodes[:1])
        if len(out) == len(episodes):
            held.discard(episodes[-1])
    return [r for r in records if r.episode not in held], [r for r in records if r.episode in held]


def rejudge(records: list[CorrectionRecord], kinds: set[str]) -> list[CorrectionRecord]:
    """Scripted records under another failure rule, from their recorded disagreement kind: a
    failure whose kind is not in `kinds` becomes "no failure" (its proposal stands); a record whose
    kind is in `kinds` but was not judged a failure when collected is dropped (its fix and
    reflection were never recorded). A person's records are kept as they are."""
    from dataclasses import replace

    out = []
    for r in records:
        if r.corrector != "script" or r.disagreement is None:
            out.append(r)
        elif r.disagreement in kinds:
            if r.failure:
                out.append(r)
        else:
            out.append(replace(r, failure=False, corrected=r.proposal, failure_type=None, reflection=None))
    return out


def export_conversations(dataset: CorrectionDataset, out: Path, *, heldout: float = 0.2, seed: int = 0,
                         do_balance: bool = False, rule: str | None = None, camera: str | None = None,
                         history: int = 0, sources: Sequence[str] | None = None) -> dict[str, int]:
    """`train.json` and `heldout.json` in LLaVA's conversation format, images relative to the
    dataset directory (recorded in `meta.json` of `out`). `sources` keeps only those sources'
    records (None: all); since each episode's side of the split is its own draw, the episodes
    kept stay on the side they have in the full export. `rule` ('all' or kinds) re-judges the
    scripted records from their recorded disagreement (`rejudge`). `camera` exports an extra view
    (`collect --view`) instead of the records' own frames; records without it are left out and
    counted (`without_view`), as demo ticks are: a demo file holds only its recorded cameras.
    `history` K puts the instructions that ran at the K ticks before each record into its
    question (`earlier_instructions`, from every record, before balancing drops any)."""
    if history < 0:
        raise CorrectionDataError(f"history: a number of ticks >= 0, got {history}")
    records = dataset.records()
    before = earlier_instructions(records, history) if history else {}
    if sources is not None:
        records = of_sources(records, sources)
    without_view = 0
    if camera is not None:
        kept = [r for r in records if camera in r.extra.get("views", {})]
        without_view = len(records) - len(kept)
        if not kept:
            raise CorrectionDataError(f"{dataset.root}: no record has the view {camera!r} (collect with --view {camera})")
        records = kept
    if rule is not None:
        from phoenix.failures import DISAGREEMENTS

        records = rejudge(records, set(DISAGREEMENTS) if rule == "all" else {k.strip() for k in rule.split(",")})
    if do_balance:
        records = balance(records, seed=seed)
    train, held = split_by_episode(records, heldout, seed)
    failure_rule = rule if rule is not None else recorded_rule(dataset, records)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "train.json").write_text(json.dumps([conversation(r, camera, before.get((r.episode, r.tick))) for r in train],
                                               indent=1))
    (out / "heldout.json").write_text(json.dumps([conversation(r, camera, before.get((r.episode, r.tick))) for r in held],
                                                 indent=1))
    (out / "meta.json").write_text(json.dumps({"image_root": str(dataset.root.resolve()), "vocabulary_hash": vocabulary_hash(),
                                               "train": len(train), "heldout": len(held), "balanced": do_balance,
                                               "camera": camera or dataset.meta().get("camera", "agentview"),
                                               "without_view": without_view, "history": history,
                                               "failure_rule": failure_rule, "split": SPLIT,
                                               "sources": sorted({r.source for r in train + held})}, indent=1))
    return {"train": len(train), "heldout": len(held), "without_view": without_view, "failure_rule": failure_rule}


def of_sources(records: list[CorrectionRecord], sources: Sequence[str]) -> list[CorrectionRecord]:
    """The records of these sources; CorrectionDataError if one is unknown or none is held."""
    unknown = sorted(set(sources) - set(SOURCES))
    if unknown or not sources:
        raise CorrectionDataError(f"each one of {', '.join(SOURCES)}, got {', '.join(unknown) or 'none'}")
    kept = [r for r in records if r.source in sources]
    if not kept:
        present = ", ".join(sorted({r.source for r in records})) or "none"
        raise CorrectionDataError(f"the dataset holds no record of {', '.join(sources)} (it holds: {present})")
    return kept


def recorded_rule(dataset: CorrectionDataset, records: list[CorrectionRecord]) -> str | None:
    """The one failure rule the scripted corrector applied to these records' rollout episodes
    (`collect` keeps it with each episode), or None: no rollout, a human's labels, an episode from
    before the rule was kept, or episodes judged under different rules."""
    scripted = {r.episode for r in records if r.source != "expert"}
    if not scripted or any(r.corrector != "script" for r in records if r.episode in scripted):
        return None
    finished = dataset.finished_episodes()
    rules = {finished.get(episode, {}).get("rule") for episode in scripted}
    return rules.pop() if len(rules) == 1 and None not in rules else None
