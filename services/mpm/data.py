"""`phoenix data mpm`: annotated demonstrations -> LLaVA conversation JSON + images.

One sample per 5 Hz tick (steps 0, 4, 8, ... of each demo; the window is the file's
`motion_window`): the upright image of `camera` (agentview by default; the checkpoint trained on
the dataset records it, and the closed loop shows the MPM that camera) at the MLLM's image size, the question
`<image>\\nSuppose you are the robot to {task}, what would you do next?` and the tick's
instruction. The held-out split is by demonstration, never by frame: neighbouring frames
of one demo look alike, and a frame split would leak them.

Images come from the demos' stored `obs/<camera>_image`, resized with PIL (bicubic) to the
image size. Re-rendering from the stored simulator states would need the simulator, which
this service may not import; so demos smaller than the image size are upsampled and the
dataset records it (`upscaled`) — collect demos at `--image-size` >= the MLLM's to avoid it.

Layout of OUT: train.json, heldout.json (LLaVA format, plus motion_index/task/demo/step),
images/<file>/<demo>/<step>.png, dataset.json (vocabulary hash, sources, split, counts).
"""

from __future__ import annotations

import json
import random
import shutil
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import h5py
import numpy as np
from PIL import Image
from tqdm import tqdm

from phoenix.annotation import DEFAULT_WINDOW
from phoenix.mllm.conversations import Conversation, write_conversations
from phoenix.mllm.images import square_resize
from phoenix.robomimic_io import DatasetError, demo_keys, open_data_group, open_dataset, read_env_args, read_vocabulary
from phoenix.vocabulary import VOCABULARY, VOCABULARY_SIZE, vocabulary_hash
from phoenix.mllm.motion import mpm_human_turn

DATASET_FILE = "dataset.json"
SPLITS = ("train", "heldout")


@dataclass(frozen=True)
class BuildConfig:
    demos: tuple[Path, ...]
    out: Path
    image_size: int = 64
    heldout_fraction: float = 0.2
    seed: int = 0
    camera: str = "agentview"
    train_stride: int | None = None  # None: the ticks; 1: every step (more, correlated, frames)
    task_text: str | None = None  # for files whose env_args carry no task description
    overwrite: bool = False
    labels: str = "motion_index"  # or e.g. motion_index_oracle (`phoenix demos relabel`)
    # Correction datasets (`phoenix corrections collect`) whose online/offline records join the
    # training split with their corrected instruction: the paper's co-trained MPM (Table 2's
    # control), which learns the corrections without an MCM. Held-out stays the demos' ticks.
    corrections: tuple[Path, ...] = ()
    # Per-file exceptions, keyed by the path as given in `demos` (lifelong learning: its rollouts
    # all train under their own labels; the expert demos' training frames are subsampled to a mix).
    files: Mapping[str, FileOptions] = field(default_factory=dict)
    # Each demo frame labelled with the instruction of the step `label_lead` later (the last step's
    # past the end): an MPM for the realtime clock, whose chunk starts `plan lead` steps after the
    # frame it was planned on (benchmarks/planning_lag.py). 0: the frame's own instruction.
    label_lead: int = 0

    def options(self, path: Path) -> FileOptions:
        return self.files.get(str(path), FileOptions())


@dataclass(frozen=True)
class FileOptions:
    """How one demo file of a build differs from the build's defaults."""

    labels: str | None = None  # its per-step label dataset (None: the build's `labels`)
    heldout: bool = True  # False: every demo of it trains (none held out)
    train_samples: int | None = None  # keep a seeded choice of this many of its training frames


@dataclass
class SourceSummary:
    path: str
    task: str
    description: str
    demos: int
    heldout_demos: list[str]
    image_size: int
    upscaled: bool
    train_samples: int = 0


@dataclass
class BuildSummary:
    out: str
    vocabulary_hash: str
    image_size: int
    counts: dict[str, int]
    histogram: dict[str, dict[int, int]]
    sources: list[SourceSummary] = field(default_factory=list)
    seconds: float = 0.0


