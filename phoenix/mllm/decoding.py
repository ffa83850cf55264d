"""Two ways to read an instruction out of the MLLM.

- `generate`: greedy (or sampled) decoding with a KV cache, stopping at EOS; the caller snaps
  the text to the vocabulary.
- `score_candidates`: vocabulary-constrained scoring. The prompt (image + question) is run
  once; the candidates, as a prefix tree of their tokens, follow it in one forward pass with a
  tree attention mask (each token sees the prompt and its own branch). Returns each candidate's
  total log-probability and the distribution renormalised over the candidates.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from phoenix.mllm.checkpoint import MLLM


@dataclass(frozen=True)
class Generation:
    text: str
    token_ids: list[int]
    logprob: float  # sum over generated tokens
    finished: bool  # stopped at EOS (not at max_new_tokens)
    prompt_tokens: int


@dataclass(frozen=True)
class CandidateScores:
    logprobs: np.ndarray  # (n,) total log-probability of each candidate continuation
    probabilities: np.ndarray  # (n,) softmax of logprobs over the candidates
    prompt_tokens: int
    token_counts: np.ndarray | None = None  # (n,) answer tokens of each candidate (EOS included)

    @property
    def best(self) -> int:
        return int(np.argmax(self.logprobs))

    @property
    def best_probability(self) -> float:
        return float(self.probabilities[self.best])

    @property
    def best_sequence_probability(self) -> float:
        """The model's probability of emitting exactly the best candidate (not renormalised)."""
        return float(np.exp(self.logprobs[self.best]))


def _prefill(mllm: MLLM, image: np.ndarray, human_turn: str):
    out, _, lengths = _prefill_batch(mllm, [image], [mllm.codec.prompt_ids(human_turn)])
    return out.logits[0, -1].float(), out.cache, int(lengths[0])


@torch.inference_mode()
def generate(
    mllm: MLLM,
    image: np.ndarray,
    human_turn: str,
    max_new_tokens: int = 32,
    temperature: float = 0.0,
    seed: int | None = None,
) -> Generation:
    """Greedy decoding (temperature 0) or sampling; stops at EOS or max_new_tokens."""
    logits, cache, n_prompt = _prefill(mllm, image, human_turn)
    eos = mllm.tokenizer.eos_token_id
    generator = torch.Generator().manual_seed(seed) if seed is not None else None
    tokens: list[int] = []
    total = 0.0
    finished = False
    for _ in range(max_new_tokens):
        logp = torch.log_softmax(logits, dim=-1)
        if temperature > 0:
            probs = torch.softmax(logits / temperature, dim=-1).cpu()
            token = int(torch.multinomial(probs, 1, generator=generator))
        else:
            token = int(torch.argmax(logits))
        total += float(logp[token])
        if token == eos:
            finished = True
            break
        tokens.append(token)
        out = mllm.model(input_ids=torch.tensor([[token]], device=mllm.device), cache=cache, use_cache=True)
        logits, cache = out.logits[0, -1].float(), out.cache
    return Generation(mllm.codec.decode(tokens), tokens, total, finished, n_prompt)


@dataclass(frozen=True)
class CandidateTree:
    """The candidates' tokens as a prefix tree, to score every candidate in one short pass.

    Node k is a distinct proper prefix of some candidate; it is fed its last token at position
    `depth[k]` after the prompt and may see only the prompt and its own ancestors (itself
    included). Candidate c's token j+1 is scored at the node of its first j+1 tokens:
    `node[c, j]`, `token[c, j]`, where `mask[c, j]`. The 37 instructions share most of their
    words ("move the arm ..."), so the tree holds about a third of the padded batch's tokens."""

    first: torch.Tensor  # (n,) each candidate's first token, scored from the prompt's last logits
    tokens: torch.Tensor  # (N,)
    depth: torch.Tensor  # (N,)
    ancestors: torch.Tensor  # (N, N) bool: node i may attend to node j
    node: torch.Tensor  # (n, L)
    token: torch.Tensor  # (n, L)
    mask: torch.Tensor  # (n, L) bool
    counts: np.ndarray  # (n,) answer tokens of each candidate, EOS included
    key: tuple  # the candidates' token sequences: rows with equal keys are gathered at once


@lru_cache(maxsize=64)
def _candidate_tree(codec, human_turn: str, candidates: tuple[str, ...]) -> CandidateTree:
    """Cached because the 37 rarely change; the tree itself is cached on the tokens, so a question
    that changes every tick (an MCM shown the instructions that ran) costs one tokenisation."""
    return _tree_of(tuple(tuple(e) for e in codec.answers_ids(human_turn, candidates)))


