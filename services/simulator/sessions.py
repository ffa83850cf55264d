"""A simulator session: one TaskEnv on its own thread.

MuJoCo's EGL render context is bound to the thread that made it current, so every call for a
session runs on that session's single worker thread. The table of sessions (bound, idle
expiry) is the shared `phoenix.sessions.SessionStore`.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, TypeVar

from services.simulator.environment import TaskEnv

T = TypeVar("T")


class Session:
    def __init__(self, **env_kwargs: Any) -> None:
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-session")
        try:
            self.env: TaskEnv = self.executor.submit(lambda: TaskEnv(**env_kwargs)).result()
        except BaseException:
            self.executor.shutdown(wait=False)
            raise
        self.closed = False
        self.correctors: dict[float, Any] = {}  # threshold -> ScriptedCorrector, built on first use

    def corrector(self, threshold: float):
        """The scripted corrector of this session's task and model (call on the session's thread)."""
        from services.simulator.correction import ScriptedCorrector

        if threshold not in self.correctors:
            self.correctors[threshold] = ScriptedCorrector(
                self.env.spec.name, self.env.model_xml(), threshold=threshold, variant=self.env.variant
            )
        corrector = self.correctors[threshold]
        corrector.set_model(self.env.model_xml())
        return corrector

    def run(self, fn: Callable[..., T], *args: Any) -> T:
        """Run fn(env, *args) on this session's thread."""
        return self.executor.submit(fn, self.env, *args).result()

    def close(self) -> None:
        """Close the correctors' shadows and the environment, each even when an earlier one raised
        (a shadow left broken by a bad model must not keep the environment and its thread alive);
        the first error is raised once everything is closed."""
        if self.closed:
            return
        self.closed = True
        errors: list[BaseException] = []
        for part in [*self.correctors.values(), self.env]:
            try:
                self.executor.submit(part.close).result()
            except Exception as exc:
                errors.append(exc)
        self.executor.shutdown(wait=False)
        if errors:
            raise errors[0]
