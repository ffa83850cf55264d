"""Reference points for the MPM's held-out accuracy: how predictable are the instructions at all?

    python benchmarks/mpm_baselines.py state data/Lift_200.hdf5 data/Stack_D0_200.hdf5 [--positions-only]
    python benchmarks/mpm_baselines.py cnn data/mpm/ds_final [--epochs 15] [--all-frames] [--shift 0]
    python benchmarks/mpm_baselines.py vit data/mpm/ds_final [--epochs 15]
    python benchmarks/mpm_baselines.py vit-stem data/mpm/ds_final [--epochs 15]
    python benchmarks/mpm_baselines.py cnn data/mpm/ds_agentview --with-view data/mpm/ds_wrist

`state`: an MLP on the full simulator state (positions *and* velocities, plus proprio) at each
5 Hz tick, every 10th demo held out: an upper reference, since an image shows no velocities.
`cnn`: a three-layer conv net on the MPM dataset's own images and split (the same frames the
MLLM sees), trained as a plain 37-way classifier: what a vision model with a convolutional
prior reaches on this data in minutes. `vit`: the `cpu` MPM's own CLIP vision tower (same
config) with a linear head on its mean token, trained the same way: whether the tower or the
language-model path is what holds the MPM back; `vit-stem` the same tower with a convolutional
stem (`phoenix.mllm.conv_stem_clip`). The image modes train on the ticks only unless
`--all-frames` (every training frame the dataset holds, as the MPM does). `--with-view` stacks a
second dataset's images along the channels (`cnn` only): one built from the same demos with the
same seed, split and stride but another `--camera`, so its rows are the same frames seen through
another camera (checked row by row). None is part of Phoenix; they say how far the MPM is from
what its inputs allow.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from phoenix.vocabulary import VOCABULARY_SIZE


def _state_samples(path: Path, stride: int = 4, positions_only: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    keys = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
    xs, ys, demo_ids = [], [], []
    with h5py.File(path, "r") as f:
        data = f["data"]
        for i, key in enumerate(sorted(data, key=lambda k: int(k.split("_")[1]))):
            demo = data[key]
            states, motion = demo["states"][()], demo["motion_index"][()]
            if positions_only:  # [time, qpos, qvel] -> [time, qpos]: what one image could show at best
                import mujoco

                nq = mujoco.MjModel.from_xml_string(str(demo.attrs["model_file"])).nq
                states = states[:, : 1 + nq]
            proprio = np.concatenate([demo["obs"][k][()] for k in keys], axis=1)
            ticks = np.arange(0, len(motion), stride)
            xs.append(np.concatenate([states[ticks, 1:], proprio[ticks]], axis=1))
            ys.append(motion[ticks])
            demo_ids += [i] * len(ticks)
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys), np.asarray(demo_ids)


def state_mlp(paths: list[Path], epochs: int, positions_only: bool = False) -> None:
    torch.manual_seed(0)
    for path in paths:
        x, y, demo = _state_samples(path, positions_only=positions_only)
        x = (x - x.mean(0)) / (x.std(0) + 1e-6)
        test = demo % 10 == 0
        xtr, ytr, xte, yte = (torch.tensor(a) for a in (x[~test], y[~test], x[test], y[test]))
        net = nn.Sequential(nn.Linear(x.shape[1], 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, VOCABULARY_SIZE))
        opt = torch.optim.Adam(net.parameters(), 1e-3, weight_decay=1e-4)
        for _ in range(epochs):
            for b in torch.randperm(len(xtr)).split(128):
                loss = F.cross_entropy(net(xtr[b]), ytr[b])
                opt.zero_grad()
                loss.backward()
                opt.step()
        with torch.no_grad():
            acc = (net(xte).argmax(1) == yte).float().mean().item()
        majority = (yte == torch.mode(ytr).values).float().mean().item()
        print(f"{path}: state MLP held-out top-1 {acc:.3f} ({len(xtr)} train / {len(xte)} held-out ticks; majority {majority:.3f})")


def _rows(root: Path, name: str, all_frames: bool) -> list[dict]:
    return [r for r in json.loads((root / name).read_text()) if all_frames or r.get("tick", True)]


def _images(root: Path, rows: list[dict]) -> torch.Tensor:
    from PIL import Image

    images = np.stack([np.asarray(Image.open(root / r["image"]).convert("RGB")) for r in rows])
    return torch.tensor(images).permute(0, 3, 1, 2).float() / 255.0


def _image_split(roots: list[Path], name: str, all_frames: bool = False) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """(images, labels, tasks) of one split; several roots (views of the same frames) are
    stacked along the channels after checking that their rows are the same frames."""
    rows = _rows(roots[0], name, all_frames)
    for other in roots[1:]:
        theirs = _rows(other, name, all_frames)
        same = len(theirs) == len(rows) and all(
            (a["motion_index"], a.get("tick"), a["task"]) == (b["motion_index"], b.get("tick"), b["task"])
            for a, b in zip(rows, theirs))
        if not same:
            raise SystemExit(f"{other}/{name} does not hold the same frames as {roots[0]}/{name}: build both "
                             "from the same demos with the same --seed, --heldout-fraction and --train-stride")
    x = torch.cat([_images(root, _rows(root, name, all_frames)) for root in roots], dim=1)
    return x, torch.tensor([r["motion_index"] for r in rows]), np.array([r["task"] for r in rows])


class _TowerClassifier(nn.Module):
    """A CLIP vision tower of the cpu MPM's size, mean-pooled, with a linear 37-way head."""

    def __init__(self, conv_stem: bool) -> None:
        super().__init__()
        from transformers import AutoModel

        from phoenix.mllm.presets import CPU
        from phoenix.mllm.small_llava import small_llava_config
        from phoenix.mllm.tokenizer import train_tokenizer

        size = replace(CPU.small_model, conv_stem=(32, 64) if conv_stem else ())
        config = small_llava_config(size, train_tokenizer(["a b c"], 64)).vision_config
        self.tower = AutoModel.from_config(config)
        self.head = nn.Linear(size.vision_hidden, VOCABULARY_SIZE)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        tokens = self.tower(pixel_values=(x - 0.5) / 0.5).last_hidden_state[:, 1:]
        return self.head(tokens.mean(1))


