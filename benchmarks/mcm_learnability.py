"""Can a cheap model see what the scripted corrector flags? (issue: "measure first", item 3)

    .venv/bin/python benchmarks/mcm_learnability.py DATASET [--epochs 20] [--heldout 0.25] [--sources online] [--camera frame+robot0_eye_in_hand]

A three-layer CNN (the `cnn` reference of benchmarks/mpm_baselines.py) on the frame, with the
proposal as a learned embedding added to its features, trained with two heads: failure yes/no
(detector) and the corrected instruction (corrector), on the online records of a correction
dataset, held out by episode. It reports, on held-out episodes, the quantities the tolerance
rows are mapped in: r (recall: a true failure is flagged), a (a flagged true failure is fixed
right), f (false alarms: a right proposal is flagged), and how often the "fix" repeats the MPM's
own wrong proposal. Not part of Phoenix: a stand-in for the MCM, to see early whether the
approach can hold.

`--corrector-on all` trains the corrector head on every record's right instruction, as the MCM's
`--turn2 all` trains its second turn; `--train-episodes N` keeps N of the training episodes (a
learning curve on a fixed held-out side); `--extra-train-sources phoenix` adds every episode of
other sources to the training side only. `--shift N` trains on randomly shifted frames (the `cpu`
preset's MLLMs use 3 pixels); `--arch keypoints` swaps the flattened features for a
spatial-softmax head. `--blind-corrector` keeps the proposal from the corrector head, as the
MCM's second turn never sees it (only the goal); with `--corrector-on all` and a proposal in view,
the head can learn to copy the proposal, which the MCM cannot.

`--by-disagreement`: the corrector head learns the right instruction on every record (not only
on failures) and a failure is predicted when its answer differs from the proposal (the
detector head is not used); `--extra-mpm-data DIR` adds an MPM dataset's training frames
(`phoenix data mpm`, demo frames with their labels) to that head's data: does more data of the
kind the MPM learned from make the stand-in a better judge than the MPM?

`--history K` stacks the frames of the K ticks before each record (same episode, same cameras)
on its channels, so the stand-in sees how the arm has been moving; `--previous-proposals K` adds
the MPM's K earlier proposals as embeddings (what a prompt could carry); `--gray` makes each
frame one grey channel, so `--history 2 --gray` is three moments in one ordinary 3-channel image,
the one form of motion a stock single-image MLLM could take unchanged. All ask whether an MCM
shown motion can tell a step that should be slight from one that should be a move.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from phoenix.correction_data import CorrectionDataset, rejudge, split_by_episode  # noqa: E402
from phoenix.mllm.images import random_shift, square_resize  # noqa: E402
from phoenix.vocabulary import VOCABULARY_SIZE  # noqa: E402


class StandIn(nn.Module):
    def __init__(self, size: int, channels: int = 3, blind_corrector: bool = False, previous: int = 0) -> None:
        super().__init__()
        self.blind_corrector = blind_corrector
        side = -(-size // 8)
        self.conv = nn.Sequential(nn.Conv2d(channels, 32, 3, 2, 1), nn.ReLU(), nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU(),
                                  nn.Conv2d(64, 64, 3, 2, 1), nn.ReLU(), nn.Flatten(), nn.Linear(64 * side * side, 256))
        self.proposal = nn.Embedding(VOCABULARY_SIZE, 256)
        # the proposals of the last ticks, one embedding table per lag (what a prompt could carry)
        self.previous = nn.ModuleList(nn.Embedding(VOCABULARY_SIZE, 256) for _ in range(previous))
        self.failure = nn.Sequential(nn.ReLU(), nn.Linear(256, 1))
        self.corrected = nn.Sequential(nn.ReLU(), nn.Linear(256, VOCABULARY_SIZE))

    def forward(self, x: torch.Tensor, proposal: torch.Tensor, previous: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        seen = self.conv(x)
        for lag, table in enumerate(self.previous):
            seen = seen + table(previous[:, lag])
        h = seen + self.proposal(proposal)
        return self.failure(h)[:, 0], self.corrected(seen if self.blind_corrector else h)


class SpatialSoftmax(nn.Module):
    """Each channel's expected (x, y) under its softmax over the map: features that say where, at
    sub-pixel precision (the keypoints of robomimic's and diffusion_policy's image encoders)."""

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        n, c, h, w = maps.shape
        weights = torch.softmax(maps.flatten(2), dim=-1).view(n, c, h, w)
        ys = torch.linspace(-1, 1, h, device=maps.device)
        xs = torch.linspace(-1, 1, w, device=maps.device)
        return torch.cat([(weights.sum(2) * xs).sum(-1), (weights.sum(3) * ys).sum(-1)], dim=1)


class KeypointStandIn(StandIn):
    """The stand-in with a spatial-softmax head in place of the flattened features: does a
    model built to say where things are fix the direction the corrector asks for?"""

    def __init__(self, size: int, channels: int = 3, blind_corrector: bool = False, previous: int = 0,
                 keypoints: int = 32) -> None:
        super().__init__(size, channels, blind_corrector, previous)
        self.conv = nn.Sequential(nn.Conv2d(channels, 32, 3, 1, 1), nn.ReLU(), nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU(),
                                  nn.Conv2d(64, 64, 3, 1, 1), nn.ReLU(), nn.Conv2d(64, keypoints, 1), SpatialSoftmax(),
                                  nn.Linear(2 * keypoints, 256), nn.ReLU(), nn.Linear(256, 256))


def _frame_path(dataset: CorrectionDataset, record, camera: str | None) -> Path:
    """`None` or "frame": the record's own frame (the policy's camera); else that extra view."""
    if camera in (None, "frame"):
        return dataset.root / record.image
    return dataset.root / record.extra["views"][camera]


def earlier_ticks(records) -> dict[tuple[str, int], list]:
    """Each record's episode as a tick-ordered list, keyed by (episode, tick) -> (the list, index)."""
    by_episode: dict[str, list] = {}
    for r in records:
        by_episode.setdefault(r.episode, []).append(r)
    index = {}
    for ticks in by_episode.values():
        ticks.sort(key=lambda r: r.tick)
        for i, r in enumerate(ticks):
            index[(r.episode, r.tick)] = (ticks, i)
    return index


