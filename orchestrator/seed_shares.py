"""How `--workers` splits a run's seeds (`corrections collect`, `eval policy`): contiguous shares,
so each worker's episodes are a range of seeds and a rerun finds them where they were."""

from __future__ import annotations


def seed_shares(seed: int, count: int, workers: int) -> list[tuple[int, int]]:
    """(first seed, how many) of each non-empty contiguous share, sizes differing by at most one."""
    sizes = [len(range(i, count, workers)) for i in range(workers)]
    return [(seed + sum(sizes[:i]), n) for i, n in enumerate(sizes) if n]