@lru_cache(maxsize=256)
def _tree_of(encoded: tuple[tuple[int, ...], ...]) -> CandidateTree:
    """The prefix tree of the candidates' token sequences (each ending with EOS)."""
    index: dict[tuple[int, ...], int] = {}
    tokens, depth, parent = [], [], []
    for e in encoded:
        for j in range(1, len(e)):
            prefix = e[:j]
            if prefix not in index:
                index[prefix] = len(tokens)
                tokens.append(e[j - 1])
                depth.append(j - 1)
                parent.append(index.get(prefix[:-1], -1))
    ancestors = np.zeros((len(tokens), len(tokens)), dtype=bool)
    for i, up in enumerate(parent):  # a node sees what its parent sees, and itself (parents come first)
        if up >= 0:
            ancestors[i] = ancestors[up]
        ancestors[i, i] = True
    width = max(len(e) for e in encoded) - 1
    node = np.zeros((len(encoded), width), dtype=np.int64)
    token, mask = np.zeros_like(node), np.zeros((len(encoded), width), dtype=bool)
    for c, e in enumerate(encoded):
        for j in range(1, len(e)):
            node[c, j - 1], token[c, j - 1], mask[c, j - 1] = index[e[:j]], e[j], True
    return CandidateTree(
        first=torch.tensor([e[0] for e in encoded]), tokens=torch.tensor(tokens, dtype=torch.long),
        depth=torch.tensor(depth, dtype=torch.long), ancestors=torch.from_numpy(ancestors), node=torch.from_numpy(node),
        token=torch.from_numpy(token), mask=torch.from_numpy(mask), counts=np.array([len(e) for e in encoded]),
        key=encoded,
    )


@dataclass(frozen=True)
class ScoreRequest:
    """One scoring question: a frame, the human turn about it and the answers to score."""

    image: np.ndarray
    human_turn: str
    candidates: tuple[str, ...]


def score_candidates(mllm: MLLM, image: np.ndarray, human_turn: str, candidates: Sequence[str]) -> CandidateScores:
    """Total log-probability of each candidate answer (EOS included), one batched pass."""
    return score_candidates_many(mllm, [ScoreRequest(image, human_turn, tuple(candidates))])[0]


def score_candidates_many(mllm: MLLM, requests: Sequence[ScoreRequest]) -> list[CandidateScores]:
    """`score_candidates` for several frames at once, in one prefill and one tree pass, whatever
    their candidates (an MCM batch mixes first-turn answers and second-turn instructions).
    Prompts of different lengths are left-padded, trees of different sizes right-padded, and the
    padding is masked out and left out of the positions, so each request gets the scores it gets
    alone (to float rounding)."""
    for r in requests:
        if not r.candidates:
            raise ValueError("no candidates to score")
    # Each request tokenised once: (request, its prompt ids, its candidates' tree).
    prepared = [(r, mllm.codec.prompt_ids(r.human_turn), _candidate_tree(mllm.codec, r.human_turn, r.candidates))
                for r in requests]
    return _score_group(mllm, prepared)


# Attention implementations that take a custom 4D mask (the tree's); flash attention does not.
TREE_ATTENTION = ("sdpa", "eager")


