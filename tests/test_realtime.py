"""The realtime clock (orchestrator/realtime.py) over fakes: no rendering, no models.

Timing is asserted loosely (a lower bound the absolute deadlines guarantee, a generous upper
one for a loaded 2-core machine); what runs, in which order, and what is counted is asserted
exactly from the fake environment's log of executed actions."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from orchestrator.realtime import hold_action, run_episode_realtime
from orchestrator.rollout import EpisodeAborted, Frame, StepOutcome, policy_seed, run_episode

CHUNK = 4
SEED = 7


def _frame(step: int) -> Frame:
    return Frame(images={"agentview": np.full((2, 2, 3), step % 256, np.uint8)}, proprio=np.zeros(9), step=step)


class FakeEnv:
    """Steps instantly; logs every executed action and when; succeeds at `succeed_at`."""

    task_text = "do the thing"

    def __init__(self, horizon: int = 24, succeed_at: int | None = None, fail_at: int | None = None) -> None:
        self.horizon, self.succeed_at, self.fail_at = horizon, succeed_at, fail_at
        self.actions: list[np.ndarray] = []
        self.times: list[float] = []
        self.chunks: list[int] = []  # actions per env.step call
        self.stepping = threading.Event()  # set while a step runs (sim_state must never see one)

    def reset(self, seed: int) -> Frame:
        self.step_count = 0
        return _frame(0)

    def step(self, actions: np.ndarray) -> StepOutcome:
        self.stepping.set()
        frames, success = [], False
        for action in actions:
            if self.fail_at is not None and self.step_count == self.fail_at:
                raise EpisodeAborted("the robot refused")
            self.times.append(time.perf_counter())
            self.actions.append(action.copy())
            self.step_count += 1
            frames.append(_frame(self.step_count))
            success = self.succeed_at is not None and self.step_count >= self.succeed_at
            if success or self.step_count >= self.horizon:
                break
        self.chunks.append(len(frames))
        self.stepping.clear()
        return StepOutcome(frames, success or self.step_count >= self.horizon, success)

    def sim_state(self) -> np.ndarray:
        assert not self.stepping.is_set()
        return np.array([self.step_count], float)

    def oracle_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Two reads a few ms apart, as a robot's state and its gripper's command would be."""
        state = np.array([self.step_count], float)
        time.sleep(0.004)
        return state, np.array([self.step_count], float)

    def close(self) -> None:
        pass


class FakeInstructor:
    """Instruction = 3 (privileged state read, as a scripted oracle would); may raise at a tick."""

    def __init__(self, raise_at: int | None = None, error: Exception | None = None) -> None:
        self.raise_at, self.error, self.calls = raise_at, error, 0

    def next_instruction(self, env, frame: Frame) -> int:
        env.sim_state()
        if self.calls == self.raise_at:
            raise self.error
        self.calls += 1
        return 3

    def close(self) -> None:
        pass


class FakeActor:
    """Chunk of tick k: x delta 0.01 (k + 1), y delta 0.001 (j + 1) for its j-th action, gripper
    -1 on even ticks and +1 on odd ones; `delay(k)` seconds to think; logs seeds and frames."""

    def __init__(self, delay=lambda tick: 0.0, raise_at: int | None = None, error: Exception | None = None) -> None:
        self.delay, self.raise_at, self.error = delay, raise_at, error
        self.seeds: list[int] = []
        self.observed: list[int] = []
        self.threads: set[str] = set()

    def reset(self) -> None:
        self.observed = []

    def observe(self, frames: list[Frame]) -> None:
        self.observed.extend(f.step for f in frames)

    def act(self, instruction: int, seed: int) -> np.ndarray:
        tick = seed - policy_seed(SEED, 0)
        self.seeds.append(seed)
        self.threads.add(threading.current_thread().name)
        time.sleep(self.delay(tick))
        if tick == self.raise_at:
            raise self.error
        return chunk_of(tick)

    def close(self) -> None:
        pass


def chunk_of(tick: int) -> np.ndarray:
    chunk = np.zeros((CHUNK, 7))
    chunk[:, 0] = 0.01 * (tick + 1)
    chunk[:, 1] = 0.001 * np.arange(1, CHUNK + 1)
    chunk[:, 6] = 1.0 if tick % 2 else -1.0
    return chunk


def source(action: np.ndarray) -> tuple[int, int] | None:
    """(tick, position) of an action the fake actor made; None for a hold action."""
    if not action[:6].any():
        return None
    return round(action[0] / 0.01) - 1, round(action[1] / 0.001) - 1


