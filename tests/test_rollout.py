"""The episode loop runs the same episode in process and through real servers.

Same seeds, same models: the simulator, the policy and the MPM as uvicorn processes against the
in-process TaskEnv, PolicyRunner and MPM checkpoint. Frames travel as lossless PNG, actions and
proprio as JSON floats, every executed step's frame reaches the policy's history, and the
sampling noise is seeded per tick, so instructions, steps and the final state agree exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import RunningServer
from support.mpm import shared_tiny_checkpoint
from support.policy_data import write_untrained_checkpoint

from orchestrator.rollout import Correction, run_episode

TASK, SEED, STEPS = "Lift", 100_003, 14  # 14 steps: three full chunks and a cut one


@pytest.fixture(scope="module")
def policy_checkpoint(tmp_path_factory):
    return write_untrained_checkpoint(tmp_path_factory.mktemp("rollout_policy"), tasks=[TASK])


@pytest.fixture(scope="module")
def servers(policy_checkpoint):
    started = {
        "policy": RunningServer(["serve", "policy", "--checkpoint", str(policy_checkpoint), "--threads", "1"]),
        "mpm": RunningServer(["serve", "mpm", "--checkpoint", str(shared_tiny_checkpoint())]),
    }
    yield {name: s.url for name, s in started.items()}
    for s in started.values():
        s.stop()


@pytest.fixture()
def one_thread():
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)  # as the servers run: the same kernels, the same floats
    yield
    torch.set_num_threads(before)


class FlipGripperEveryThirdTick:
    """A corrector stand-in: flags every third tick and decides another instruction."""

    def check(self, env, frame, proposal: int) -> Correction:
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls % 3:
            return Correction(failure=False, instruction=proposal)
        return Correction(failure=True, instruction=(proposal + 18) % 37, failure_type="test")

    def close(self) -> None:
        pass


def _in_process(policy_checkpoint, render="all", speculate=False):
    from orchestrator.local import LocalEnvironment, LocalPolicyActor, MPMInstructor
    from services.policy.inference import PolicyRunner

    runner = PolicyRunner.from_checkpoint(policy_checkpoint)
    env = LocalEnvironment(TASK, image_size=runner.config.image_size, seed=SEED)
    try:
        instructor = MPMInstructor(shared_tiny_checkpoint(), env.task_text)
        episode = run_episode(env, instructor, LocalPolicyActor(runner), SEED, max_steps=STEPS,
                              corrector=FlipGripperEveryThirdTick(), render=render, speculate=speculate)
        return episode, env.env.observation().proprio
    finally:
        env.close()


def _over_http(urls, simulator_url, render="all", images_for_history=False, speculate=False):
    from orchestrator.remote import (
        RemoteEnvironment,
        RemoteMPMInstructor,
        RemotePolicyActor,
    )
    from services.mpm.client import MPMClient
    from services.policy.client import PolicyClient
    from services.simulator.client import SimulatorClient

    with SimulatorClient(simulator_url) as sim, PolicyClient(urls["policy"]) as policy, MPMClient(urls["mpm"]) as mpm:
        size = policy.info()["details"]["image_size"]
        actor = RemotePolicyActor(policy)
        env = RemoteEnvironment(sim, TASK, image_size=size, seed=SEED,
                                image_history=actor.history_length if images_for_history else None)
        try:
            episode = run_episode(env, RemoteMPMInstructor(mpm, env.task_text), actor, SEED, max_steps=STEPS,
                                  corrector=FlipGripperEveryThirdTick(), render=render, speculate=speculate)
            return episode, sim.observation(env.session_id).proprio.flat()
        finally:
            env.close()
            actor.close()


# needed: each chunk's first two steps skip the camera; images for the history: the simulator
# sends images for a chunk's newest H frames only (as orchestrator/episodes.py asks).
# speculate: the chunk for each proposal is asked for while the corrector checks it, and asked
# again for a corrected one (every third tick here): still the same episode.
@pytest.mark.parametrize("render, images_for_history, speculate",
                         [("all", False, False), ("all", True, False), ("needed", True, False), ("needed", True, True)])
def test_the_same_episode_in_process_and_through_the_servers(servers, simulator_server, policy_checkpoint, one_thread,
                                                             render, images_for_history, speculate):
    local, local_proprio = _in_process(policy_checkpoint, render)
    remote, remote_proprio = _over_http(servers, simulator_server.url, render, images_for_history, speculate)
    if speculate:
        assert "actor_discarded" in remote.ticks[2].latency and "actor_discarded" not in remote.ticks[1].latency
        guessed, _ = _in_process(policy_checkpoint, render, speculate=True)
        assert guessed.instructions == local.instructions and guessed.steps == local.steps
    assert local.steps == remote.steps == STEPS and len(local.ticks) == 4
    assert [t.proposal for t in local.ticks] == [t.proposal for t in remote.ticks]
    assert local.instructions == remote.instructions
    assert local.ticks[2].decided != local.ticks[2].proposal  # the corrector's tick ran its own instruction
    assert local.success == remote.success
    np.testing.assert_array_equal(local_proprio, remote_proprio)


def test_record_keeps_every_step_with_its_instruction(policy_checkpoint, one_thread):
    from orchestrator.local import LocalEnvironment, LocalPolicyActor
    from services.policy.inference import PolicyRunner

    class Constant:
        def next_instruction(self, env, frame) -> int:
            return 6

        def close(self) -> None:
            pass

    runner = PolicyRunner.from_checkpoint(policy_checkpoint)
    env = LocalEnvironment(TASK, image_size=runner.config.image_size)
    try:
        episode = run_episode(env, Constant(), LocalPolicyActor(runner), SEED, max_steps=10, record_camera="agentview")
    finally:
        env.close()
    assert episode.steps == 10 and len(episode.ticks) == 3  # 4 + 4 + the 2 left
    assert len(episode.frames) == 11 and [i for _, i, _ in episode.frames] == [6] * 10 + [None]
    assert not any(fixed for *_, fixed in episode.frames)  # no corrector: nothing corrected
    assert episode.frames[0][0].shape == (84, 84, 3)


@pytest.fixture(scope="module")
def oracle_simulator():
    server = RunningServer(["serve", "simulator", "--max-sessions", "2", "--privileged"])
    yield server
    server.stop()


def test_the_oracle_and_the_scripted_corrector_agree_in_process_and_over_http(
        servers, oracle_simulator, policy_checkpoint, one_thread):
    """Oracle instructions from the simulator's oracle route, checked by its scripted corrector,
    are the in-process look-ahead's."""
    from orchestrator.local import LocalEnvironment, LocalPolicyActor, ScriptedCorrectorAdapter, oracle_instructor
    from orchestrator.remote import RemoteEnvironment, RemoteOracleInstructor, RemotePolicyActor, RemoteScriptedCorrector
    from services.policy.client import PolicyClient
    from services.policy.inference import PolicyRunner
    from services.simulator.client import SimulatorClient

    class Contrary:
        """An instructor that is always wrong the same way: the oracle's instruction, mirrored."""

        def __init__(self, inner) -> None:
            self.inner = inner

        def next_instruction(self, env, frame) -> int:
            return (self.inner.next_instruction(env, frame) + 18) % 37

        def close(self) -> None:
            self.inner.close()

    runner = PolicyRunner.from_checkpoint(policy_checkpoint)
    env = LocalEnvironment("Stack_D0", image_size=runner.config.image_size, seed=SEED)
    try:
        local = run_episode(env, Contrary(oracle_instructor(env, "Stack_D0", 0.3)), LocalPolicyActor(runner), SEED,
                            max_steps=12, corrector=ScriptedCorrectorAdapter(env, "Stack_D0", 0.3))
    finally:
        env.close()
    with SimulatorClient(oracle_simulator.url) as sim, PolicyClient(servers["policy"]) as policy:
        renv = RemoteEnvironment(sim, "Stack_D0", image_size=runner.config.image_size, seed=SEED)
        actor = RemotePolicyActor(policy)
        try:
            remote = run_episode(renv, Contrary(RemoteOracleInstructor()), actor, SEED, max_steps=12,
                                 corrector=RemoteScriptedCorrector())
        finally:
            renv.close()
            actor.close()
    assert [t.proposal for t in local.ticks] == [t.proposal for t in remote.ticks]
    assert local.instructions == remote.instructions
    assert all(t.correction.failure and t.decided != t.proposal for t in remote.ticks)  # every mirror is caught
    assert [t.correction.failure_type for t in local.ticks] == [t.correction.failure_type for t in remote.ticks]
    assert all("red cube" in t.correction.reflection for t in remote.ticks)


