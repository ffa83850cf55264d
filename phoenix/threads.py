"""How many torch threads a run should take: the cores other processes leave idle.

On a shared machine a second OpenMP thread mostly waits for a core, and every parallel region
waits for it: measured here, the cpu policy trained 157 samples per CPU-second on 1 thread and
17 on 2 at load 11 (benchmarks/policy_train_throughput.py); an MCM fine-tune on 2 threads beside
one busy core ran at half the speed of 1 thread beside it (benchmarks/thread_contention.py), and
once, beside an MPM training, at a sixteenth of its speed alone. So `--threads 0` means: look at
what is busy now, and leave it its cores.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

PROC_STAT = Path("/proc/stat")


def _cpu_times(stat: Path = PROC_STAT) -> tuple[int, int]:
    """(busy, total) jiffies of all cores from the `cpu` line of /proc/stat."""
    fields = [int(x) for x in stat.read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    total = sum(fields[:8])  # guest time is already counted in user
    return total - idle, total


def busy_cores(interval: float = 0.5, stat: Path = PROC_STAT) -> float:
    """Cores busy over the next `interval` seconds (this process sleeps through it, so the
    figure is the other processes'); the 1-minute load average where /proc/stat is missing."""
    cores = os.cpu_count() or 1
    try:
        busy0, total0 = _cpu_times(stat)
        time.sleep(interval)
        busy1, total1 = _cpu_times(stat)
    except (OSError, ValueError, IndexError):
        try:
            return min(float(cores), os.getloadavg()[0])
        except OSError:
            return 0.0
    return cores * (busy1 - busy0) / max(total1 - total0, 1)


def auto_threads(busy: float | None = None, cores: int | None = None) -> int:
    """Torch threads for a run: the cores not busy now, at least 1."""
    cores = cores or os.cpu_count() or 1
    busy = busy_cores() if busy is None else busy
    return max(1, min(cores, round(cores - busy)))


def resolve_threads(requested: int) -> int:
    """A run's `--threads`: the number asked for, or with 0 (or less) the cores idle now."""
    return requested if requested > 0 else auto_threads()
