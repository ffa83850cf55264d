"""A picture of every task: its initial agentview and a frame from the middle of its expert's run.

    phoenix tasks render --out docs/tasks.png

Kept cheap: each episode runs on a camera-less env (rendering every step is what makes demo
collection slow), recording simulator states; a second env with the camera then renders just
the two states wanted. Frames are upright (TaskEnv flips them).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from services.simulator.environment import TaskEnv

CAPTION_HEIGHT = 14


@dataclass
class TaskFrames:
    task: str
    initial: np.ndarray  # (H, W, 3) uint8
    middle: np.ndarray
    success: bool
    steps: int  # expert steps to success (the horizon if it failed)


def parse_entry(entry: str) -> tuple[str, str | None]:
    """"Task" or "Task:variant" -> (task, variant)."""
    task, _, variant = entry.partition(":")
    return task, variant or None


def expert_states(task: str, seed: int, variant: str | None = None) -> tuple[list[np.ndarray], bool]:
    """Simulator states of one expert episode from reset(seed), and whether it succeeded."""
    from services.simulator.experts import make_expert

    env = TaskEnv(task, variant=variant, cameras=())
    try:
        env.reset(seed)
        expert = make_expert(task)
        states, success = [env.sim_state()], False
        for _ in range(env.horizon):
            _, _, done, success = env.step(expert.act(env.privileged()))
            states.append(env.sim_state())
            if done:
                break
        return states, success
    finally:
        env.close()


def task_frames(entry: str, seed: int = 0, size: int = 128) -> TaskFrames:
    """Frames of `entry` ("Task" or "Task:variant")."""
    task, variant = parse_entry(entry)
    states, success = expert_states(task, seed, variant)
    env = TaskEnv(task, variant=variant, cameras=("agentview",), image_size=size)
    try:
        env.reset(seed)
        initial = env.set_sim_state(states[0]).images["agentview"]
        middle = env.set_sim_state(states[len(states) // 2]).images["agentview"]
    finally:
        env.close()
    label = f"{task} --variant {variant}" if variant else task
    return TaskFrames(label, initial, middle, success, len(states) - 1)


def mosaic(frames: Sequence[TaskFrames], columns: int = 3) -> np.ndarray:
    """Tiles of (initial | middle) with the task name above, `columns` tiles a row."""
    from PIL import Image, ImageDraw

    h, w = frames[0].initial.shape[:2]
    tile_w, tile_h = 2 * w + 4, h + CAPTION_HEIGHT
    rows = (len(frames) + columns - 1) // columns
    canvas = Image.new("RGB", (columns * tile_w + (columns - 1) * 6, rows * tile_h + (rows - 1) * 6), "white")
    draw = ImageDraw.Draw(canvas)
    for i, f in enumerate(frames):
        x, y = (i % columns) * (tile_w + 6), (i // columns) * (tile_h + 6)
        caption = f.task + ("" if f.success else " (expert failed)")
        draw.text((x + 2, y + 1), caption, fill=(0, 0, 0))
        canvas.paste(Image.fromarray(f.initial), (x, y + CAPTION_HEIGHT))
        canvas.paste(Image.fromarray(f.middle), (x + w + 4, y + CAPTION_HEIGHT))
    return np.asarray(canvas)


def default_entries() -> list[str]:
    """Every task with an expert, then each of their variants ("Task:variant")."""
    from services.simulator.experts import EXPERT_TASKS
    from services.simulator.tasks import get_task

    return list(EXPERT_TASKS) + [f"{t}:{v}" for t in EXPERT_TASKS for v in get_task(t).variants]


def render_tasks(out: Path, tasks: Sequence[str] | None = None, size: int = 128, seed: int = 0) -> list[TaskFrames]:
    """Render the mosaic of `tasks` ("Task" or "Task:variant"; default: `default_entries()`) to
    the PNG `out`."""
    from PIL import Image

    names = list(tasks) if tasks else default_entries()
    frames = [task_frames(t, seed, size) for t in names]
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(mosaic(frames)).save(out)
    return frames