def test_an_instructor_that_goes_quiet_is_held_then_the_episode_ends_with_the_reason(policy_checkpoint, one_thread):
    from orchestrator.local import LocalEnvironment, LocalPolicyActor
    from orchestrator.rollout import HoldLast, Unavailable
    from services.policy.inference import PolicyRunner

    class Flaky:
        """Answers 6 twice, then never again."""

        def __init__(self) -> None:
            self.calls = 0

        def next_instruction(self, env, frame) -> int:
            self.calls += 1
            if self.calls > 2:
                raise Unavailable("MPM server answered 503")
            return 6

        def close(self) -> None:
            pass

    runner = PolicyRunner.from_checkpoint(policy_checkpoint)
    env = LocalEnvironment(TASK, image_size=runner.config.image_size, seed=SEED)
    try:
        held = HoldLast(Flaky(), max_held=3)
        episode = run_episode(env, held, LocalPolicyActor(runner), SEED, max_steps=60)
    finally:
        env.close()
    assert episode.instructions == [6] * 5 and held.held_total == 4  # 2 answered, 3 held, the 4th aborts
    assert episode.reason.startswith("aborted: instructor unavailable for 4 tick(s)") and not episode.success
    assert episode.steps == 20


class _Chunks:
    """An actor whose chunk is its instruction, that notes when each act ran."""

    history_length = 2

    def __init__(self, fail_on: int | None = None) -> None:
        self.calls: list[tuple[int, int]] = []
        self.fail_on = fail_on
        self.busy = False

    def reset(self) -> None:
        pass

    def observe(self, frames) -> None:
        pass

    def act(self, instruction: int, seed: int) -> np.ndarray:
        import time

        from orchestrator.rollout import EpisodeAborted

        assert not self.busy, "the actor was called twice at once"
        self.busy = True
        time.sleep(0.02)
        self.calls.append((instruction, seed))
        self.busy = False
        if instruction == self.fail_on:
            raise EpisodeAborted(f"policy failed on {instruction}")
        return np.full((4, 7), instruction / 100.0)