def planner_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("planner")]


def test_actions_run_one_per_period_in_chunk_order_while_the_next_tick_is_planned():
    env, actor, rate = FakeEnv(horizon=24), FakeActor(), 40.0
    episode = run_episode_realtime(env, FakeInstructor(), actor, SEED, rate_hz=rate, record_camera="agentview")
    assert episode.reason == "horizon" and episode.steps == 24 and len(env.actions) == 24
    assert env.chunks == [1] * 24  # one action per period, each its own env.step
    # the planner keeps up: nothing substituted (a loaded machine may still start a step late)
    assert episode.held_steps == episode.tail_steps == 0 and episode.late_ticks <= episode.behind_steps
    # every chunk whole, in tick order
    assert [source(a) for a in env.actions] == [(k, j) for k in range(6) for j in range(CHUNK)]
    # absolute deadlines: never faster than the rate; loosely not much slower
    elapsed = env.times[-1] - env.times[0]
    assert elapsed >= 23 / rate - 1e-3
    assert elapsed < 3 * 24 / rate + 1.0
    # the pipeline: tick 0 from the reset frame, tick k+1 from the frame two steps before chunk k
    # runs out (the default lead of 2 periods); all planning off the clock's thread
    assert [t.step for t in episode.ticks] == [0, 2, 6, 10, 14, 18]
    assert actor.threads - {threading.current_thread().name} and not planner_threads()
    assert all(t.latency.keys() >= {"instructor", "actor", "env"} for t in episode.ticks)
    assert len(episode.frames) == 25 and episode.frames[-1][1] is None


class PairInstructor(FakeInstructor):
    """Reads (state, gripper command) as the look-ahead oracle does, and keeps every pair."""

    def __init__(self) -> None:
        super().__init__()
        self.pairs: list[tuple[float, float]] = []

    def next_instruction(self, env, frame: Frame) -> int:
        state, command = env.oracle_state()
        self.pairs.append((float(state[0]), float(command[0])))
        return 3


def test_the_planner_reads_state_and_gripper_command_from_one_step():
    # At 200 Hz a step falls inside the fake's 4 ms between the two reads unless the planner's
    # view holds the step lock across both (a forwarded, unlocked read gives mismatched pairs).
    env, instructor = FakeEnv(horizon=80), PairInstructor()
    run_episode_realtime(env, instructor, FakeActor(), SEED, rate_hz=200.0)
    assert len(instructor.pairs) >= 10
    assert all(state == command for state, command in instructor.pairs), instructor.pairs


def test_a_slow_actor_makes_late_ticks_whose_steps_hold_still_with_the_gripper_kept():
    period = 1 / 50.0
    env = FakeEnv(horizon=30)
    actor = FakeActor(delay=lambda tick: 0.0 if tick == 0 else 7 * period)  # the budget is 3-4 periods
    episode = run_episode_realtime(env, FakeInstructor(), actor, SEED, rate_hz=50.0)
    assert episode.steps == 30 and episode.tail_steps == 0
    kinds = [source(a) for a in env.actions]
    holds = [i for i, k in enumerate(kinds) if k is None]
    assert len(holds) == episode.held_steps > 0
    assert episode.late_ticks == sum(t.late for t in episode.ticks) >= 2
    assert all(t.late for t in episode.ticks[1:])  # each needs more than its chunk's time
    for i in holds:  # zero deltas, the gripper of the action before
        assert not env.actions[i][:6].any() and env.actions[i][6] == env.actions[i - 1][6]
        np.testing.assert_array_equal(env.actions[i], hold_action(env.actions[i - 1]))
    # a late chunk runs whole once it comes, in order
    executed = [k for k in kinds if k is not None]
    assert executed == [(k, j) for k in range(len(episode.ticks)) for j in range(CHUNK)][: len(executed)]
    assert episode.steps == episode.held_steps + len(executed)


def test_tail_repeats_the_previous_chunks_last_action_while_a_chunk_is_late():
    period = 1 / 50.0
    env = FakeEnv(horizon=30)
    actor = FakeActor(delay=lambda tick: 0.0 if tick == 0 else 7 * period)
    episode = run_episode_realtime(env, FakeInstructor(), actor, SEED, rate_hz=50.0, late="tail")
    assert episode.held_steps == 0 and episode.tail_steps > 0 and episode.late_ticks >= 2
    kinds = [source(a) for a in env.actions]
    repeats = [i for i in range(1, len(kinds)) if kinds[i] == kinds[i - 1]]
    assert len(repeats) == episode.tail_steps
    for i in repeats:  # the tail of the chunk before: its last action again
        assert kinds[i][1] == CHUNK - 1
        np.testing.assert_array_equal(env.actions[i], env.actions[i - 1])


