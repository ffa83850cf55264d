"""Two ways to read an instruction out of the MLLM.

- `generate`: greedy (or sampled) decoding with a KV cache, stopping at EOS; the caller snaps
  the text to the vocabulary.
- `score_candidates`: vocabulary-constrained scoring. The prompt (image + question) is run
  once; the candidates, as a prefix tree of their tokens, follow it in one forward pass with a
  tree attention mask (each token sees the prompt and its own branch). Returns each candidate's
  total log-probability and the distribution renormalised over the candidates.
  A request may ask for a verdict between its first candidate and the rest (`skip_below`): the
  tokens the rest share open a cheap first pass whose probability bounds theirs from above, and
  the rest are scored only when that bound reaches `skip_below` (the MCM's "No." against its
  "Yes." answers: most ticks are decided by a 4-node tree instead of a 258-node one).
"""

from __future__ import annotations

import os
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
    # `skip_below` requests: an upper bound on the rest's share, P(rest) / (P(first) + P(rest)),
    # from the probability of the tokens they all open with (distinct answers ending in EOS
    # cannot together be likelier than their shared opening).
    rest_bound: float | None = None
    skipped: bool = False  # the bound was under `skip_below`: the rest were not scored (logprobs -inf)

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
def _encoded(codec, human_turn: str, candidates: tuple[str, ...]) -> tuple[tuple[int, ...], ...]:
    """The candidates' token sequences after this question (each ending with EOS), tokenised
    once per question: a question that changes every tick (an MCM shown the instructions that
    ran) costs one batched tokenisation, and its trees come from the caches keyed on tokens."""
    return tuple(tuple(e) for e in codec.answers_ids(human_turn, candidates))


def _candidate_tree(codec, human_turn: str, candidates: tuple[str, ...]) -> CandidateTree:
    return _tree_of(_encoded(codec, human_turn, candidates))


def _bound_tree(codec, human_turn: str, candidates: tuple[str, ...]) -> CandidateTree | None:
    """The first candidate in full and the tokens every other candidate opens with (no EOS: the
    prefix's own probability); None when they share no token, or there is no other candidate."""
    return _opening_tree(_encoded(codec, human_turn, candidates))


@lru_cache(maxsize=256)
def _opening_tree(encoded: tuple[tuple[int, ...], ...]) -> CandidateTree | None:
    if len(encoded) < 2:
        return None
    shared = tuple(os.path.commonprefix(list(encoded[1:])))  # element-wise: the token ids they all open with
    return _tree_of((encoded[0], shared)) if shared else None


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
    skip_below: float | None = None  # a verdict, first candidate against the rest (module docstring)


def score_candidates(mllm: MLLM, image: np.ndarray, human_turn: str, candidates: Sequence[str],
                     skip_below: float | None = None) -> CandidateScores:
    """Total log-probability of each candidate answer (EOS included), one batched pass."""
    return score_candidates_many(mllm, [ScoreRequest(image, human_turn, tuple(candidates), skip_below)])[0]


