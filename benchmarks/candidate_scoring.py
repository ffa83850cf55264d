"""Scored decoding, two ways side by side in one run: the candidates as a prefix tree in one
pass (`phoenix.mllm.decoding`, what the servers run) against the padded batch it replaced
(every prompt's cache repeated once per candidate, each candidate padded to the longest).

    .venv/bin/python benchmarks/candidate_scoring.py --checkpoint DIR [--batches 1,8] [--calls 30]

Prints ms per request for each batch size (requests of one batch share one prefill, as in the
servers' batchers), the ratio, and the largest difference between the two ways' log-probabilities
(they compute the same sums). The MPM's 37 instructions are the candidates; with `--mcm` (an MCM
checkpoint) the MCM's turn-1 question is asked, its candidates "No." and the checkpoint's
"Yes. ..." answers (turn 2 is the MPM's question about the goal). One torch thread, as
the servers run by default; the load average is printed (the machine may be shared).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from phoenix.mllm.checkpoint import load_mllm  # noqa: E402
from phoenix.mllm.decoding import ScoreRequest, score_candidates_many  # noqa: E402
from phoenix.mllm.motion import mpm_human_turn  # noqa: E402
from phoenix.vocabulary import VOCABULARY  # noqa: E402

TASK = "stack the red cube on the green cube"


@torch.inference_mode()
def padded_scores(mllm, images: list[np.ndarray], turn: str, candidates: tuple[str, ...]) -> np.ndarray:
    """The replaced way: prefill, then the prompt cache repeated per candidate, candidates padded."""
    encoded = [mllm.codec.answer_ids(turn, c) for c in candidates]
    width = max(len(e) for e in encoded)
    ids = torch.zeros((len(encoded), width), dtype=torch.long)
    mask = torch.zeros((len(encoded), width), dtype=torch.bool)
    for i, e in enumerate(encoded):
        ids[i, : len(e)], mask[i, : len(e)] = torch.tensor(e), True
    prompts = torch.tensor([mllm.codec.prompt_ids(turn)] * len(images))
    out = mllm.model(input_ids=prompts, pixel_values=mllm.pixel_values(images), use_cache=True, logits_to_keep=1)
    b, n = len(images), len(encoded)
    total = torch.log_softmax(out.logits[:, -1].float(), dim=-1)[:, ids[:, 0]]
    cache = out.cache
    cache.batch_repeat_interleave(n)
    follow = mllm.model(input_ids=ids[:, :-1].repeat(b, 1), cache=cache, use_cache=True)
    logp = torch.log_softmax(follow.logits.float(), dim=-1)
    following = logp.gather(-1, ids[:, 1:].repeat(b, 1)[..., None])[..., 0]
    return (total + (following * mask[:, 1:].repeat(b, 1)).sum(dim=1).view(b, n)).numpy()


def tree_scores(mllm, images: list[np.ndarray], turn: str, candidates: tuple[str, ...]) -> np.ndarray:
    requests = [ScoreRequest(im, turn, candidates) for im in images]
    return np.stack([s.logprobs for s in score_candidates_many(mllm, requests)])


def ms_per_request(fn, calls: int, batch: int) -> float:
    fn()  # warm
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls / batch * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="an MPM or MCM model directory")
    parser.add_argument("--mcm", action="store_true", help="an MCM checkpoint: score its turn-1 answers instead of the MPM's instructions")
    parser.add_argument("--batches", default="1,8", help="requests per pass, comma-separated")
    parser.add_argument("--calls", type=int, default=30, help="timed passes per row")
    args = parser.parse_args()
    torch.set_num_threads(1)
    mllm = load_mllm(args.checkpoint)
    if args.mcm:
        from phoenix.mllm.correction import NO, mcm_question, user_prompt

        turn = user_prompt(mcm_question(TASK, VOCABULARY[0]))
        candidates = (NO, *[a for a in mllm.meta.extra.get("turn1_answers", []) if a != NO])
    else:
        turn, candidates = mpm_human_turn(TASK), tuple(VOCABULARY)
    rng = np.random.default_rng(0)
    size = mllm.transform.size
    images = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(max(map(int, args.batches.split(","))))]
    diff = float(np.abs(padded_scores(mllm, images[:4], turn, candidates) - tree_scores(mllm, images[:4], turn, candidates)).max())
    print(f"{args.checkpoint}: prompt {len(mllm.codec.prompt_ids(turn))} tokens, {len(candidates)} candidates, "
          f"load average {os.getloadavg()[0]:.2f}, largest log-probability difference {diff:.2e}")
    print("| requests per pass | padded ms/request | tree ms/request | padded / tree |")
    print("|---|---|---|---|")
    for batch in map(int, args.batches.split(",")):
        chosen = images[:batch]
        padded = ms_per_request(lambda: padded_scores(mllm, chosen, turn, candidates), args.calls, batch)
        tree = ms_per_request(lambda: tree_scores(mllm, chosen, turn, candidates), args.calls, batch)
        print(f"| {batch} | {padded:.1f} | {tree:.1f} | {padded / tree:.2f}x |")


if __name__ == "__main__":
    main()