@pytest.mark.parametrize("where", ["actor", "instructor"])
def test_an_abort_in_the_planner_ends_the_episode_with_its_reason_and_joins_the_thread(where):
    error = EpisodeAborted("the policy refused")
    actor = FakeActor(raise_at=2, error=error) if where == "actor" else FakeActor()
    instructor = FakeInstructor(raise_at=2, error=error) if where == "instructor" else FakeInstructor()
    env = FakeEnv(horizon=40)
    episode = run_episode_realtime(env, instructor, actor, SEED, rate_hz=50.0)
    assert episode.reason == "aborted: the policy refused"
    assert not episode.success and 4 < episode.steps < 40
    assert [t.tick for t in episode.ticks] == [0, 1]  # tick 1 was running when tick 2's plan failed
    assert not planner_threads()


def test_a_bug_in_the_planner_is_raised_to_the_caller_and_the_thread_is_joined():
    actor = FakeActor(raise_at=3, error=RuntimeError("bug"))
    with pytest.raises(RuntimeError, match="bug"):
        run_episode_realtime(FakeEnv(horizon=40), FakeInstructor(), actor, SEED, rate_hz=50.0)
    assert not planner_threads()


def test_an_abort_by_the_environment_waits_for_the_plan_in_flight():
    actor = FakeActor(delay=lambda tick: 0.1 if tick == 1 else 0.0)
    episode = run_episode_realtime(FakeEnv(horizon=40, fail_at=2), FakeInstructor(), actor, SEED, rate_hz=50.0)
    assert episode.reason == "aborted: the robot refused" and episode.steps == 2
    assert not planner_threads() and actor.seeds == [policy_seed(SEED, 0), policy_seed(SEED, 1)]


def test_the_seeds_and_frames_flow_as_in_the_stepped_loop():
    stepped_actor, realtime_actor = FakeActor(), FakeActor()
    stepped = run_episode(FakeEnv(horizon=40, succeed_at=18), FakeInstructor(), stepped_actor, SEED)
    env = FakeEnv(horizon=40, succeed_at=18)
    realtime = run_episode_realtime(env, FakeInstructor(), realtime_actor, SEED, rate_hz=50.0)
    assert stepped.reason == realtime.reason == "success" and stepped.steps == realtime.steps == 18
    ticks = len(realtime.ticks)
    assert [t.tick for t in realtime.ticks] == list(range(ticks)) and ticks == len(stepped.ticks) == 5
    assert realtime_actor.seeds[:ticks] == stepped_actor.seeds == [policy_seed(SEED, k) for k in range(ticks)]
    assert len(realtime_actor.seeds) <= ticks + 1  # at most one plan dropped at the end, never run
    # the actor saw every executed frame once, oldest first (up to the last plan)
    seen = realtime_actor.observed
    assert seen == list(range(len(seen))) and len(seen) >= 4 * (ticks - 1) - 3
    assert realtime.instructions == stepped.instructions


def test_a_shorter_lead_plans_each_tick_on_a_fresher_frame():
    """lead=k: a tick is planned k periods before the running chunk runs out, so it sees the frame
    4 - k steps into that chunk (lead 4, the chunk's length: its first frame)."""
    planned: dict[str, list[int]] = {}
    for lead in (4, 1):
        actor = FakeActor()
        episode = run_episode_realtime(FakeEnv(horizon=40), FakeInstructor(), actor, SEED, rate_hz=50.0, lead=lead)
        planned[str(lead)] = [t.step for t in episode.ticks]
        assert episode.late_ticks == 0 or lead == 1  # an instant actor is never late with time to think
    # Tick k >= 1 runs from step 4k. With lead 4 it is planned as tick k-1's chunk starts (on the
    # frame of step 4(k-1); for tick 1, step 1: the reset frame planned tick 0); with lead 1 one
    # period before that chunk runs out, on the frame of step 4k-1.
    assert planned["4"][1:4] == [1, 4, 8] and planned["1"][1:4] == [3, 7, 11]
    with pytest.raises(ValueError, match="lead"):
        run_episode_realtime(FakeEnv(), FakeInstructor(), FakeActor(), SEED, lead=0)


