"""The instructions decided at an episode's last ticks: what an MCM trained with a history
(`corrections export --history K`) is shown beside the proposal, in process and over HTTP alike."""

from __future__ import annotations


class RecentInstructions:
    """The last `length` decided instructions of the current episode, oldest first. A corrector
    is not told when an episode starts, so a frame whose step is not after the last one seen
    starts a new one (every episode starts at step 0)."""

    def __init__(self, length: int) -> None:
        if length < 0:
            raise ValueError(f"history length must be >= 0, got {length}")
        self.length = length
        self._ran: list[int] = []
        self._last_step = -1

    def before(self, step: int) -> list[int]:
        """The instructions decided before the tick at `step` (empty without a history)."""
        if step <= self._last_step:
            self._ran.clear()
        self._last_step = step
        return list(self._ran)

    def ran(self, instruction: int) -> None:
        """The tick's decided instruction (the correction on a failure, else the proposal)."""
        if self.length:
            self._ran = (self._ran + [int(instruction)])[-self.length:]
