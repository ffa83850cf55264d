"""`phoenix train mpm`: fine-tune (paper) or train from scratch (cpu) the MPM on a dataset
built by `phoenix data mpm`. The loop itself is the shared `phoenix.mllm.training`."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from phoenix.mllm.presets import get_preset
from phoenix.mllm.training import RunConfig, Sample, TrainResult, saved_preset, train_mllm
from phoenix.vocabulary import VOCABULARY, vocabulary_hash
from services.mpm.data import load_split, read_dataset_meta


def train_mpm(
    data: Path,
    out: Path,
    preset_name: str = "cpu",
    base: Path | None = None,
    init_from: Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    epochs: int | None = None,
    max_steps: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    seed: int = 0,
    threads: int = 1,
    progress: bool = True,
    preset_overrides: dict | None = None,
) -> TrainResult:
    meta = read_dataset_meta(data)
    # A resumed run keeps the schedule it was started with (epochs, batch, lr ...); options given
    # again on the command line still override it, e.g. --epochs to extend a finished run.
    start = (saved_preset(out) if resume else None) or get_preset(preset_name)
    preset = start.with_overrides(epochs=epochs, batch_size=batch_size, lr=lr, **(preset_overrides or {}))
    if batch_size is not None:
        preset = replace(preset, micro_batch_size=min(preset.micro_batch_size, batch_size))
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
        base=base,
        init_from=init_from,
        resume=resume,
        overwrite=overwrite,
        seed=seed,
        max_steps=max_steps,
        threads=threads,
        progress=progress,
        tokenizer_corpus=list(VOCABULARY),
        extra_meta={"data": str(Path(data).resolve()), "image_size": meta["image_size"],
                    "tasks": sorted({s["description"] for s in meta["sources"]})},
    )
    return train_mllm(cfg, train, heldout)