def _file_description(data: h5py.Group, path: Path, override: str | None) -> tuple[str, str]:
    """(task name, task description) from the file's env_args, or the override."""
    env_args = read_env_args(data)
    task = env_args["phoenix"].get("task") or env_args.get("env_name") or path.stem
    description = override or env_args["phoenix"].get("description")
    if not description or not description.strip():
        raise DatasetError(f"{path}: env_args carry no task description; pass --task-text")
    return str(task), description.strip()


def _check_vocabulary(data: h5py.Group, path: Path) -> None:
    stored_hash = data.attrs.get("motion_vocabulary_hash")
    vocabulary = read_vocabulary(data)
    if stored_hash is None and vocabulary is None:
        raise DatasetError(f"{path}: no motion annotation; run `phoenix annotate {path}` first")
    if (stored_hash is not None and str(stored_hash) != vocabulary_hash()) or (
        vocabulary is not None and list(vocabulary) != list(VOCABULARY)
    ):
        raise DatasetError(
            f"{path}: annotated with another motion vocabulary (hash {stored_hash}, ours {vocabulary_hash()}); "
            "re-annotate it with `phoenix annotate`"
        )


def split_demos(keys: list[str], fraction: float, seed: int, path: Path) -> set[str]:
    """The held-out demos of one file: a seeded choice of round(fraction * n), at least one."""
    if fraction <= 0 or len(keys) < 2:
        return set()
    n = min(len(keys) - 1, max(1, round(fraction * len(keys))))
    rng = random.Random(f"{seed}:{path.name}")
    return set(rng.sample(keys, n))


def _prepare_out(cfg: BuildConfig) -> None:
    if cfg.out.exists() and any(cfg.out.iterdir()):
        if not cfg.overwrite:
            raise DatasetError(f"{cfg.out} is not empty; pass --overwrite to replace it")
        if not (cfg.out / DATASET_FILE).is_file():
            raise DatasetError(f"{cfg.out} holds files that are not an MPM dataset; refusing to overwrite it")
        shutil.rmtree(cfg.out)
    cfg.out.mkdir(parents=True, exist_ok=True)


def _correction_samples(root: Path, cfg: BuildConfig, train: list[Conversation]) -> int:
    """Append the rollout records of a correction dataset (frame -> corrected instruction), each
    through the MPM's camera: the records' own frames or the extra view collected beside them."""
    from phoenix.correction_data import ROLLOUT_SOURCES, CorrectionDataError, CorrectionDataset, record_image

    dataset = CorrectionDataset(root)
    try:
        records = dataset.records(sources=ROLLOUT_SOURCES)
        own_camera = dataset.meta().get("camera", "agentview")
    except CorrectionDataError as exc:
        raise DatasetError(str(exc)) from None
    images = [record_image(r, cfg.camera, own_camera) for r in records]
    if records and not any(images):
        raise DatasetError(f"{root}: no rollout record has a frame through camera {cfg.camera!r} (its frames are "
                           f"{own_camera!r}; collect with --view {cfg.camera})")
    folder = cfg.out / "images" / f"corrections-{root.name}"
    folder.mkdir(parents=True, exist_ok=True)
    added = 0
    for r, image_path in zip(records, images):
        if image_path is None:  # no frame through this camera: left out, as demo ticks of other cameras are
            continue
        rel = f"images/corrections-{root.name}/{r.episode}-{r.tick:05d}.png"
        with Image.open(root / image_path) as im:
            image = np.asarray(im.convert("RGB"), np.uint8)
        Image.fromarray(square_resize(image, cfg.image_size)).save(cfg.out / rel, compress_level=1)
        train.append(Conversation(
            id=f"corrections/{r.episode}/{r.tick}", image=rel, human=mpm_human_turn(r.task_text),
            answer=VOCABULARY[r.corrected],
            extra={"motion_index": r.corrected, "task": r.task, "demo": f"corrections/{r.episode}", "step": r.step,
                   "tick": True, "correction": r.failure},
        ))
        added += 1
    return added


