"""What a supervised fine-tuning run is given (`RunConfig`), what it returns (`TrainResult`)
and the error it raises when it cannot start or continue (`TrainingError`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from phoenix.mllm.presets import TrainPreset


class TrainingError(ValueError):
    """A training run that cannot start or continue; the message says why."""


@dataclass
class RunConfig:
    preset: TrainPreset
    out: Path
    purpose: str
    vocabulary_hash: str
    base: Path | None = None  # paper preset: the LLaVA checkpoint to adapt
    init_from: Path | None = None  # continue from an earlier checkpoint (lifelong learning)
    resume: bool = False
    overwrite: bool = False
    seed: int = 0
    max_steps: int | None = None  # stop early (tests, smoke runs); the schedule still uses epochs
    threads: int = 1  # 0: the cores idle at the start (`phoenix.threads.resolve_threads`)
    progress: bool = True
    tokenizer_corpus: Sequence[str] = ()  # extra text for the `cpu` tokenizer (e.g. the vocabulary)
    extra_meta: dict = field(default_factory=dict)
    # The tower pretraining classifies only the samples with one of these answers (None: every sample):
    # the MCM's turn-2 instructions, which its frame alone decides, not turn 1's verdicts, which need the proposal.
    tower_answers: frozenset[str] | None = None


@dataclass
class TrainResult:
    model_dir: Path
    steps: int
    total_steps: int
    final_loss: float
    val_loss: float | None
    seconds: float
    samples_per_s: float
    history: list[dict]