def test_render_needed_renders_only_the_frames_the_next_plan_reads():
    """The robot stand-in that costs what a camera costs: with the default lead (2) and a policy
    history of 2, a 4-step chunk renders its first two steps, whose frames are the last two the
    next plan reads (its newest, the MPM's), and skips the other two."""

    class RenderingEnv(FakeEnv):
        def step(self, actions: np.ndarray, render: bool = True) -> StepOutcome:
            self.renders = getattr(self, "renders", []) + [render]
            return super().step(actions)

    class HistoryActor(FakeActor):
        history_length = 2

        def observe(self, frames: list[Frame]) -> None:
            super().observe(frames)
            self.last_two = [f.step for f in frames[-2:]]

    env, actor = RenderingEnv(horizon=24), HistoryActor()
    episode = run_episode_realtime(env, FakeInstructor(), actor, SEED, rate_hz=50.0, render="needed")
    assert episode.steps == 24 and episode.late_ticks == 0
    assert env.renders[:12] == [True, True, False, False] * 3
    rendered = {i + 1 for i, r in enumerate(env.renders) if r}  # the frame after step i is step i + 1
    assert all(t.step in rendered for t in episode.ticks[1:])  # every plan's newest frame was rendered
    with pytest.raises(ValueError, match="history_length"):
        run_episode_realtime(FakeEnv(), FakeInstructor(), FakeActor(), SEED, render="needed")

    # The stepped clock likewise: each chunk's steps before the last two run without the camera,
    # in one call, then the two the next plan reads; a recorded video renders everything.
    env = RenderingEnv(horizon=10)
    episode = run_episode(env, FakeInstructor(), HistoryActor(), SEED, render="needed")
    assert episode.steps == 10 and env.chunks == [2, 2, 2, 2, 2] and env.renders == [False, True, False, True, True]
    env = RenderingEnv(horizon=8)
    run_episode(env, FakeInstructor(), HistoryActor(), SEED, render="needed", record_camera="agentview")
    assert env.renders == [True, True]
    with pytest.raises(ValueError, match="render"):
        run_episode_realtime(FakeEnv(), FakeInstructor(), FakeActor(), SEED, render="some")


def test_max_steps_cuts_the_episode_and_bad_arguments_are_refused():
    episode = run_episode_realtime(FakeEnv(horizon=40), FakeInstructor(), FakeActor(), SEED, rate_hz=100.0, max_steps=10)
    assert episode.steps == 10 and episode.reason == "max_steps"
    with pytest.raises(ValueError, match="rate_hz"):
        run_episode_realtime(FakeEnv(), FakeInstructor(), FakeActor(), SEED, rate_hz=0)
    with pytest.raises(ValueError, match="late"):
        run_episode_realtime(FakeEnv(), FakeInstructor(), FakeActor(), SEED, late="skip")


@pytest.mark.parametrize("args,message", [
    (["--clock", "sundial"], "--clock: must be 'stepped' or 'realtime'"),
    (["--clock", "realtime", "--rate-hz", "0"], "--rate-hz"),
    (["--clock", "realtime", "--late", "skip"], "--late: must be 'hold' or 'tail'"),
])
def test_eval_refuses_a_bad_clock_rate_or_late_rule(tmp_path, args, message):
    from typer.testing import CliRunner

    from phoenix.cli import app

    # refused before the checkpoint is read
    result = CliRunner().invoke(app, ["eval", "policy", "--checkpoint", str(tmp_path), "--task", "Lift", *args])
    assert result.exit_code == 2 and message in result.output, result.output


def test_the_server_refuses_a_bad_clock_or_rate_naming_the_field(tmp_path):
    from fastapi.testclient import TestClient

    from orchestrator.episodes import Servers
    from orchestrator.server import OrchestratorServerConfig, create_app
    from phoenix.launcher import free_port

    dead = f"http://127.0.0.1:{free_port()}"  # refused before any server is asked
    config = OrchestratorServerConfig(servers=Servers(simulator=dead, policy=dead, mpm=dead), run_dir=tmp_path)
    with TestClient(create_app(config)) as client:
        for body, field in (({"clock": "sundial"}, "body.clock"), ({"clock": "realtime", "rate_hz": 0}, "body.rate_hz")):
            answer = client.post("/v1/episodes", json={"task": "Lift", "method": "motion", "seed": 1, **body})
            assert answer.status_code == 422, answer.text
            assert [e["field"] for e in answer.json()["errors"]] == [field], answer.json()
