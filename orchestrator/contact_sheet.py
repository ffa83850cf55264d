"""A picture of correction records: each failure's frame with its proposal, reflection and fix."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from phoenix.correction_data import CorrectionRecord
from phoenix.vocabulary import VOCABULARY


def _short(index: int) -> str:
    return VOCABULARY[index].replace("I need to ", "").replace("move arm ", "").rstrip(".")


def failure_sheet(root: Path, records: list[CorrectionRecord], out: Path, columns: int = 4, scale: int = 2) -> Path:
    from PIL import Image, ImageDraw

    tiles = []
    for r in records:
        frame = Image.open(Path(root) / r.image).convert("RGB")
        frame = frame.resize((frame.width * scale, frame.height * scale), Image.NEAREST)
        width = max(frame.width, 240)
        lines = [f"{r.episode} t{r.tick} [{r.failure_type}]", f"was: {_short(r.proposal)}", f"fix: {_short(r.corrected)}"]
        lines += textwrap.wrap(r.reflection or "", 40)
        tile = Image.new("RGB", (width, frame.height + 12 * len(lines) + 6), (255, 255, 255))
        tile.paste(frame, (0, 0))
        draw = ImageDraw.Draw(tile)
        for i, line in enumerate(lines):
            draw.text((3, frame.height + 3 + 12 * i), line, fill=(0, 0, 0))
        tiles.append(tile)
    w = max(t.width for t in tiles)
    h = max(t.height for t in tiles)
    rows = int(np.ceil(len(tiles) / columns))
    sheet = Image.new("RGB", (w * min(columns, len(tiles)), h * rows), (230, 230, 230))
    for i, tile in enumerate(tiles):
        sheet.paste(tile, ((i % columns) * w, (i // columns) * h))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    return out