class _SlowFlipper(FlipGripperEveryThirdTick):
    """Checks take 50 ms, long enough for the speculative chunk to be asked for meanwhile."""

    def __init__(self, actor: _Chunks) -> None:
        self.actor, self.seen_busy = actor, 0

    def check(self, env, frame, proposal: int) -> Correction:
        import time

        time.sleep(0.05)
        self.seen_busy += len(self.actor.calls) > 0
        return super().check(env, frame, proposal)


class _AlwaysCorrects(_SlowFlipper):
    def check(self, env, frame, proposal: int) -> Correction:
        super().check(env, frame, proposal)
        return Correction(failure=True, instruction=(proposal + 18) % 37, failure_type="test")


def _fake_episode(actor, speculate: bool, corrector_type=_SlowFlipper):
    from types import SimpleNamespace

    from orchestrator.rollout import Frame, StepOutcome

    class Env:
        horizon = 40

        def __init__(self) -> None:
            self.step_count, self.executed = 0, []

        def _frame(self) -> Frame:
            return Frame(images={}, proprio=np.zeros(9), step=self.step_count)

        def reset(self, seed: int) -> Frame:
            return self._frame()

        def step(self, actions):
            frames = []
            for a in actions:
                self.step_count += 1
                self.executed.append(float(a[0]))
                frames.append(self._frame())
            return StepOutcome(frames, False, False)

    env = Env()
    instructor = SimpleNamespace(next_instruction=lambda env, frame: 7, close=lambda: None)
    corrector = corrector_type(actor)
    episode = run_episode(env, instructor, actor, 3, corrector=corrector, max_steps=16, speculate=speculate)
    return episode, env.executed, corrector


