"""Polling for a condition in tests that watch a running server (an episode, a page)."""

from __future__ import annotations

import time


def wait_until(predicate, timeout_s: float = 60.0, what: str = "condition", every_s: float = 0.05):
    """The first truthy value of `predicate()`, polled every `every_s`; AssertionError after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = predicate()
        if found:
            return found
        time.sleep(every_s)
    raise AssertionError(f"timed out waiting for {what}")
