"""Scored decoding behind a micro-batcher: concurrent requests to an MPM or MCM server share
forward passes (see `phoenix.batching`). Used as the `scorer` of `predict_motion` and `correct`.

With several batch workers, scoring batches run at once (each on its own thread and core; the
model is only read), while a greedy generation or a chat answer has the model to itself:
`ModelLock` is shared by scoring batches and exclusive for the rest."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator, Sequence

import numpy as np

from phoenix.batching import BatchSettings, MicroBatcher
from phoenix.mllm.decoding import CandidateScores, ScoreRequest, score_candidates_many


class ModelLock:
    """Many holders of `shared()` at once, or one of `exclusive()`. A waiting exclusive holder
    lets no new shared holder in, so a generation is not starved by a stream of batches."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._shared = 0
        self._exclusive = False
        self._waiting = 0

    @contextlib.contextmanager
    def shared(self) -> Iterator[None]:
        with self._cond:
            self._cond.wait_for(lambda: not self._exclusive and not self._waiting)
            self._shared += 1
        try:
            yield
        finally:
            with self._cond:
                self._shared -= 1
                self._cond.notify_all()

    @contextlib.contextmanager
    def exclusive(self) -> Iterator[None]:
        with self._cond:
            self._waiting += 1
            self._cond.wait_for(lambda: not self._exclusive and not self._shared)
            self._waiting -= 1
            self._exclusive = True
        try:
            yield
        finally:
            with self._cond:
                self._exclusive = False
                self._cond.notify_all()


class ScoringBatcher:
    """Callable like `score_candidates`. `lock` is the backend's model lock: each batch holds it
    shared, so batches overlap each other but never a greedy generation on the same model."""

    def __init__(self, mllm, settings: BatchSettings, lock: ModelLock) -> None:
        self.mllm, self._lock = mllm, lock
        self._batcher: MicroBatcher[ScoreRequest, CandidateScores] = MicroBatcher(self._run, settings, name="mllm-scoring")

    def __call__(self, mllm, image: np.ndarray, human_turn: str, candidates: Sequence[str],
                 skip_below: float | None = None) -> CandidateScores:
        if mllm is not self.mllm:
            raise ValueError("this scorer batches another model")
        request = ScoreRequest(image, human_turn, tuple(candidates), skip_below)
        try:
            return self._batcher.run(request)
        except RuntimeError:
            if not self._batcher.closed:
                raise
            # Closed (the model was just replaced by a reload): its stragglers are answered alone.
            return self._run([request])[0]

    def _run(self, requests: Sequence[ScoreRequest]) -> list[CandidateScores]:
        with self._lock.shared():
            return score_candidates_many(self.mllm, requests)

    def info(self) -> dict:
        return self._batcher.info()

    def close(self) -> None:
        self._batcher.close()
