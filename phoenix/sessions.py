"""A bounded table of server-side sessions with idle expiry, shared by every server that keeps
per-client state (the simulator's environments, the policy's frame histories).

Slots are reserved before an item is built, so a slow build (an environment takes seconds)
cannot let more sessions in than the bound. Expiry is checked on every create and get, and by
`reap_idle`, which a server may also call periodically. A session in use (`with store.use(key)`)
is never reaped, and its idle clock starts when the call ends: a long call (an environment step,
a slow model) does not count as idle time. Items with a `close()` are closed when deleted,
expired or when the table is closed; a close that raises is logged and its slot freed all the same.

Sessions belong to the client that created them (its bearer token, browser session or address:
`phoenix.serving.client_identity`). One client holds at most `max_per_client`; a client at its
bound, or anyone when the table is full, takes back the longest-idle session (its own, or
anyone's) once that has sat idle for `reclaim_idle_s` -- so a crashed or fuzzing client cannot
lock the others out until the idle timeout, while sessions in active use are never touched.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

from phoenix.serving import ServiceError

T = TypeVar("T")
_log = logging.getLogger(__name__)


def bounds_from_env(prefix: str, reclaim_idle_s: float) -> dict:
    """A server config's per-client bounds from `{prefix}_MAX_SESSIONS_PER_CLIENT` (unset: the
    table's own bound) and `{prefix}_RECLAIM_IDLE_S` (unset: `reclaim_idle_s`)."""
    per_client = os.environ.get(f"{prefix}_MAX_SESSIONS_PER_CLIENT")
    return {"max_sessions_per_client": int(per_client) if per_client else None,
            "reclaim_idle_s": float(os.environ.get(f"{prefix}_RECLAIM_IDLE_S", reclaim_idle_s))}


PER_CLIENT_HELP = "sessions one client (token, browser session or address) may hold (default: --max-sessions)"
RECLAIM_HELP = "seconds idle after which a session may be taken back for a new one when the table is full"


class SessionStore(Generic[T]):
    def __init__(self, max_sessions: int, idle_timeout_s: float, *, kind: str = "session",
                 max_per_client: int | None = None, reclaim_idle_s: float = 60.0) -> None:
        if max_sessions < 1:
            raise ValueError(f"max_sessions must be >= 1, got {max_sessions}")
        if max_per_client is not None and max_per_client < 1:
            raise ValueError(f"max_per_client must be >= 1, got {max_per_client}")
        self.max_sessions, self.idle_timeout_s, self.kind = max_sessions, idle_timeout_s, kind
        self.max_per_client = min(max_per_client or max_sessions, max_sessions)
        self.reclaim_idle_s = reclaim_idle_s
        self._items: dict[str, tuple[T, float]] = {}
        self._owners: dict[str, str | None] = {}  # key -> the client that created it
        self._busy: dict[str, int] = {}  # key -> calls in progress
        self._reserved: dict[str | None, int] = {}  # client -> slots being built
        self._reclaimed: set[str] = set()  # keys given to another client (named in the 404)
        self.reclaims = 0
        self._lock = threading.Lock()

    def create(self, build: Callable[[], T], client: str | None = None) -> tuple[str, T]:
        """Build a new item in a reserved slot for `client` (see `phoenix.serving.client_identity`).
        A client at its own bound, or a full table, first takes back the longest-idle session
        (the client's own, or anyone's) idle for `reclaim_idle_s`; else 429."""
        self.reap_idle()
        with self._lock:
            mine = sum(1 for owner in self._owners.values() if owner == client) + self._reserved.get(client, 0)
            full = len(self._items) + sum(self._reserved.values()) >= self.max_sessions
            at_bound = mine >= self.max_per_client
            # A client at its bound gives up its own idle session, never someone else's.
            victim = self._reclaimable(client) if at_bound else self._reclaimable(None, anyone=True) if full else None
            if victim is None and at_bound and self.max_per_client < self.max_sessions:
                raise ServiceError(
                    429, None,
                    f"this client holds {mine} {self.kind}s, the most one client may ({self.max_per_client}); "
                    f"DELETE one, or let one sit idle for {self.reclaim_idle_s:.0f} s and it is reclaimed",
                )
            if victim is None and (full or at_bound):
                raise ServiceError(
                    429, None,
                    f"all {self.max_sessions} {self.kind}s are in use; DELETE one or wait for idle ones to expire "
                    f"after {self.idle_timeout_s:.0f} s",
                )
            evicted = self._pop(victim) if victim is not None else None
            if victim is not None:
                if len(self._reclaimed) > 10_000:  # only for the 404's wording: keep it bounded
                    self._reclaimed.clear()
                self._reclaimed.add(victim)
                self.reclaims += 1
            self._reserved[client] = self._reserved.get(client, 0) + 1
        if evicted is not None:
            _close(evicted)
        try:
            item = build()
        finally:
            with self._lock:
                self._reserved[client] -= 1
                if not self._reserved[client]:
                    del self._reserved[client]
        key = uuid.uuid4().hex[:16]
        with self._lock:
            self._items[key] = (item, time.monotonic())
            self._owners[key] = client
        return key, item

    def _reclaimable(self, client: str | None, anyone: bool = False) -> str | None:
        """The longest-idle session (of `client`, or of anyone) idle for `reclaim_idle_s`; the lock is held."""
        now = time.monotonic()
        idle = [(seen, k) for k, (_, seen) in self._items.items()
                if k not in self._busy and now - seen >= self.reclaim_idle_s and (anyone or self._owners.get(k) == client)]
        return min(idle)[1] if idle else None

    def _pop(self, key: str) -> T:
        self._owners.pop(key, None)
        return self._items.pop(key)[0]

    def get(self, key: str) -> T:
        """The item, its idle clock restarted; 404 naming `session_id` when there is none."""
        self.reap_idle()
        with self._lock:
            found = self._items.get(key)
            if found is None:
                why = (f"reclaimed for a new session after {self.reclaim_idle_s:.0f} s idle while the table was full"
                       if key in self._reclaimed else
                       f"never created, deleted, or expired after {self.idle_timeout_s:.0f} s idle")
                raise ServiceError(404, "session_id", f"no {self.kind} {key!r} ({why})")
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
            found = self._pop(key) if key in self._items else None
        if found is None:
            raise ServiceError(404, "session_id", f"no {self.kind} {key!r}")
        _close(found)

    def reap_idle(self) -> list[str]:
        now = time.monotonic()
        with self._lock:
            expired = [k for k, (_, seen) in self._items.items()
                       if now - seen > self.idle_timeout_s and k not in self._busy]
            items = [self._pop(k) for k in expired]
        for item in items:
            _close(item)
        return expired

    def close_all(self) -> None:
        with self._lock:
            items, self._items, self._owners = [i for i, _ in self._items.values()], {}, {}
        for item in items:
            _close(item)

    def __len__(self) -> int:
        return len(self._items)


def _close(item: object) -> None:
    """Close an item already out of the table. A close that raises is logged, never passed on:
    the slot is free either way, and a delete, an expiry or a reclaim must not fail (or stop
    closing the other items) because one environment would not shut down cleanly."""
    close = getattr(item, "close", None)
    if callable(close):
        try:
            close()
        except Exception:
            _log.exception("closing %s failed; its slot is freed anyway", type(item).__name__)