def lagged(index, record, lag: int):
    """The record `lag` ticks before this one in its episode (the first tick stands in before it)."""
    ticks, i = index[(record.episode, record.tick)]
    return ticks[max(i - lag, 0)]


def tensors(dataset: CorrectionDataset, records, size: int, cameras: tuple[str | None, ...] = (None,),
            history: int = 0, previous: int = 0, index=None, gray: bool = False, previous_from: str = "proposal"):
    """Images as (N, 3 * views * (1 + history), size, size): several cameras, and the frames of the
    `history` ticks before, are stacked along the channels (one channel each when `gray`);
    `previous` earlier proposals as (N, previous)."""
    images = []
    for r in records:
        views = []
        for seen in [r] + [lagged(index, r, lag) for lag in range(1, history + 1)]:
            for camera in cameras:
                with Image.open(_frame_path(dataset, seen, camera)) as im:
                    frame = square_resize(np.asarray(im.convert("RGB")), size)
                views.append(np.asarray(Image.fromarray(frame).convert("L"))[..., None] if gray else frame)
        images.append(np.concatenate(views, axis=-1))
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float() / 255.0
    earlier = torch.tensor([[getattr(lagged(index, r, lag), previous_from) for lag in range(1, previous + 1)] for r in records],
                           dtype=torch.long).view(len(records), previous)
    proposal = torch.tensor([r.proposal for r in records])
    failure = torch.tensor([float(r.failure) for r in records])
    corrected = torch.tensor([r.corrected for r in records])
    return x, proposal, failure, corrected, earlier


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--heldout", type=float, default=0.25)
    parser.add_argument("--sources", default="online")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--by-disagreement", action="store_true")
    parser.add_argument("--extra-mpm-data", type=Path, default=None)
    parser.add_argument("--camera", default=None,
                        help="an extra view of the records (collect --view) instead of their frame; several joined by '+' "
                             "are stacked along the channels, 'frame' naming the record's own (frame+robot0_eye_in_hand)")
    parser.add_argument("--rule", default=None, help="re-judge the records under this failure rule first, e.g. gripper")
    parser.add_argument("--corrector-on", choices=("failures", "all"), default="failures",
                        help="the records the corrector head learns from: the failures, or every record (the MCM's --turn2 all)")
    parser.add_argument("--train-episodes", type=int, default=None,
                        help="keep only this many of the training episodes (a learning curve; the held-out side stays)")
    parser.add_argument("--extra-train-sources", default="",
                        help="sources whose episodes join the training side whole, e.g. phoenix,expert")
    parser.add_argument("--arch", choices=("cnn", "keypoints"), default="cnn",
                        help="cnn: flattened conv features; keypoints: a spatial-softmax head")
    parser.add_argument("--blind-corrector", action="store_true",
                        help="the corrector head sees the frame only, not the proposal (as the MCM's turn 2)")
    parser.add_argument("--shift", type=int, default=0,
                        help="random image shift in pixels during training (the cpu preset's MLLMs train with 3)")
    parser.add_argument("--history", type=int, default=0,
                        help="also stack the frames of this many earlier ticks of the episode (motion made visible)")
    parser.add_argument("--previous-from", choices=("proposal", "corrected"), default="proposal",
                        help="--previous-proposals: the MPM's earlier proposals, or the instructions that ran "
                             "(an online record's corrected instruction is what the policy executed)")
    parser.add_argument("--gray", action="store_true",
                        help="one grey channel per frame: with --history 2, three frames in an ordinary 3-channel image")
    parser.add_argument("--previous-proposals", type=int, default=0,
                        help="also give the stand-in the MPM's proposals of this many earlier ticks")
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    dataset = CorrectionDataset(args.dataset)

    def load(sources: str) -> list:
        """The records of these sources, re-judged under `--rule` if given."""
        loaded = dataset.records(sources=sources.split(","))
        return rejudge(loaded, set(args.rule.split(","))) if args.rule else loaded

    records = load(args.sources)
    train, held = split_by_episode(records, args.heldout, args.seed)
    if args.train_episodes is not None:
        episodes = sorted({r.episode for r in train})
        random.Random(args.seed).shuffle(episodes)
        keep = set(episodes[:args.train_episodes])
        train = [r for r in train if r.episode in keep]
    if args.extra_train_sources:
        extra_records = load(args.extra_train_sources)
        print(f"+ {len(extra_records)} training records of {len({r.episode for r in extra_records})} episodes "
              f"({args.extra_train_sources})")
        train = train + extra_records
    print(f"{len(records)} records ({sum(r.failure for r in records)} failures) from "
          f"{len({r.episode for r in records})} episodes; train {len(train)} ({sum(r.failure for r in train)} failures, "
          f"{len({r.episode for r in train})} episodes), held-out {len(held)} "
          f"({len({r.episode for r in held})} episodes)")
    cameras = tuple(args.camera.split("+")) if args.camera else (None,)
    index = earlier_ticks(records + (extra_records if args.extra_train_sources else []))
    xtr, ptr, ftr, ctr, htr = tensors(dataset, train, args.size, cameras, args.history, args.previous_proposals, index,
                                 args.gray, args.previous_from)
    xte, pte, fte, cte, hte = tensors(dataset, held, args.size, cameras, args.history, args.previous_proposals, index,
                                      args.gray, args.previous_from)
    if args.extra_mpm_data is not None:
        from services.mpm.data import load_split

        extra = load_split(args.extra_mpm_data, "train")
        ex = torch.from_numpy(np.stack([square_resize(e.image, args.size) for e in extra])).permute(0, 3, 1, 2).float() / 255
        ey = torch.tensor([e.target for e in extra])
        print(f"+ {len(extra)} MPM training frames for the corrector head")
    else:
        ex = ey = None
    net = (KeypointStandIn if args.arch == "keypoints" else StandIn)(
        args.size, xtr.shape[1], args.blind_corrector, args.previous_proposals)
    shift_generator = torch.Generator().manual_seed(args.seed)
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    pos_weight = ((len(ftr) - ftr.sum()) / ftr.sum().clamp(min=1.0)).detach()  # failures are the rarer class
    start = time.perf_counter()
    top1s: list[float] = []
    f1s: list[float] = []
    corrector_on_every = args.by_disagreement or args.corrector_on == "all"
    for epoch in range(args.epochs):
        net.train()
        for b in torch.randperm(len(xtr)).split(64):
            flog, clog = net(random_shift(xtr[b], args.shift, shift_generator), ptr[b], htr[b])
            loss = F.binary_cross_entropy_with_logits(flog, ftr[b], pos_weight=pos_weight)
            mask = torch.ones_like(ftr[b], dtype=torch.bool) if corrector_on_every else ftr[b] > 0
            if mask.any():
                loss = loss + F.cross_entropy(clog[mask], ctr[b][mask])
            if ex is not None:
                pick = torch.randint(len(ex), (64,))
                _, elog = net(ex[pick], torch.zeros(64, dtype=torch.long),
                              torch.zeros(64, args.previous_proposals, dtype=torch.long))
                loss = loss + F.cross_entropy(elog, ey[pick])
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        with torch.no_grad():
            flog, clog = net(xte, pte, hte)
        fixed = clog.argmax(1)
        flagged, truth = (fixed != pte) if args.by_disagreement else (flog > 0), fte > 0
        r = (flagged & truth).sum().item() / max(truth.sum().item(), 1)
        caught = flagged & truth
        a = (fixed[caught] == cte[caught]).float().mean().item() if caught.any() else float("nan")
        f = (flagged & ~truth).sum().item() / max((~truth).sum().item(), 1)
        repeats = (fixed[caught] == pte[caught]).float().mean().item() if caught.any() else float("nan")
        top1 = (fixed[truth] == cte[truth]).float().mean().item() if truth.any() else float("nan")
        precision = caught.sum().item() / max(flagged.sum().item(), 1)
        f1 = 2 * precision * r / (precision + r) if precision + r > 0 else 0.0
        print(f"epoch {epoch + 1}: r {r:.3f} a {a:.3f} f {f:.3f} precision {precision:.3f} F1 {f1:.3f} | "
              f"corrected top-1 on failures {top1:.3f}, repeats the proposal {repeats:.3f} "
              f"({time.perf_counter() - start:.0f} s)", flush=True)
        top1s.append(top1)
        f1s.append(f1)
    half = len(top1s) // 2  # the first epochs are still learning; one epoch's figure is noisy
    for name, values in (("corrected top-1 on held-out failures", top1s[half:]), ("detection F1", f1s[half:])):
        print(f"{name}, mean of epochs {half + 1}-{len(top1s)}: {np.mean(values):.1%} "
              f"({min(values):.1%}-{max(values):.1%})")


if __name__ == "__main__":
    main()
