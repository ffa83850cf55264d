"""Simulator sessions: one TaskEnv per session, each on its own thread.

MuJoCo's EGL render context is bound to the thread that made it current, so every call for a
session runs on that session's single worker thread. Sessions are bounded in number and expire
when idle.
"""

from __future__ import annotations

import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, TypeVar

from services.simulator.environment import TaskEnv

T = TypeVar("T")


class SessionError(Exception):
    """Base for errors a client caused; `status` is the HTTP code to answer with."""

    status = 400


class SessionNotFound(SessionError):
    status = 404


class TooManySessions(SessionError):
    status = 429


class EpisodeOver(SessionError):
    status = 409


@dataclass
class Session:
    id: str
    env: TaskEnv
    executor: ThreadPoolExecutor
    last_used: float = field(default_factory=time.monotonic)
    closed: bool = False

    def run(self, fn: Callable[..., T], *args: Any) -> T:
        """Run fn(env, *args) on this session's thread."""
        self.last_used = time.monotonic()
        return self.executor.submit(fn, self.env, *args).result()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.executor.submit(self.env.close).result()
            self.executor.shutdown(wait=False)


class SessionManager:
    def __init__(self, max_sessions: int = 8, idle_timeout_s: float = 600.0) -> None:
        self.max_sessions = max_sessions
        self.idle_timeout_s = idle_timeout_s
        self._sessions: dict[str, Session] = {}
        self._reserved = 0  # slots held by sessions still being built
        self._lock = threading.Lock()

    def create(self, **env_kwargs: Any) -> Session:
        self.reap_idle()
        with self._lock:
            if len(self._sessions) + self._reserved >= self.max_sessions:
                raise TooManySessions(
                    f"session limit reached ({self.max_sessions}); delete a session or wait for idle ones "
                    f"to expire after {self.idle_timeout_s:.0f} s"
                )
            self._reserved += 1
        session_id = uuid.uuid4().hex[:12]
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"sim-{session_id}")
        try:
            env = executor.submit(lambda: TaskEnv(**env_kwargs)).result()
        except BaseException:
            executor.shutdown(wait=False)
            raise
        finally:
            with self._lock:
                self._reserved -= 1
        session = Session(session_id, env, executor)
        with self._lock:
            self._sessions[session_id] = session
        return session

    def get(self, session_id: str) -> Session:
        with self._lock:
            session = self._sessions.get(session_id)
        if session is None:
            raise SessionNotFound(f"unknown or closed session {session_id!r}")
        return session

    def delete(self, session_id: str) -> None:
        with self._lock:
            session = self._sessions.pop(session_id, None)
        if session is None:
            raise SessionNotFound(f"unknown or closed session {session_id!r}")
        session.close()

    def reap_idle(self) -> list[str]:
        now = time.monotonic()
        with self._lock:
            expired = [s for s in self._sessions.values() if now - s.last_used > self.idle_timeout_s]
            for s in expired:
                del self._sessions[s.id]
        for s in expired:
            s.close()
        return [s.id for s in expired]

    def __len__(self) -> int:
        return len(self._sessions)

    def close_all(self) -> None:
        with self._lock:
            sessions, self._sessions = list(self._sessions.values()), {}
        for s in sessions:
            s.close()
