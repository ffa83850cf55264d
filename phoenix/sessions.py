"""A bounded table of server-side sessions with idle expiry, shared by every server that keeps
per-client state (the simulator's environments, the policy's frame histories).

Slots are reserved before an item is built, so a slow build (an environment takes seconds)
cannot let more sessions in than the bound. Expiry is checked on every create and get, and by
`reap_idle`, which a server may also call periodically. A session in use (`with store.use(key)`)
is never reaped, and its idle clock starts when the call ends: a long call (an environment step,
a slow model) does not count as idle time. Items with a `close()` are closed when deleted,
expired or when the table is closed.
"""

from __future__ import annotations

import contextlib
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

from phoenix.serving import ServiceError

T = TypeVar("T")


class SessionStore(Generic[T]):
    def __init__(self, max_sessions: int, idle_timeout_s: float, *, kind: str = "session") -> None:
        if max_sessions < 1:
            raise ValueError(f"max_sessions must be >= 1, got {max_sessions}")
        self.max_sessions, self.idle_timeout_s, self.kind = max_sessions, idle_timeout_s, kind
        self._items: dict[str, tuple[T, float]] = {}
        self._busy: dict[str, int] = {}  # key -> calls in progress
        self._reserved = 0
        self._lock = threading.Lock()

    def create(self, build: Callable[[], T]) -> tuple[str, T]:
        """Build a new item in a reserved slot; 429 when every slot is taken."""
        self.reap_idle()
        with self._lock:
            if len(self._items) + self._reserved >= self.max_sessions:
                raise ServiceError(
                    429, None,
                    f"all {self.max_sessions} {self.kind}s are in use; DELETE one or wait for idle ones to expire "
                    f"after {self.idle_timeout_s:.0f} s",
                )
            self._reserved += 1
        try:
            item = build()
        finally:
            with self._lock:
                self._reserved -= 1
        key = uuid.uuid4().hex[:16]
        with self._lock:
            self._items[key] = (item, time.monotonic())
        return key, item

    def get(self, key: str) -> T:
        """The item, its idle clock restarted; 404 naming `session_id` when there is none."""
        self.reap_idle()
        with self._lock:
            found = self._items.get(key)
            if found is None:
                raise ServiceError(
                    404, "session_id",
                    f"no {self.kind} {key!r} (never created, deleted, or expired after {self.idle_timeout_s:.0f} s idle)",
                )
            self._items[key] = (found[0], time.monotonic())
            return found[0]

    @contextlib.contextmanager
    def use(self, key: str) -> Iterator[T]:
        """The item for the length of a call: not reaped meanwhile, idle clock restarted after."""
        item = self.get(key)
        with self._lock:
            self._busy[key] = self._busy.get(key, 0) + 1
        try:
            yield item
        finally:
            with self._lock:
                self._busy[key] -= 1
                if not self._busy[key]:
                    del self._busy[key]
                if key in self._items:
                    self._items[key] = (self._items[key][0], time.monotonic())

    def delete(self, key: str) -> None:
        with self._lock:
            found = self._items.pop(key, None)
        if found is None:
            raise ServiceError(404, "session_id", f"no {self.kind} {key!r}")
        _close(found[0])

    def reap_idle(self) -> list[str]:
        now = time.monotonic()
        with self._lock:
            expired = [k for k, (_, seen) in self._items.items()
                       if now - seen > self.idle_timeout_s and k not in self._busy]
            items = [self._items.pop(k)[0] for k in expired]
        for item in items:
            _close(item)
        return expired

    def close_all(self) -> None:
        with self._lock:
            items, self._items = [i for i, _ in self._items.values()], {}
        for item in items:
            _close(item)

    def __len__(self) -> int:
        return len(self._items)


def _close(item: object) -> None:
    close = getattr(item, "close", None)
    if callable(close):
        close()
