"""`phoenix train mcm`: the MCM on a correction export, through the shared MLLM trainer."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from phoenix.mllm.presets import TrainPreset, get_preset
from phoenix.mllm.training import RunConfig, TrainResult, saved_preset, train_mllm
from phoenix.vocabulary import VOCABULARY, vocabulary_hash
from services.mcm.data import MCMDataError, load_items, read_export_meta, turn1_answers


TOWER_TARGETS = ("answers", "instructions")


@dataclass(frozen=True)
class MCMTrainConfig:
    """One `phoenix train mcm` run; options left None keep the preset's (or resumed run's) value."""

    data: Path  # a directory from `phoenix corrections export`
    out: Path
    preset: str = "cpu"
    base: Path | None = None  # paper preset: the LLaVA-1.5 checkpoint to adapt
    init_from: Path | None = None  # start from an MLLM checkpoint whose tokenizer covers the MCM's text
    resume: bool = False
    overwrite: bool = False
    epochs: int | None = None
    max_steps: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    tower_pretrain_epochs: int | None = None
    tower_lr_scale: float | None = None
    seed: int = 0
    threads: int = 1  # 0: the cores idle at the start
    progress: bool = True
    train_preset: TrainPreset | None = None  # a preset built in Python, in place of the named one
    image_size: int = 64  # frames are resized to this (centre crop, bicubic), as the MPM's data is
    turn2: str = "failures"  # failures (the paper's) | all: every tick with a recorded oracle instruction
    turn2_history: bool = False  # turn 2's question carries the export's history too (turn 1's always does)
    turn2_context: bool = False  # a failure's turn 2 is asked after its first exchange (LLaVA's multi-turn layout)
    # What the tower pretraining classifies: every sample's answer, or turn 2's instructions only (what the
    # frame calls for; turn 1's verdict depends on the proposal, which the tower never sees).
    tower_targets: str = "answers"  # answers | instructions


def _check_tokenizer_covers(init_from: Path, texts: list[str]) -> None:
    """Starting from another checkpoint (the MPM) keeps its tokenizer: it must spell the MCM's text."""
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(str(init_from))
    unk = tokenizer.unk_token_id
    missing = [t for t in texts if unk is not None and unk in tokenizer(t, add_special_tokens=False)["input_ids"]]
    if missing:
        raise MCMDataError(
            f"--init-from {init_from}: its tokenizer cannot spell {len(missing)} of the MCM's texts (e.g. {missing[0]!r}); "
            "train from scratch, or from a checkpoint whose tokenizer was trained on both texts")


def resized(item, size: int):
    from dataclasses import replace as with_image

    from phoenix.mllm.images import square_resize

    return item if item.image.shape[:2] == (size, size) else with_image(item, image=square_resize(item.image, size))


def train_mcm(config: MCMTrainConfig) -> TrainResult:
    data, out = Path(config.data), Path(config.out)
    meta = read_export_meta(data)
    train_items, held_items = load_items(data, "train"), load_items(data, "heldout")
    if not train_items:
        raise MCMDataError(f"{data}/train.json: no training records")
    start = (saved_preset(out) if config.resume else None) or config.train_preset or get_preset(config.preset)
    preset = start.with_overrides(epochs=config.epochs, batch_size=config.batch_size, lr=config.lr,
                                  tower_pretrain_epochs=config.tower_pretrain_epochs, tower_lr_scale=config.tower_lr_scale)
    if config.batch_size is not None:
        preset = replace(preset, micro_batch_size=min(preset.micro_batch_size, config.batch_size))
    size = config.image_size
    train_items = [resized(it, size) for it in train_items]
    held_items = [resized(it, size) for it in held_items]
    if preset.small_model is not None and preset.small_model.image_size != size:
        preset = replace(preset, small_model=replace(preset.small_model, image_size=size))
    if config.turn2 not in ("failures", "all"):
        raise MCMDataError(f"turn2: failures or all, got {config.turn2!r}")
    if config.turn2_history and not int(meta.get("history", 0)):
        raise MCMDataError(f"{data}: --turn2-history needs an export with a history (corrections export --history K)")
    if config.turn2_history and config.turn2_context:
        raise MCMDataError("--turn2-history and --turn2-context: choose one (in the conversation, turn 1's question "
                           "already shows the history)")
    if config.tower_targets not in TOWER_TARGETS:
        raise MCMDataError(f"tower_targets: {' or '.join(TOWER_TARGETS)}, got {config.tower_targets!r}")
    if config.tower_targets == "instructions" and config.turn2 != "all":
        raise MCMDataError("--tower-targets instructions needs --turn2 all (the failures alone leave the tower "
                           "a fraction of the frames)")
    asked = {"turn2_history": config.turn2_history, "turn2_context": config.turn2_context}
    train = [s for it in train_items for s in it.samples(config.turn2, **asked)]
    # held-out loss stays the paper's two turns (turn 2 on the failures), asked as the model is asked
    heldout = [s for it in held_items for s in it.samples(**asked)]
    answers = turn1_answers(train_items)
    if len(answers) == 1:  # only "No.": scored decoding would have nothing to choose but it
        raise MCMDataError(f"{data}: none of its {len(train_items)} training records is a failure, so an MCM trained "
                           "on it could never flag one; collect more episodes, or check the failure rule they were "
                           "judged by (corrections collect --correct-kinds)")
    if config.init_from is not None:
        _check_tokenizer_covers(config.init_from, [s.human for s in train[:200]] + answers)
    cfg = RunConfig(
        preset=preset, out=out, purpose="mcm", vocabulary_hash=vocabulary_hash(), base=config.base,
        init_from=config.init_from, resume=config.resume, overwrite=config.overwrite, seed=config.seed,
        max_steps=config.max_steps, threads=config.threads, progress=config.progress,
        tokenizer_corpus=list(VOCABULARY) + answers,
        tower_answers=frozenset(VOCABULARY) if config.tower_targets == "instructions" else None,
        extra_meta={
            "data": str(data.resolve()), "image_size": size, "turn1_answers": answers,
            "camera": meta.get("camera", "agentview"), "turn2": config.turn2,  # the view it learned from: the one it must be shown
            "history": int(meta.get("history", 0)),  # earlier instructions its question carries: the loop must send them
            "turn2_history": config.turn2_history, "turn2_context": config.turn2_context,
            "tower_targets": config.tower_targets,
            "failure_rule": meta.get("failure_rule"),  # the rule its labels follow: the judge of its verdicts
            "tasks": sorted({it.task_text for it in train_items}),
            "mpm": sorted({it.mpm for it in train_items if it.mpm}),  # the MPM(s) whose mistakes it learned
            "train_records": meta.get("train"), "heldout_records": meta.get("heldout"),
        },
    )
    return train_mllm(cfg, train, heldout)
