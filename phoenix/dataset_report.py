"""What a demonstration file holds: counts, lengths, the instruction histogram, contact sheets."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from rich.table import Table

from phoenix.annotation import tick_indices
from phoenix.robomimic_io import DatasetError, demo_keys, open_data_group, open_dataset, read_env_args, read_vocabulary
from phoenix.vocabulary import VOCABULARY


@dataclass
class DatasetReport:
    path: Path
    task: str
    demos: int
    steps: int
    lengths: list[int]
    annotated: bool
    threshold: float | None
    tick_histogram: np.ndarray  # counts per vocabulary index over the 5 Hz ticks
    vocabulary: list[str]
    obs_keys: list[str]

    def table(self) -> Table:
        t = Table(title=str(self.path), show_header=False)
        t.add_row("task", self.task)
        t.add_row("demos", str(self.demos))
        t.add_row("steps", str(self.steps))
        if self.lengths:
            t.add_row("length min/mean/max", f"{min(self.lengths)} / {np.mean(self.lengths):.1f} / {max(self.lengths)}")
        t.add_row("observations", ", ".join(self.obs_keys))
        t.add_row("annotated", f"yes (threshold {self.threshold})" if self.annotated else "no (run phoenix annotate)")
        return t

    def histogram_table(self) -> Table:
        t = Table("index", "instruction", "ticks", "share", title="instructions at the 5 Hz ticks")
        total = max(int(self.tick_histogram.sum()), 1)
        for i in np.argsort(-self.tick_histogram):
            if self.tick_histogram[i] == 0:
                break
            share = self.tick_histogram[i] / total
            t.add_row(str(i), self.vocabulary[i], str(self.tick_histogram[i]), f"{share:5.1%} " + "#" * int(round(share * 40)))
        return t


def inspect_file(path: Path) -> DatasetReport:
    with open_dataset(path) as f:
        data = open_data_group(f, path)
        keys = demo_keys(data)
        env_args = read_env_args(data)
        task = env_args["phoenix"].get("task") or env_args.get("env_name", "unknown")
        vocabulary = read_vocabulary(data) or list(VOCABULARY)
        lengths = [int(data[k]["actions"].shape[0]) for k in keys]
        annotated = bool(keys) and all("motion_index" in data[k] for k in keys)
        histogram = np.zeros(len(vocabulary), dtype=np.int64)
        if annotated:
            window = int(data.attrs.get("motion_window", 4))
            for k in keys:
                histogram += np.bincount(tick_indices(data[k]["motion_index"][()], window), minlength=len(vocabulary))
        obs_keys = sorted(data[keys[0]]["obs"].keys()) if keys and "obs" in data[keys[0]] else []
        threshold = data.attrs.get("motion_threshold")
        return DatasetReport(
            path=Path(path), task=task, demos=len(keys), steps=sum(lengths), lengths=lengths, annotated=annotated,
            threshold=None if threshold is None else float(threshold), tick_histogram=histogram,
            vocabulary=vocabulary, obs_keys=obs_keys,
        )


def write_contact_sheet(path: Path, demo: int, out: Path, every: int = 4, camera: str = "agentview", columns: int = 8) -> None:
    """A grid of one demo's frames, each captioned with its step and instruction."""
    with open_dataset(path) as f:
        data = open_data_group(f, path)
        keys = demo_keys(data)
        if not 0 <= demo < len(keys):
            raise DatasetError(f"{path}: demo index {demo} out of range (file has {len(keys)} demos)")
        group = data[keys[demo]]
        image_key = f"{camera}_image"
        if "obs" not in group or image_key not in group["obs"]:
            raise DatasetError(f"{path}: {keys[demo]} has no obs/{image_key}")
        frames = group["obs"][image_key][::every]
        labels = group["motion_index"][::every] if "motion_index" in group else None
        vocabulary = read_vocabulary(data) or list(VOCABULARY)
    cell = 160
    caption = 46
    rows = -(-len(frames) // columns)
    sheet = Image.new("RGB", (columns * cell, rows * (cell + caption)), "white")
    draw = ImageDraw.Draw(sheet)
    for i, frame in enumerate(frames):
        x, y = (i % columns) * cell, (i // columns) * (cell + caption)
        sheet.paste(Image.fromarray(frame).resize((cell, cell), Image.NEAREST), (x, y))
        text = f"t={i * every}"
        if labels is not None:
            words = vocabulary[int(labels[i])].removeprefix("I need to ").rstrip(".")
            text += "\n" + "\n".join(_wrap(words, 26))
        draw.multiline_text((x + 3, y + cell + 1), text, fill="black", spacing=1)
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)


def _wrap(text: str, width: int) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    return (lines + [line])[:3]
