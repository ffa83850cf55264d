"""Two ways to read an instruction out of the MLLM.

- `generate`: greedy (or sampled) decoding with a KV cache, stopping at EOS; the caller snaps
  the text to the vocabulary.
- `score_candidates`: vocabulary-constrained scoring. The prompt (image + question) is run
  once; its cache is repeated for every candidate and all continuations are scored in one
  batched forward pass. Returns each candidate's total log-probability and the distribution
  renormalised over the candidates.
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
    ids = mllm.codec.prompt_ids(human_turn)
    input_ids = torch.tensor([ids], device=mllm.device)
    out = mllm.model(input_ids=input_ids, pixel_values=mllm.pixel_values([image]), use_cache=True, logits_to_keep=1)
    return out.logits[0, -1].float(), out.cache, len(ids)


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


@lru_cache(maxsize=64)
def _candidate_batch(codec, human_turn: str, candidates: tuple[str, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-padded candidate ids (n, L) and their mask; cached because the 37 rarely change."""
    encoded = [codec.answer_ids(human_turn, c) for c in candidates]
    length = max(len(e) for e in encoded)
    ids = torch.full((len(encoded), length), codec.tokenizer.pad_token_id or 0, dtype=torch.long)
    mask = torch.zeros((len(encoded), length), dtype=torch.bool)
    for i, e in enumerate(encoded):
        ids[i, : len(e)] = torch.tensor(e)
        mask[i, : len(e)] = True
    return ids, mask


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
    """`score_candidates` for several frames at once: requests whose prompts have the same token
    length and whose candidates tokenise the same share one prefill and one continuation pass
    (same-length prompts need no padding, so each request's scores are the ones it gets alone)."""
    from phoenix.batching import grouped

    for r in requests:
        if not r.candidates:
            raise ValueError("no candidates to score")
    # Each request tokenised once: (request, its prompt ids, its candidates' ids and mask).
    prepared = [(r, mllm.codec.prompt_ids(r.human_turn), *_candidate_batch(mllm.codec, r.human_turn, r.candidates))
                for r in requests]

    def key(item) -> tuple:
        _, prompt, ids, _ = item
        return len(prompt), ids.shape, ids.numpy().tobytes()

    return grouped(prepared, key, lambda group: _score_group(mllm, group))


@torch.inference_mode()
def _score_group(mllm: MLLM, group: list[tuple]) -> list[CandidateScores]:
    """One prefill and one continuation pass for requests of the same prompt length and candidates."""
    _, _, ids, mask = group[0]
    ids, mask = ids.to(mllm.device), mask.to(mllm.device)
    prompts = torch.tensor([prompt for _, prompt, _, _ in group], device=mllm.device)
    out = mllm.model(input_ids=prompts, pixel_values=mllm.pixel_values([r.image for r, _, _, _ in group]),
                     use_cache=True, logits_to_keep=1)
    b, n = len(group), ids.shape[0]
    total = torch.log_softmax(out.logits[:, -1].float(), dim=-1)[:, ids[:, 0]]  # (b, n): log P(token 1 | prompt)
    if ids.shape[1] > 1:
        cache = out.cache
        cache.batch_repeat_interleave(n)  # (b * n): every prompt's cache once per candidate, prompt-major
        # Right padding needs no attention mask: real tokens never attend to later positions.
        follow = mllm.model(input_ids=ids[:, :-1].repeat(b, 1), cache=cache, use_cache=True)
        logp = torch.log_softmax(follow.logits.float(), dim=-1)
        following = logp.gather(-1, ids[:, 1:].repeat(b, 1)[..., None])[..., 0]  # log P(token j+1 | prompt, <=j)
        total = total + (following * mask[:, 1:].repeat(b, 1)).sum(dim=1).view(b, n)
    counts = mask.sum(dim=1).cpu().numpy()
    results = []
    for row in total.cpu().numpy().astype(np.float64):
        probabilities = np.exp(row - row.max())
        results.append(CandidateScores(row, probabilities / probabilities.sum(), prompts.shape[1], counts))
    return results
