"""`phoenix train mpm`: fine-tune (paper) or train from scratch (cpu) the MPM on a dataset
built by `phoenix data mpm`. The loop itself is the shared `phoenix.mllm.training`."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from phoenix.mllm.presets import get_preset
from phoenix.mllm.training import RunConfig, Sample, TrainResult, saved_preset, train_mllm
from phoenix.vocabulary import VOCABULARY, vocabulary_hash
from services.mpm.data import load_split, read_dataset_meta


@dataclass(frozen=True)
class MPMTrainConfig:
    """One `phoenix train mpm` run. The options left None keep the preset's value (or, with
    `resume`, the value the run was started with)."""

    data: Path  # dataset directory from `phoenix data mpm`
    out: Path  # run directory: checkpoints/, model/, loss_curve.png, train_log.json
    preset: str = "cpu"  # cpu | paper (phoenix.mllm.presets)
    base: Path | None = None  # paper preset: the LLaVA-1.5 checkpoint to adapt
    init_from: Path | None = None  # start from an earlier MPM checkpoint (lifelong learning)
    resume: bool = False  # continue `out` from its latest checkpoint
    overwrite: bool = False  # replace a non-empty `out`
    epochs: int | None = None
    max_steps: int | None = None  # stop after this many optimizer steps
    batch_size: int | None = None  # global batch; also caps the micro-batch
    lr: float | None = None
    tower_pretrain_epochs: int | None = None  # cpu preset: classifier epochs of the new vision tower
    tower_lr_scale: float | None = None  # cpu preset: the tower's rate in the LLaVA stage, a fraction of lr
    seed: int = 0
    threads: int = 1  # torch CPU threads; 0: the cores idle at the start
    progress: bool = True  # progress bars


def train_mpm(config: MPMTrainConfig) -> TrainResult:
    data, out = Path(config.data), Path(config.out)
    meta = read_dataset_meta(data)
    # A resumed run keeps the schedule it was started with (epochs, batch, lr ...); options given
    # again on the command line still override it, e.g. --epochs to extend a finished run.
    start = (saved_preset(out) if config.resume else None) or get_preset(config.preset)
    preset = start.with_overrides(epochs=config.epochs, batch_size=config.batch_size, lr=config.lr,
                                  tower_pretrain_epochs=config.tower_pretrain_epochs, tower_lr_scale=config.tower_lr_scale)
    if config.batch_size is not None:
        preset = replace(preset, micro_batch_size=min(preset.micro_batch_size, config.batch_size))
    if preset.small_model is not None and preset.small_model.image_size != meta["image_size"]:
        # The small model is built at the dataset's image size (e.g. 64 px); patch size must divide it.
        preset = replace(preset, small_model=replace(preset.small_model, image_size=int(meta["image_size"])))
    train = [Sample(s.image, s.conversation.human, s.conversation.answer) for s in load_split(data, "train")]
    heldout = [Sample(s.image, s.conversation.human, s.conversation.answer) for s in load_split(data, "heldout")]
    cfg = RunConfig(
        preset=preset,
        out=out,
        purpose="mpm",
        vocabulary_hash=vocabulary_hash(),
        base=config.base,
        init_from=config.init_from,
        resume=config.resume,
        overwrite=config.overwrite,
        seed=config.seed,
        max_steps=config.max_steps,
        threads=config.threads,
        progress=config.progress,
        tokenizer_corpus=list(VOCABULARY),
        extra_meta={"data": str(data.resolve()), "image_size": meta["image_size"],
                    "camera": meta.get("camera", "agentview"),  # the view it learned from: the one it must be shown
                    "tasks": sorted({s["description"] for s in meta["sources"]})},
    )
    return train_mllm(cfg, train, heldout)