def test_a_speculative_chunk_is_used_when_the_proposal_stands_and_asked_again_when_corrected():
    serial, serial_steps, _ = _fake_episode(_Chunks(), speculate=False)
    actor = _Chunks()
    guessed, guessed_steps, corrector = _fake_episode(actor, speculate=True)
    assert guessed_steps == serial_steps and guessed.instructions == serial.instructions == [7, 7, 25, 7]
    # one chunk per standing proposal, two for the corrected tick (the proposal's, then the decided one's)
    assert [i for i, _ in actor.calls] == [7, 7, 7, 25, 7]
    assert corrector.seen_busy >= 3  # the chunk was asked for while the check ran
    assert "actor_discarded" in guessed.ticks[2].latency and all("actor" in t.latency for t in guessed.ticks)


def test_a_failed_speculative_chunk_aborts_only_when_it_would_have_been_used():
    # the proposal 7 fails at the policy: serial and speculative both end there, on the first tick
    stopped, _, _ = _fake_episode(_Chunks(fail_on=7), speculate=True)
    assert stopped.reason == "aborted: policy failed on 7" and not stopped.ticks
    # a chunk for the corrected instruction 25 fails: the episode ends at the third tick either way
    for speculate in (False, True):
        ended, steps, _ = _fake_episode(_Chunks(fail_on=25), speculate=speculate)
        assert ended.reason == "aborted: policy failed on 25" and len(ended.ticks) == 2 and len(steps) == 8
    # every proposal corrected: the failing chunks for 7 were never the serial order's, so none ends it
    kept, steps, _ = _fake_episode(_Chunks(fail_on=7), speculate=True, corrector_type=_AlwaysCorrects)
    assert kept.reason == "max_steps" and kept.instructions == [25] * 4 and steps == [0.25] * 16


class _PolicyServer:
    """A policy client stand-in: `refuse` / `lose` name instructions answered 422 / timed out."""

    def __init__(self, refuse=(), lose=()) -> None:
        self.refuse, self.lose, self.calls, self.resets = set(refuse), set(lose), [], 0

    def create_session(self):
        return "s"

    def info(self):
        return {"details": {"history": 2}}

    def reset_session(self, session_id):
        self.resets += 1

    def act(self, observations, *, instruction, session_id, seed):
        from types import SimpleNamespace

        from phoenix.client import ServiceClientError, ServiceUnavailable

        self.calls.append((list(observations), instruction))
        if instruction in self.refuse:
            raise ServiceClientError("policy", 422, "bad frame", "observations.1.images")
        if instruction in self.lose:
            raise ServiceUnavailable("policy", 0, "timed out")
        return SimpleNamespace(actions=[[instruction / 100.0] * 7] * 4)


def test_a_refused_act_keeps_its_frames_and_an_unknown_failure_stops_the_session_until_reset():
    from orchestrator.remote import PolicyRefused, RemotePolicyActor
    from orchestrator.rollout import EpisodeAborted

    server = _PolicyServer(refuse={3}, lose={4})
    actor = RemotePolicyActor(server)
    actor.observe_wire(["f0", "f1", "f2"])
    with pytest.raises(PolicyRefused) as refused:
        actor.act(3, seed=0)
    # the newest two were sent; the field names the frame among the three observed
    assert server.calls[-1] == (["f1", "f2"], 3) and refused.value.field == "observations.2.images"
    assert actor.act(5, seed=0)[0, 0] == 0.05 and server.calls[-1] == (["f1", "f2"], 5)  # sent again
    actor.observe_wire(["f3"])
    with pytest.raises(EpisodeAborted, match="timed out"):
        actor.act(4, seed=0)
    with pytest.raises(EpisodeAborted, match="history is unknown"):
        actor.act(5, seed=0)
    assert len(server.calls) == 3  # nothing was sent on an unknown history
    actor.reset()
    actor.observe_wire(["f4"])
    assert actor.act(5, seed=0)[0, 0] == 0.05 and server.calls[-1] == (["f4"], 5) and server.resets == 1


