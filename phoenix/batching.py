"""Micro-batching for model servers: concurrent requests share one forward pass.

FastAPI runs sync routes in a thread pool, so N robots calling `/v1/act` at once are N threads.
Each submits its item and waits; one worker thread takes the first waiting item, gathers
whatever else arrives within a short window (bounded by `max_batch`), runs the batch function
once and hands every caller its own result (or its own exception). A lone client pays at most
the window; with many, the per-call overhead of a small model (hundreds of tiny ops) is paid
once per batch instead of once per request. While one batch runs, the next callers queue, so
batches form by themselves under load; the window only lets a batch's callers, answered
together, rejoin together.

`window_ms = 0` still batches what is already queued; `max_batch = 1` turns batching off.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Generic, TypeVar

In = TypeVar("In")
Out = TypeVar("Out")


MAX_BATCH_HELP = "concurrent requests answered in one forward pass at most (1: no batching)"
WINDOW_HELP = "milliseconds the first waiting request waits for others to join its batch"


WORKERS_HELP = ("batches computed at once, each on its own thread (torch releases the GIL inside ops, so a "
                "second batch uses a second core while the first runs)")


@dataclass(frozen=True)
class BatchSettings:
    max_batch: int = 32
    window_ms: float = 2.0
    workers: int = 1

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {self.max_batch}")
        if self.window_ms < 0:
            raise ValueError(f"window_ms must be >= 0, got {self.window_ms}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")

    @classmethod
    def from_env(cls, prefix: str, default: "BatchSettings | None" = None) -> "BatchSettings":
        """`{prefix}_MAX_BATCH`, `{prefix}_BATCH_WINDOW_MS` and `{prefix}_BATCH_WORKERS`, else `default`'s."""
        import os

        default = default or cls()
        return cls(int(os.environ.get(f"{prefix}_MAX_BATCH", default.max_batch)),
                   float(os.environ.get(f"{prefix}_BATCH_WINDOW_MS", default.window_ms)),
                   int(os.environ.get(f"{prefix}_BATCH_WORKERS", default.workers)))


class MicroBatcher(Generic[In, Out]):
    """`run(item)` from any thread; `fn(items) -> results` (same length, same order) runs on a
    worker thread, one batch per worker at a time (`settings.workers`; `fn` must then be safe to
    call from several threads at once). An exception from `fn` goes to every caller of that batch."""

    def __init__(self, fn: Callable[[Sequence[In]], Sequence[Out]], settings: BatchSettings = BatchSettings(),
                 name: str = "batcher") -> None:
        self.fn, self.settings = fn, settings
        self._queue: queue.Queue[tuple[In, Future] | None] = queue.Queue()
        self._closed = False
        self._closing = threading.Lock()
        self._last_size = 0
        self._counting = threading.Lock()
        self.batches = 0  # counters for /v1/info and benchmarks
        self.items = 0
        self.busy_s = 0.0  # wall time inside the batch function, summed over workers
        self._workers = [threading.Thread(target=self._serve, name=f"{name}-{i}", daemon=True)
                         for i in range(settings.workers)]
        for worker in self._workers:
            worker.start()

    def run(self, item: In) -> Out:
        return self.submit(item).result()

    def submit(self, item: In) -> Future:
        """Queue `item`; the future holds its result. An async route awaits it
        (`asyncio.wrap_future`) instead of parking a thread-pool thread on `run`."""
        future: Future = Future()
        with self._closing:  # nothing is queued behind the worker's stop mark
            if self._closed:
                raise RuntimeError("batcher is closed")
            self._queue.put((item, future))
        return future

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def mean_batch(self) -> float:
        return self.items / self.batches if self.batches else 0.0

    def info(self) -> dict:
        return {"max_batch": self.settings.max_batch, "window_ms": self.settings.window_ms,
                "batches": self.batches, "items": self.items, "mean_batch": round(self.mean_batch, 2),
                "busy_s": round(self.busy_s, 3), "workers": self.settings.workers}

    def close(self) -> None:
        """Answer what is queued, then stop the workers; later `run` calls raise RuntimeError."""
        with self._closing:
            if self._closed:
                return
            self._closed = True
            for _ in self._workers:  # one stop mark each, behind everything queued
                self._queue.put(None)
        for worker in self._workers:
            worker.join(timeout=30)

    def _gather(self, first: tuple[In, Future]) -> tuple[list[tuple[In, Future]], bool]:
        """The first item, everything already queued, and for at most the window the callers the
        last batch served (they tend to come back together); a lone client never waits."""
        batch, stop = [first], False
        deadline = time.perf_counter() + self.settings.window_ms / 1e3
        expected = min(self.settings.max_batch, max(1, self._last_size))
        while len(batch) < self.settings.max_batch:
            remaining = deadline - time.perf_counter() if len(batch) < expected else 0.0
            try:
                entry = self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if entry is None:
                stop = True
                break
            batch.append(entry)
        return batch, stop

    def _serve(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch, stop = self._gather(first)
            live = [(item, future) for item, future in batch if future.set_running_or_notify_cancel()]
            if live:
                self._run(live)
            if stop:
                return

    def _run(self, batch: list[tuple[In, Future]]) -> None:
        start = time.perf_counter()
        try:
            results = self.fn([item for item, _ in batch])
            if len(results) != len(batch):
                raise RuntimeError(f"batch function returned {len(results)} results for {len(batch)} items")
        except BaseException as exc:  # noqa: BLE001  (every waiting caller gets the error)
            for _, future in batch:
                future.set_exception(exc)
            return
        finally:
            with self._counting:
                self.busy_s += time.perf_counter() - start
        self._last_size = len(batch)
        with self._counting:
            self.batches += 1
            self.items += len(batch)
        for (_, future), result in zip(batch, results):
            future.set_result(result)


def grouped(items: Sequence[In], key: Callable[[In], object], fn: Callable[[list[In]], list[Out]]) -> list[Out]:
    """`fn` over each group of items with equal `key` (items that can share one forward pass),
    results back in the items' order."""
    groups: dict[object, list[int]] = {}
    for i, item in enumerate(items):
        groups.setdefault(key(item), []).append(i)
    results: list[Out | None] = [None] * len(items)
    for index in groups.values():
        for i, out in zip(index, fn([items[i] for i in index])):
            results[i] = out
    return results  # type: ignore[return-value]