def image_classifier(roots: list[Path], epochs: int, kind: str, all_frames: bool = False, shift: int = 3) -> None:
    if len(roots) > 1 and kind != "cnn":
        raise SystemExit("--with-view stacks views along the channels, which only the cnn takes")
    torch.manual_seed(0)
    xtr, ytr, _ = _image_split(roots, "train.json", all_frames)
    xte, yte, tasks = _image_split(roots, "heldout.json")
    print(f"{len(xtr)} training / {len(xte)} held-out frames, {len(roots)} view(s)", flush=True)
    side = -(-xtr.shape[-1] // 8)  # three stride-2 convs with padding 1: ceil(size / 8)
    if kind == "cnn":
        net = nn.Sequential(
            nn.Conv2d(xtr.shape[1], 32, 3, 2, 1), nn.ReLU(), nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU(), nn.Conv2d(64, 64, 3, 2, 1), nn.ReLU(),
            nn.Flatten(), nn.Linear(64 * side * side, 256), nn.ReLU(), nn.Linear(256, VOCABULARY_SIZE),
        )
    else:
        net = _TowerClassifier(conv_stem=kind == "vit-stem")
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for epoch in range(epochs):
        net.train()
        for b in torch.randperm(len(xtr)).split(64):
            dx, dy = (int(v) for v in rng.integers(-shift, shift + 1, 2))  # the MPM's own shift augmentation (3 px)
            loss = F.cross_entropy(net(torch.roll(xtr[b], (dx, dy), (2, 3))), ytr[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        with torch.no_grad():
            hit = (net(xte).argmax(1) == yte).float()
        per_task = {t: round(hit[torch.tensor(tasks == t)].mean().item(), 3) for t in sorted(set(tasks))}
        print(f"epoch {epoch + 1}: held-out top-1 {hit.mean():.3f} {per_task} ({time.perf_counter() - start:.0f} s)", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="mode", required=True)
    s = sub.add_parser("state")
    s.add_argument("files", nargs="+", type=Path)
    s.add_argument("--epochs", type=int, default=300)
    s.add_argument("--positions-only", action="store_true", help="drop the velocities from the simulator state")
    for kind in ("cnn", "vit", "vit-stem"):
        c = sub.add_parser(kind)
        c.add_argument("dataset", type=Path)
        c.add_argument("--epochs", type=int, default=15)
        c.add_argument("--all-frames", action="store_true", help="train on every training frame, not only the ticks")
        c.add_argument("--shift", type=int, default=3, help="random image shift in pixels (0: none)")
        c.add_argument("--with-view", type=Path, action="append", default=[],
                       help="another dataset of the same frames through another camera, stacked on the channels")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.mode == "state":
        state_mlp(args.files, args.epochs, args.positions_only)
    else:
        image_classifier([args.dataset, *args.with_view], args.epochs, args.mode, args.all_frames, args.shift)


if __name__ == "__main__":
    main()