def _left_padded(prompts: list[list[int]], pad_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(b, L) ids, each prompt right-aligned, and the (b, L) mask of its real tokens."""
    length = max(len(p) for p in prompts)
    ids = torch.full((len(prompts), length), pad_id, dtype=torch.long)
    real = torch.zeros((len(prompts), length), dtype=torch.bool)
    for i, prompt in enumerate(prompts):
        ids[i, length - len(prompt):] = torch.tensor(prompt)
        real[i, length - len(prompt):] = True
    return ids, real


def _tree_inputs(trees: list[CandidateTree], pad_id: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each row's tree nodes right-padded to the largest: (b, N) tokens and depths, and the
    (b, N, N) node-to-node visibility (a pad node sees only itself, so no row is fully masked)."""
    n = max(len(t.tokens) for t in trees)
    tokens = torch.full((len(trees), n), pad_id, dtype=torch.long)
    depth = torch.zeros((len(trees), n), dtype=torch.long)
    sees = torch.eye(n, dtype=torch.bool).repeat(len(trees), 1, 1)
    for i, tree in enumerate(trees):
        k = len(tree.tokens)
        tokens[i, :k], depth[i, :k], sees[i, :k, :k] = tree.tokens, tree.depth, tree.ancestors
    return tokens, depth, sees


def _prefill_batch(mllm: MLLM, images: Sequence[np.ndarray], prompts: list[list[int]]):
    """The prompts (token ids) with their images, left-padded, through the model once: (output
    with its cache, the (b, L) mask of real prompt tokens, each prompt's length)."""
    device, dtype = mllm.device, mllm.model.dtype
    lengths = torch.tensor([len(prompt) for prompt in prompts], device=device)
    ids, real = (t.to(device) for t in _left_padded(prompts, mllm.tokenizer.pad_token_id or 0))
    width = ids.shape[1]
    prefill = {}
    if bool((lengths != width).any()):  # causal over the real tokens; a pad sees itself only, so no row is fully masked
        causal = torch.ones((width, width), dtype=torch.bool, device=device).tril()
        allowed = (causal[None] & real[:, None, :]) | torch.eye(width, dtype=torch.bool, device=device)[None]
        prefill = {"attention_mask": torch.zeros(allowed.shape, dtype=dtype, device=device)
                   .masked_fill_(~allowed, torch.finfo(dtype).min)[:, None],
                   "position_ids": (real.long().cumsum(dim=1) - 1).clamp(min=0)}
    out = mllm.model(input_ids=ids, pixel_values=mllm.pixel_values(list(images)), use_cache=True, logits_to_keep=1,
                     **prefill)
    return out, real, lengths


@torch.inference_mode()
def _score_group(mllm: MLLM, group: list[tuple]) -> list[CandidateScores]:
    """One prefill and one tree pass for the requests of `group` (request, prompt ids, tree)."""
    attention = mllm.model.config._attn_implementation
    if attention not in TREE_ATTENTION:
        raise ValueError(f"scored decoding needs {' or '.join(TREE_ATTENTION)} attention; the model uses {attention!r}")
    device, dtype = mllm.device, mllm.model.dtype
    trees = [tree for _, _, tree in group]
    out, real, lengths = _prefill_batch(mllm, [r.image for r, _, _ in group], [prompt for _, prompt, _ in group])
    b, width = real.shape
    blocked = torch.finfo(dtype).min
    first = torch.log_softmax(out.logits[:, -1].float(), dim=-1)  # (b, vocab): log P(token 1 | prompt)
    # Rows whose candidates tokenise the same share a tree: their scores are gathered at once.
    by_tree: dict[tuple, list[int]] = {}
    for i, tree in enumerate(trees):
        by_tree.setdefault(tree.key, []).append(i)

    def rows_of(values: torch.Tensor, rows: list[int]) -> torch.Tensor:
        return values if len(rows) == b else values[rows]  # one candidate set (an MPM batch): no copy

    scored = {key: rows_of(first, rows)[:, trees[rows[0]].first.to(device)] for key, rows in by_tree.items()}  # (rows, n)
    if any(len(tree.tokens) for tree in trees):
        if len(by_tree) == 1:  # no padding: one tree, broadcast
            tokens, depth, sees = trees[0].tokens.repeat(b, 1), trees[0].depth[None], trees[0].ancestors[None]
        else:
            tokens, depth, sees = _tree_inputs(trees, mllm.tokenizer.pad_token_id or 0)
        tokens, depth, sees = tokens.to(device), depth.to(device), sees.to(device)
        n_nodes = tokens.shape[1]
        visible = torch.full((b, n_nodes, width + n_nodes), blocked, dtype=dtype, device=device)
        visible[:, :, :width].masked_fill_(real[:, None, :], 0)  # the prompt's real tokens
        visible[:, :, width:].masked_fill_(sees, 0)  # the node's own branch
        follow = mllm.model(input_ids=tokens, position_ids=lengths[:, None] + depth, attention_mask=visible[:, None],
                            cache=out.cache, use_cache=True)
        logp = torch.log_softmax(follow.logits.float(), dim=-1)  # (b, N, vocab)
        for key, rows in by_tree.items():
            tree = trees[rows[0]]
            if len(tree.tokens):
                node, token, mask = (t.to(device) for t in (tree.node, tree.token, tree.mask))
                # log P(token j+1 | prompt, tokens <= j), summed over each candidate's tokens
                scored[key] = scored[key] + (rows_of(logp, rows)[:, node, token] * mask).sum(dim=-1)
    results: list[CandidateScores | None] = [None] * b
    prompt_lengths = lengths.tolist()
    for key, rows in by_tree.items():
        for i, row in zip(rows, scored[key].cpu().numpy().astype(np.float64)):
            probabilities = np.exp(row - row.max())
            results[i] = CandidateScores(row, probabilities / probabilities.sum(), prompt_lengths[i], trees[i].counts)
    return results  # type: ignore[return-value]
