"""Scored decoding behind a micro-batcher: concurrent requests to an MPM or MCM server share
forward passes (see `phoenix.batching`). Used as the `scorer` of `predict_motion` and `correct`."""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

from phoenix.batching import BatchSettings, MicroBatcher
from phoenix.mllm.decoding import CandidateScores, ScoreRequest, score_candidates_many


class ScoringBatcher:
    """Callable like `score_candidates`. `lock` is the backend's model lock: the batch runs under
    it, so batched scoring never overlaps a greedy generation on the same model."""

    def __init__(self, mllm, settings: BatchSettings, lock: threading.Lock) -> None:
        self.mllm, self._lock = mllm, lock
        self._batcher: MicroBatcher[ScoreRequest, CandidateScores] = MicroBatcher(self._run, settings, name="mllm-scoring")

    def __call__(self, mllm, image: np.ndarray, human_turn: str, candidates: Sequence[str]) -> CandidateScores:
        if mllm is not self.mllm:
            raise ValueError("this scorer batches another model")
        request = ScoreRequest(image, human_turn, tuple(candidates))
        try:
            return self._batcher.run(request)
        except RuntimeError:
            if not self._batcher.closed:
                raise
            # Closed (the model was just replaced by a reload): its stragglers are answered alone.
            return self._run([request])[0]

    def _run(self, requests: Sequence[ScoreRequest]) -> list[CandidateScores]:
        with self._lock:
            return score_candidates_many(self.mllm, requests)

    def info(self) -> dict:
        return self._batcher.info()

    def close(self) -> None:
        self._batcher.close()