def test_a_corrected_ticks_chunk_over_http_resends_the_frames_a_refused_speculation_did_not_deliver():
    """The speculative chunk for proposal 7 is refused; the corrected instruction 25 is asked
    with the same frames (before, it went with none and read a stale history)."""
    from orchestrator.remote import RemotePolicyActor
    from orchestrator.rollout import EpisodeAborted, Speculation

    server = _PolicyServer(refuse={7})
    speculation = Speculation(RemotePolicyActor(server))
    speculation.actor.observe_wire(["f0", "f1"])
    speculation.start(7, seed=1)
    chunk, latency = speculation.chunk(25, seed=1)
    assert [c for c in server.calls] == [(["f0", "f1"], 7), (["f0", "f1"], 25)] and chunk[0, 0] == 0.25
    assert set(latency) == {"actor", "actor_discarded"}
    # a speculation lost in flight (timed out): the corrected chunk is not asked on an unknown history
    server = _PolicyServer(lose={7})
    speculation = Speculation(RemotePolicyActor(server))
    speculation.actor.observe_wire(["f0"])
    speculation.start(7, seed=1)
    with pytest.raises(EpisodeAborted, match="history is unknown"):
        speculation.chunk(25, seed=1)
    assert len(server.calls) == 1
    speculation.close()


class _AlwaysFailing:
    """A corrector that calls every proposal a failure whose right fix is `right`."""

    def __init__(self, right: int) -> None:
        self.right = right

    def check(self, env, frame, proposal: int) -> Correction:
        return Correction(failure=proposal != self.right, instruction=self.right, oracle=self.right)

    def close(self) -> None:
        pass


def test_a_degraded_corrector_misses_and_misfixes_at_its_rates_and_near_misses_stay_near():
    from orchestrator.local import DegradedCorrector
    from phoenix.failures import disagreement
    from phoenix.vocabulary import instruction_index
    from services.simulator.correction import FailureRule

    right = instruction_index(("forward", "left"), "open")
    proposal = instruction_index(("upward",), "closed")
    uniform = DegradedCorrector(_AlwaysFailing(right), recall=0.5, accuracy=0.5, false_alarms=0.0, seed=3)
    out = [uniform.check(None, None, proposal) for _ in range(2000)]
    flagged = [c for c in out if c.failure]
    assert 0.45 < len(flagged) / len(out) < 0.55  # recall
    assert all(c.instruction == proposal for c in out if not c.failure)  # a miss lets the proposal stand
    wrong = [c.instruction for c in flagged if c.instruction != right]
    assert 0.45 < len(wrong) / len(flagged) < 0.55  # accuracy
    kinds = {disagreement(i, right) for i in wrong}
    assert "gripper" in kinds and "slight_vs_move" in kinds  # uniform: any other instruction

    near_rule = FailureRule.parse("missing_axis,opposite,extra_axis")
    # a pair has no extra axis to add; a single direction has all three near misses
    for wanted, kinds in ((right, {"missing_axis", "opposite"}),
                          (instruction_index(("forward",), "open"), {"missing_axis", "opposite", "extra_axis"})):
        near = DegradedCorrector(_AlwaysFailing(wanted), recall=1.0, accuracy=0.0, false_alarms=0.0, seed=3,
                                 wrong=near_rule)
        fixes = [near.check(None, None, proposal).instruction for _ in range(500)]
        assert wanted not in fixes
        assert {disagreement(i, wanted) for i in fixes} == kinds
    # no near miss of the slight adjustment exists: its wrong fixes fall back to uniform
    slight = DegradedCorrector(_AlwaysFailing(0), recall=1.0, accuracy=0.0, false_alarms=0.0, seed=3, wrong=near_rule)
    assert all(slight.check(None, None, proposal).instruction != 0 for _ in range(50))


def test_a_degraded_corrector_refuses_rates_outside_zero_one_and_the_cli_names_a_bad_wrong_kind(tmp_path):
    from typer.testing import CliRunner

    from orchestrator.local import DegradedCorrector
    from phoenix.cli import app

    with pytest.raises(ValueError, match="accuracy"):
        DegradedCorrector(_AlwaysFailing(1), recall=1.0, accuracy=1.5, false_alarms=0.0)
    result = CliRunner().invoke(app, ["eval", "policy", "--checkpoint", str(tmp_path), "--task", "Stack_D0",
                                      "--instructions", "mpm", "--mpm", str(tmp_path), "--corrector", "scripted",
                                      "--corrector-wrong", "missing_axis,sideways"])
    assert result.exit_code == 2, result.output
    assert "--corrector-wrong" in result.output and "sideways" in result.output