def _chosen_train_frames(data: h5py.Group, keys: list[str], heldout: set[str], label_key: str, cfg: BuildConfig,
                         path: Path, count: int | None) -> set[tuple[str, int]] | None:
    """A seeded choice of `count` of a file's training frames (None: all of them)."""
    if count is None:
        return None
    window = int(data.attrs.get("motion_window", DEFAULT_WINDOW))
    stride = cfg.train_stride or window
    frames = [(key, step) for key in keys if key not in heldout and label_key in data[key]
              for step in range(0, len(data[key][label_key]), stride)]
    return set(random.Random(f"{cfg.seed}:train:{path.name}").sample(frames, min(count, len(frames))))


def build_mpm_dataset(cfg: BuildConfig, progress: bool = True) -> BuildSummary:
    if not cfg.demos:
        raise DatasetError("no demonstration files given")
    if not 0 <= cfg.heldout_fraction < 1:
        raise DatasetError(f"heldout fraction must be in [0, 1), got {cfg.heldout_fraction}")
    if not 8 <= cfg.image_size <= 1024:
        raise DatasetError(f"image size must be in 8..1024, got {cfg.image_size}")
    for path in cfg.demos:
        if not Path(path).is_file():
            raise DatasetError(f"{path}: no such file")
    stems = [Path(p).stem for p in cfg.demos]
    if len(set(stems)) != len(stems):
        raise DatasetError(f"demo files must have distinct names (they name the image folders): {stems}")
    _prepare_out(cfg)
    start = time.perf_counter()
    samples: dict[str, list[Conversation]] = {s: [] for s in SPLITS}
    summary = BuildSummary(str(cfg.out), vocabulary_hash(), cfg.image_size, {}, {})
    for path in map(Path, cfg.demos):
        with open_dataset(path) as f:
            data = open_data_group(f, path)
            _check_vocabulary(data, path)
            task, description = _file_description(data, path, cfg.task_text)
            turn = mpm_human_turn(description)
            window = int(data.attrs.get("motion_window", DEFAULT_WINDOW))
            keys = demo_keys(data)
            if not keys:
                raise DatasetError(f"{path}: 'data' has no demo_* groups")
            options = cfg.options(path)
            label_key = options.labels or cfg.labels
            heldout = split_demos(keys, cfg.heldout_fraction, cfg.seed, path) if options.heldout else set()
            chosen = _chosen_train_frames(data, keys, heldout, label_key, cfg, path, options.train_samples)
            source_size, upscaled, trained = 0, False, 0
            for key in tqdm(keys, desc=f"{path.name}", unit="demo", disable=not progress, leave=False):
                demo = data[key]
                image_key = f"obs/{cfg.camera}_image"
                if image_key not in demo:
                    have = sorted(k for k in demo.get("obs", {}).keys() if k.endswith("_image"))
                    raise DatasetError(f"{path}: {key} has no {image_key} (images: {have or 'none'})")
                if label_key not in demo:
                    how = f"phoenix annotate {path}" if label_key == "motion_index" else f"phoenix demos relabel {path} --key {label_key}"
                    raise DatasetError(f"{path}: {key} has no {label_key}; run `{how}` first")
                labels = demo[label_key][()]
                images = demo[image_key]
                if images.ndim != 4 or images.shape[-1] != 3 or len(images) != len(labels):
                    raise DatasetError(f"{path}: {key}/{image_key} has shape {images.shape}, expected ({len(labels)}, H, W, 3)")
                if labels.min(initial=0) < 0 or labels.max(initial=0) >= VOCABULARY_SIZE:
                    raise DatasetError(f"{path}: {key}/{label_key} outside 0..{VOCABULARY_SIZE - 1}")
                split = "heldout" if key in heldout else "train"
                stride = window if split == "heldout" else (cfg.train_stride or window)
                source_size = min(images.shape[1], images.shape[2])
                upscaled |= source_size < cfg.image_size
                folder = cfg.out / "images" / path.stem / key
                folder.mkdir(parents=True, exist_ok=True)
                for step in range(0, len(labels), stride):
                    if split == "train" and chosen is not None and (key, step) not in chosen:
                        continue
                    trained += split == "train"
                    rel = f"images/{path.stem}/{key}/{step:04d}.png"
                    Image.fromarray(square_resize(np.asarray(images[step], np.uint8), cfg.image_size)).save(
                        cfg.out / rel, compress_level=1
                    )
                    index = int(labels[min(step + cfg.label_lead, len(labels) - 1)])
                    samples[split].append(
                        Conversation(
                            id=f"{path.stem}/{key}/{step}",
                            image=rel,
                            human=turn,
                            answer=VOCABULARY[index],
                            extra={"motion_index": index, "task": task, "demo": f"{path.stem}/{key}",
                                   "step": step, "tick": step % window == 0},
                        )
                    )
            summary.sources.append(
                SourceSummary(str(path), task, description, len(keys), sorted(heldout), source_size, upscaled, trained)
            )
    for root in map(Path, cfg.corrections):
        added = _correction_samples(root, cfg, samples["train"])
        summary.sources.append(SourceSummary(str(root), "corrections", "correction records", added, [], cfg.image_size, False,
                                             added))
    for split in SPLITS:
        write_conversations(cfg.out / f"{split}.json", samples[split])
        summary.counts[split] = len(samples[split])
        summary.histogram[split] = dict(sorted(Counter(c.extra["motion_index"] for c in samples[split]).items()))
    summary.seconds = time.perf_counter() - start
    meta = {
        "format": "phoenix-mpm-data/1",
        "vocabulary_hash": vocabulary_hash(),
        "vocabulary": list(VOCABULARY),
        "image_size": cfg.image_size,
        "camera": cfg.camera,
        "heldout_fraction": cfg.heldout_fraction,
        "seed": cfg.seed,
        "train_stride": cfg.train_stride,
        "labels": cfg.labels,
        "label_lead": cfg.label_lead,
        "files": {name: asdict(options) for name, options in cfg.files.items()},
        "counts": summary.counts,
        "histogram": summary.histogram,
        "sources": [asdict(s) for s in summary.sources],
        "created": time.time(),
    }
    (cfg.out / DATASET_FILE).write_text(json.dumps(meta, indent=1))
    return summary