def score_candidates_many(mllm: MLLM, requests: Sequence[ScoreRequest]) -> list[CandidateScores]:
    """`score_candidates` for several frames at once, in one prefill and one tree pass, whatever
    their candidates (an MCM batch mixes first-turn answers and second-turn instructions).
    Prompts of different lengths are left-padded, trees of different sizes right-padded, and the
    padding is masked out and left out of the positions, so each request gets the scores it gets
    alone (to float rounding)."""
    for r in requests:
        if not r.candidates:
            raise ValueError("no candidates to score")
    # Each request tokenised once: (request, its prompt ids, its candidates' tree, its bound's tree).
    prepared = [(r, mllm.codec.prompt_ids(r.human_turn), _candidate_tree(mllm.codec, r.human_turn, r.candidates),
                 _bound_tree(mllm.codec, r.human_turn, r.candidates) if r.skip_below is not None else None)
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


# A tree of no nodes: the rows of a bounded pass that have no bound to take.
_NO_TREE = _tree_of(((0,),))


@torch.inference_mode()
def _score_group(mllm: MLLM, group: list[tuple]) -> list[CandidateScores]:
    """One prefill for the requests of `group` (request, prompt ids, tree, bound tree or None);
    then, when some ask for a verdict, a pass over their small bound trees; then one pass over the
    full trees of every request not settled by its bound, from the same prompt cache."""
    attention = mllm.model.config._attn_implementation
    if attention not in TREE_ATTENTION:
        raise ValueError(f"scored decoding needs {' or '.join(TREE_ATTENTION)} attention; the model uses {attention!r}")
    out, real, lengths = _prefill_batch(mllm, [r.image for r, *_ in group], [prompt for _, prompt, *_ in group])
    first = torch.log_softmax(out.logits[:, -1].float(), dim=-1)  # (b, vocab): log P(token 1 | prompt)
    width, cache = real.shape[1], out.cache
    results: list[CandidateScores | None] = [None] * len(group)
    bounds: dict[int, float] = {}
    if any(bound is not None for *_, bound in group):
        scored = _tree_scores(mllm, first, cache, real, lengths, [bound or _NO_TREE for *_, bound in group])
        for i, (request, _, tree, bound) in enumerate(group):
            if bound is not None:
                bounds[i] = float(1.0 / (1.0 + np.exp(scored[i][0] - scored[i][1])))
                if bounds[i] < request.skip_below:
                    logprobs = np.full(len(tree.counts), -np.inf)
                    logprobs[0] = scored[i][0]
                    results[i] = CandidateScores(logprobs, (logprobs == logprobs[0]).astype(np.float64),
                                                 int(lengths[i]), tree.counts, bounds[i], skipped=True)
        rest = [i for i, r in enumerate(results) if r is None]
        if not rest:
            return results  # type: ignore[return-value]
        appended = cache.get_seq_length() - width
        if appended:  # back to the prompts: the full trees follow them, not the bound trees
            cache.crop(-appended)  # a negative count removes that many positions in every transformers version
        if len(rest) < len(group):
            cache.batch_select_indices(torch.tensor(rest, device=first.device))
    else:
        rest = list(range(len(group)))
    sub = (lambda t: t) if len(rest) == len(group) else (lambda t: t[rest])
    scored = _tree_scores(mllm, sub(first), cache, sub(real), sub(lengths), [group[i][2] for i in rest])
    for i, row in zip(rest, scored):
        probabilities = np.exp(row - row.max())
        results[i] = CandidateScores(row, probabilities / probabilities.sum(), int(lengths[i]), group[i][2].counts,
                                     bounds.get(i))
    return results  # type: ignore[return-value]


def _tree_scores(mllm: MLLM, first: torch.Tensor, cache, real: torch.Tensor, lengths: torch.Tensor,
                 trees: list[CandidateTree]) -> list[np.ndarray]:
    """Each row's candidates' total log-probabilities: their first tokens from the prompt's last
    logits `first`, the rest from one pass of every row's tree after its prompt in `cache`."""
    device, dtype = mllm.device, mllm.model.dtype
    b, width = real.shape
    blocked = torch.finfo(dtype).min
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
                            cache=cache, use_cache=True)
        logp = torch.log_softmax(follow.logits.float(), dim=-1)  # (b, N, vocab)
        for key, rows in by_tree.items():
            tree = trees[rows[0]]
            if len(tree.tokens):
                node, token, mask = (t.to(device) for t in (tree.node, tree.token, tree.mask))
                # log P(token j+1 | prompt, tokens <= j), summed over each candidate's tokens
                scored[key] = scored[key] + (rows_of(logp, rows)[:, node, token] * mask).sum(dim=-1)
    rows_out: list[np.ndarray | None] = [None] * b
    for key, rows in by_tree.items():
        for i, row in zip(rows, scored[key].cpu().numpy().astype(np.float64)):
            rows_out[i] = row
    return rows_out  # type: ignore[return-value]
