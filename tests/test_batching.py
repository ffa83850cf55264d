"""Micro-batching: concurrent callers share one call of the batch function, each gets its own
answer (or its own copy of the batch's error), and a batched policy chunk is the chunk the same
request gets alone."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from support.policy_data import write_untrained_checkpoint

from phoenix.batching import BatchSettings, MicroBatcher, grouped


def test_concurrent_callers_share_batches_and_get_their_own_results():
    sizes: list[int] = []
    release = threading.Event()

    def double(items):
        release.wait(5)  # hold the first batch so the other callers queue up behind it
        sizes.append(len(items))
        return [2 * x for x in items]

    batcher = MicroBatcher(double, BatchSettings(max_batch=8, window_ms=50))
    with ThreadPoolExecutor(16) as pool:
        futures = [pool.submit(batcher.run, i) for i in range(16)]
        time.sleep(0.2)
        release.set()
        results = [f.result(timeout=10) for f in futures]
    batcher.close()
    assert results == [2 * i for i in range(16)]
    assert sum(sizes) == 16 and max(sizes) <= 8 and len(sizes) < 16  # bounded, and some batching happened
    assert batcher.items == 16 and batcher.batches == len(sizes)


def test_a_failing_batch_raises_in_every_caller_and_the_batcher_goes_on():
    calls = {"n": 0}

    def flaky(items):
        calls["n"] += 1
        if calls["n"] == 1:
            raise ValueError("boom")
        return list(items)

    batcher = MicroBatcher(flaky, BatchSettings(max_batch=4, window_ms=0))
    with pytest.raises(ValueError, match="boom"):
        batcher.run(1)
    assert batcher.run(2) == 2
    batcher.close()
    with pytest.raises(RuntimeError, match="closed"):
        batcher.run(3)


def test_a_batch_function_returning_the_wrong_count_is_an_error():
    batcher = MicroBatcher(lambda items: [], BatchSettings(max_batch=1, window_ms=0))
    with pytest.raises(RuntimeError, match="0 results for 1 items"):
        batcher.run(1)
    batcher.close()


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="max_batch"):
        BatchSettings(max_batch=0)
    with pytest.raises(ValueError, match="window_ms"):
        BatchSettings(window_ms=-1)


def test_grouped_runs_each_group_once_and_keeps_order():
    seen = []

    def fn(group):
        seen.append(list(group))
        return [x * 10 for x in group]

    assert grouped([1, 2, 3, 4, 5], lambda x: x % 2, fn) == [10, 20, 30, 40, 50]
    assert sorted(map(tuple, seen)) == [(1, 3, 5), (2, 4)]


@pytest.fixture(scope="module")
def runner(tmp_path_factory):
    from services.policy.inference import PolicyRunner

    return PolicyRunner.from_checkpoint(write_untrained_checkpoint(tmp_path_factory.mktemp("ckpt"), tasks=["Lift"]))


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_a_batched_chunk_is_the_chunk_the_request_gets_alone(runner, sampler):
    from services.policy.inference import ChunkRequest

    rng = np.random.default_rng(0)
    cfg = runner.config
    requests = [ChunkRequest(rng.integers(0, 256, (cfg.history, cfg.image_size, cfg.image_size, 3), dtype=np.uint8),
                             rng.normal(size=(cfg.history, cfg.proprio_dim)).astype(np.float32), motion, sampler, 5, 100 + motion)
                for motion in range(6)]
    alone = [runner.act_many([r])[0] for r in requests]
    together = runner.act_many(requests)
    for a, b in zip(alone, together):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    assert not np.allclose(together[0], together[1])  # different noise and instruction: different chunks


def test_several_workers_compute_batches_at_once_and_close_answers_everything_queued():
    running, peak, lock = [0], [0], threading.Lock()

    def slow(items):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.05)
        with lock:
            running[0] -= 1
        return [x + 1 for x in items]

    batcher = MicroBatcher(slow, BatchSettings(max_batch=1, window_ms=0, workers=2))
    futures = [batcher.submit(i) for i in range(6)]  # queued at once; two run at a time
    batcher.close()  # answers all six before the workers stop
    assert [f.result(timeout=5) for f in futures] == [1, 2, 3, 4, 5, 6]
    assert peak[0] == 2 and batcher.info()["workers"] == 2 and batcher.info()["busy_s"] >= 0.25
    with pytest.raises(ValueError, match="workers"):
        BatchSettings(workers=0)


def test_the_frame_cache_encodes_each_frame_once_and_forgets_the_oldest():
    import torch

    from services.policy.inference import FrameFeatureCache

    encoded: list[int] = []

    def encode(frames):
        encoded.append(len(frames))
        return frames.float().mean(dim=(1, 2, 3), keepdim=False)[:, None].repeat(1, 4)

    cache = FrameFeatureCache(capacity=3)
    a, b, c, d = (np.full((8, 8, 3), v, np.uint8) for v in (1, 2, 3, 4))
    first = cache.features([a, a, b], encode)  # a history padded with its oldest frame: a is encoded once
    assert encoded == [2] and torch.equal(first[0], first[1])
    cache.features([b, c], encode)  # the history moves on by one frame: only c is new
    assert encoded == [2, 1] and cache.info()["hits"] == 2 and cache.info()["misses"] == 3
    cache.features([d], encode)  # over capacity: a, the least recently used, goes
    cache.features([a], encode)
    assert encoded == [2, 1, 1, 1] and cache.info()["entries"] == 3


def test_chunks_from_cached_frames_are_the_chunks_from_the_images(tmp_path):
    from services.policy.inference import ChunkRequest, PolicyRunner

    checkpoint = write_untrained_checkpoint(tmp_path / "ckpt", tasks=["Lift"])
    cached, plain = PolicyRunner.from_checkpoint(checkpoint), PolicyRunner.from_checkpoint(checkpoint, frame_cache=0)
    rng = np.random.default_rng(1)
    cfg = cached.config
    frames = [rng.integers(0, 256, (cfg.image_size, cfg.image_size, 3), dtype=np.uint8) for _ in range(cfg.history + 2)]
    for step in range(3):  # a history moving on one frame a call: the cache hits from the second call
        request = ChunkRequest(np.stack(frames[step:step + cfg.history]), np.zeros((cfg.history, cfg.proprio_dim), np.float32),
                               step, None, None, step)
        np.testing.assert_allclose(cached.act_many([request])[0], plain.act_many([request])[0], rtol=1e-4, atol=1e-5)
    assert cached.frames.info()["hits"] == 2 * (cfg.history - 1) and plain.frames is None