def read_dataset_meta(directory: Path) -> dict:
    path = Path(directory) / DATASET_FILE
    if not path.is_file():
        raise DatasetError(f"{directory}: no {DATASET_FILE}; build it with `phoenix data mpm`")
    meta = json.loads(path.read_text())
    if meta.get("vocabulary_hash") != vocabulary_hash():
        raise DatasetError(
            f"{directory}: built for motion vocabulary {meta.get('vocabulary_hash')}, ours is {vocabulary_hash()}; rebuild it"
        )
    return meta


@dataclass(frozen=True)
class LoadedSample:
    conversation: Conversation
    image: np.ndarray  # uint8 (S, S, 3)

    @property
    def target(self) -> int:
        from phoenix.vocabulary import index_of

        return index_of(self.conversation.answer)


def load_split(directory: Path, split: str, limit: int | None = None) -> list[LoadedSample]:
    """A split's conversations with their images read into memory (they are small)."""
    from phoenix.mllm.conversations import ConversationError, read_conversations

    if split not in SPLITS:
        raise DatasetError(f"split must be one of {SPLITS}, got {split!r}")
    read_dataset_meta(directory)
    try:
        items = read_conversations(Path(directory) / f"{split}.json")
    except ConversationError as exc:
        raise DatasetError(str(exc)) from None
    if limit is not None:
        items = items[:limit]
    loaded = []
    for c in items:
        if c.answer not in VOCABULARY:
            raise DatasetError(f"{directory}/{split}.json: {c.id}: answer {c.answer!r} is not a vocabulary instruction")
        image_path = Path(directory) / c.image
        try:
            with Image.open(image_path) as im:
                image = np.asarray(im.convert("RGB"), dtype=np.uint8)
        except (OSError, ValueError):
            raise DatasetError(f"{directory}/{split}.json: {c.id}: cannot read image {image_path}") from None
        loaded.append(LoadedSample(c, image))
    return loaded
