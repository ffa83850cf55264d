"""benchmarks/planning_lag.py emulates the realtime clock's planning lead in stepped episodes:
the policy and the models see the frames the realtime planner would, in the same order."""

from __future__ import annotations

import numpy as np
from support.scripts import load_script
from test_realtime import FakeEnv, FakeInstructor

from orchestrator.rollout import run_episode


def _module():
    return load_script("benchmarks/planning_lag.py")


class RecordingActor:
    """A 4-action chunk per act; remembers every frame step it observed, in order."""

    def __init__(self) -> None:
        self.seen: list[int] = []

    def reset(self) -> None:
        self.seen = []

    def observe(self, frames) -> None:
        self.seen += [f.step for f in frames]

    def act(self, instruction: int, seed: int) -> np.ndarray:
        return np.zeros((4, 7))

    def close(self) -> None:
        pass


class FrameLog(FakeInstructor):
    def __init__(self) -> None:
        self.frames: list[int] = []

    def next_instruction(self, env, frame) -> int:
        self.frames.append(frame.step)
        return 0


def test_lag_two_plans_each_tick_two_steps_before_the_chunk_ends_and_keeps_every_frame_in_order():
    lag = _module()
    inner, models = RecordingActor(), FrameLog()
    actor = lag.LaggedActor(inner, 2)
    episode = run_episode(FakeEnv(horizon=16), lag.OnPlanFrame(models, actor), actor, seed=0)
    assert episode.steps == 16
    # Tick 0 on the reset frame; then on step 2, 6, 10 (two before each chunk's end), as the
    # realtime clock with plan lead 2 plans them.
    assert models.frames == [0, 2, 6, 10]
    assert inner.seen == list(range(0, 15))  # every frame, in order, the newest two held back


def test_lag_zero_is_the_stepped_clock():
    lag = _module()
    inner, models = RecordingActor(), FrameLog()
    actor = lag.LaggedActor(inner, 0)
    run_episode(FakeEnv(horizon=12), lag.OnPlanFrame(models, actor), actor, seed=0)
    assert models.frames == [0, 4, 8] and inner.seen == list(range(0, 13))
