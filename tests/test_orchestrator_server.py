"""The orchestrator server (`phoenix serve orchestrator`) over the four real servers: episodes in
the background with their event streams, stop, frames and the correction log; control sessions
for a robot (clipping, deadlines, stop -> hold) and the example robot client; errors."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from conftest import RunningServer
from fastapi.testclient import TestClient
from support.scripts import load_script
from support.waiting import wait_until

from orchestrator.client import OrchestratorClient
from orchestrator.control import limit_chunk
from orchestrator.correction_log import open_log
from phoenix.client import ServiceClientError, ServiceUnavailable
from phoenix.imaging import encode_png
from phoenix.launcher import free_port
from phoenix.schemas.orchestrator import Workspace
from services.simulator.client import SimulatorClient

SHORT = 12  # control steps: three ticks


@pytest.fixture(scope="module")
def orchestrator(servers, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("orchestrator")
    # A 2 s chunk budget: on a loaded machine four simulator steps can take longer than the default
    # 0.5 s, which would make the example robot client's on-time chunk late.
    args = ["serve", "orchestrator", "--run-dir", str(run_dir), "--max-episodes", "2", "--chunk-budget", "2"]
    for name, url in servers.items():
        args += [f"--{name}", url]
    server = RunningServer(args)
    with OrchestratorClient(server.url) as client:
        yield client, run_dir
    server.stop()


def test_an_episode_streams_its_ticks_then_end_and_a_reconnect_gets_only_later_ones(orchestrator):
    orch, run_dir = orchestrator
    started = orch.start_episode("Lift", "phoenix", seed=100_000, max_steps=SHORT)
    assert started.state == "running" and started.method == "phoenix"
    events = list(orch.events(started.episode_id, timeout_s=120))
    kinds = [kind for kind, _ in events]
    assert kinds == ["tick", "tick", "tick", "end"], kinds
    ticks = [e for kind, e in events if kind == "tick"]
    assert [t.tick for t in ticks] == [0, 1, 2] and [t.step for t in ticks] == [0, 4, 8]
    assert all("corrector" in t.latency_ms and t.proposal.text and t.decided.text for t in ticks)
    end = events[-1][1]
    assert (end.state, end.steps, end.reason) == ("done", SHORT, "max_steps")

    again = list(orch.events(started.episode_id, last_event_id=0, timeout_s=30))
    assert [(k, getattr(e, "tick", None)) for k, e in again] == [("tick", 1), ("tick", 2), ("end", None)]

    detail = orch.episode(started.episode_id)
    assert (detail.state, detail.success, detail.steps, detail.tick_count) == ("done", False, SHORT, 3)
    assert started.episode_id in [e.episode_id for e in orch.episodes()]
    png = orch.frame(started.episode_id, 1)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and ticks[1].frame_url.endswith("/frames/1.png")

    log = open_log(run_dir)
    try:
        row = next(e for e in log.episodes() if e["id"] == started.episode_id)
        assert (row["method"], row["steps"], row["reason"]) == ("phoenix", SHORT, "max_steps")
        logged = log.ticks(started.episode_id)
        assert [t["decided"] for t in logged] == [t.decided.index for t in ticks]
        assert all((run_dir / t["frame"]).is_file() for t in logged)
    finally:
        log.close()


def test_a_realtime_episode_rendering_only_the_needed_frames_runs_through_the_servers(orchestrator):
    orch, run_dir = orchestrator
    started = orch.start_episode("Lift", "motion", seed=100_001, max_steps=SHORT, clock="realtime", rate_hz=10,
                                 render="needed")
    events = list(orch.events(started.episode_id, timeout_s=120))
    assert [kind for kind, _ in events][-1] == "end" and events[-1][1].steps == SHORT, events[-1]
    ticks = [e for kind, e in events if kind == "tick"]
    assert ticks and ticks[0].step == 0 and all(t.step < SHORT for t in ticks)
    assert all(t.tick == i for i, t in enumerate(ticks))


def test_a_stalled_event_reader_does_not_hold_the_episode_back(orchestrator):
    """A watcher that opens the stream and never reads (a frozen browser tab) is no part of the
    loop: the episode runs to its end while that connection sits unread."""
    import httpx

    orch, _ = orchestrator
    started = orch.start_episode("Lift", "oracle", seed=100_002, max_steps=40)
    with httpx.Client(base_url=orch.base_url, timeout=120) as stalled, \
            stalled.stream("GET", f"/v1/episodes/{started.episode_id}/events") as response:
        assert response.status_code == 200  # headers read; the body never is
        done = wait_until(lambda: (d := orch.episode(started.episode_id)).state != "running" and d, timeout_s=120)
        assert (done.state, done.steps, done.tick_count) == ("done", 40, 10)


def test_stop_ends_a_running_episode_after_the_current_tick_with_everything_written(orchestrator):
    orch, run_dir = orchestrator
    started = orch.start_episode("Lift", "oracle", seed=100_001, max_steps=400)
    seen = []
    for kind, event in orch.events(started.episode_id, timeout_s=120):
        seen.append((kind, event))
        if kind == "tick" and event.tick == 0:
            assert orch.stop_episode(started.episode_id) in ("stopping", "stopped")
    end = seen[-1][1]
    assert seen[-1][0] == "end" and (end.state, end.reason) == ("stopped", "stopped")
    ticks = [e for k, e in seen if k == "tick"]
    assert 1 <= len(ticks) < 5 and end.steps < 400  # one tick in flight at most when the stop came
    log = open_log(run_dir)
    try:
        row = next(e for e in log.episodes() if e["id"] == started.episode_id)
        assert row["reason"] == "stopped" and row["steps"] == end.steps
        assert len(log.ticks(started.episode_id)) == len(ticks)
    finally:
        log.close()


def test_a_server_that_fails_ends_the_episode_with_its_reason(servers, tmp_path):
    from orchestrator.episodes import Servers
    from orchestrator.server import OrchestratorServerConfig, create_app

    dead = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    config = OrchestratorServerConfig(servers=Servers(simulator=servers["simulator"], policy=dead, mpm=servers["mpm"],
                                                      mcm=servers["mcm"]), run_dir=tmp_path)
    with TestClient(create_app(config)) as client:
        answer = client.post("/v1/episodes", json={"task": "Lift", "method": "motion", "seed": 1, "max_steps": 8})
        assert answer.status_code == 201, answer.text
        episode_id = answer.json()["episode_id"]
        state = wait_until(lambda: (s := client.get(f"/v1/episodes/{episode_id}").json())["state"] != "running" and s)
        assert state["state"] == "failed" and "policy" in state["reason"] and "cannot reach" in state["reason"]
        body = client.get(f"/v1/episodes/{episode_id}/events").text
        assert body.rstrip().splitlines()[-1].startswith("data: ") and "event: end" in body
    log = open_log(tmp_path)
    try:
        assert log.episodes()[0]["reason"] == state["reason"]
    finally:
        log.close()


def test_bad_input_names_the_field_and_unknown_ids_answer_404(orchestrator):
    orch, _ = orchestrator
    http = orch.http

    def refused(method: str, path: str, status: int, field: str, **kwargs) -> None:
        answer = http.request(method, path, **kwargs)
        assert answer.status_code == status, (path, answer.text)
        assert any(field in e["field"] for e in answer.json()["errors"]), (field, answer.json())

    refused("POST", "/v1/episodes", 422, "body.method", json={"task": "Lift", "method": "magic", "seed": 1})
    refused("POST", "/v1/episodes", 422, "body.seed", json={"task": "Lift", "method": "motion", "seed": -1})
    refused("POST", "/v1/episodes", 422, "task", json={"task": "Juggle", "method": "motion", "seed": 1})
    refused("POST", "/v1/episodes", 422, "variant", json={"task": "Lift", "variant": "D9", "method": "motion", "seed": 1})
    refused("POST", "/v1/control/sessions", 422, "body.workspace",
            json={"task": "lift the red cube", "workspace": {"min": [0, 0, 1], "max": [1, 1, 0.5]}})
    refused("POST", "/v1/control/sessions", 422, "body.max_delta", json={"task": "lift the red cube", "max_delta": 2})
    refused("GET", "/v1/episodes/987654", 404, "episode_id")
    refused("GET", "/v1/episodes/987654/events", 404, "episode_id")
    refused("POST", "/v1/episodes/987654/stop", 404, "episode_id")
    refused("GET", "/v1/episodes/987654/frames/0.png", 404, "tick")
    refused("POST", "/v1/control/sessions/nope/step", 404, "session_id", json={"observations": [
        {"images": {}, "proprio": {"eef_pos": [0, 0, 1], "eef_quat": [0, 0, 0, 1], "gripper_qpos": [0, 0]}}]})
    refused("POST", "/v1/control/sessions/nope/stop", 404, "session_id")
    first = orch.episodes()[0].episode_id
    refused("GET", f"/v1/episodes/{first}/events", 422, "last-event-id", headers={"Last-Event-ID": "soon"})


def test_a_control_session_clips_every_chunk_gives_a_deadline_and_holds_once_stopped(orchestrator, servers):
    orch, run_dir = orchestrator
    size = orch.info()["details"]["policy_expects"]["image_size"]
    with SimulatorClient(servers["simulator"]) as sim:
        robot = sim.create_session("Lift", seed=3, image_size=size)
        try:
            eef = np.asarray(robot.observation.proprio.eef_pos)
            box = {"min": (eef - 0.004).tolist(), "max": (eef + 0.004).tolist()}  # under one step at full speed
            session = orch.create_control_session(robot.description, "phoenix", workspace=box, max_delta=0.5)
            bad = robot.observation.model_copy(update={"images": {"wrist": robot.observation.images["agentview"]}})
            with pytest.raises(ServiceClientError) as refused:
                orch.control_step(session.session_id, [bad])
            assert refused.value.status == 422 and refused.value.field == "observations.0.images"

            before = time.time()
            answer = orch.control_step(session.session_id, robot.observations)
            assert not answer.hold and len(answer.actions) == 4 and answer.clipped
            actions = np.asarray(answer.actions)
            assert np.all(np.abs(actions[:, :6]) <= 0.5 + 1e-9)
            path = eef + np.cumsum(actions[:, :3] * 0.05, axis=0)  # the session's default metres per unit
            assert np.all(path >= np.asarray(box["min"]) - 1e-9) and np.all(path <= np.asarray(box["max"]) + 1e-9)
            assert before < answer.deadline <= time.time() + answer.budget_s
            # policy_discarded: the chunk asked for the proposal while the MCM checked it, when it was corrected
            assert {"mpm", "mcm", "policy"} <= set(answer.latency_ms) <= {"mpm", "mcm", "policy", "policy_discarded"}
            assert ("policy_discarded" in answer.latency_ms) == (answer.instruction != answer.proposal)
            assert answer.instruction is not None

            moved = sim.step(robot.session_id, answer.actions, return_observations="all")
            second = orch.control_step(session.session_id, moved.observations)
            assert second.tick == 1 and not second.hold
            orch.stop_control_session(session.session_id)
            held = orch.control_step(session.session_id, moved.observations[-1:])
            assert held.hold and held.actions == [] and held.reason == "stopped"
        finally:
            sim.close_session(robot.session_id)
    log = open_log(run_dir)
    try:
        row = next(e for e in log.episodes() if e["id"] == session.episode_id)
        assert (row["method"], row["reason"]) == ("control", "stopped")
        assert [t["tick"] for t in log.ticks(session.episode_id)] == [0, 1]
        chunk = log.db.execute("SELECT clipped, sent FROM control_chunks WHERE episode_id=? AND tick=0",
                               (session.episode_id,)).fetchone()
        assert chunk[0] == 1 and np.allclose(np.asarray(json.loads(chunk[1])), actions)
    finally:
        log.close()
    assert orch.frame(session.episode_id, 0)[:4] == b"\x89PNG"


def test_the_example_robot_client_holds_when_late_and_ends_when_stopped(orchestrator, servers):
    orch, _ = orchestrator
    example = load_script("examples/robot_client.py")
    chunks = []

    def on_chunk(answer, session_id: str) -> None:
        chunks.append(answer)
        if len(chunks) == 1:  # the robot was busy: this chunk's deadline passes before it runs
            time.sleep(max(0.0, answer.deadline - time.time()) + 0.05)
        elif len(chunks) == 2:  # someone presses stop
            orch.stop_control_session(session_id)

    summary = example.drive(orch.base_url, servers["simulator"], "Lift", steps=40, on_chunk=on_chunk)
    assert summary["late_actions"] == 4 and summary["actions_run"] == 4  # the first chunk held, the second ran
    assert summary["chunks"] == 2 and summary["stopped"] and len(chunks) == 3 and chunks[-1].hold


def test_limit_chunk_keeps_the_predicted_path_in_the_box_and_each_step_under_the_limit():
    box = Workspace(min=[0.0, -0.1, 0.8], max=[0.1, 0.1, 1.0])
    actions = np.array([[1.0, 0, 0, 0.9, 0, 0, 1.0]] * 4)
    out, clipped = limit_chunk(actions, [0.05, 0.0, 0.9], box, max_delta=0.6, position_scale_m=0.05)
    assert clipped and np.allclose(out[:, 3], 0.6) and np.allclose(out[:, 6], 1.0)  # the gripper is not limited
    assert np.allclose(out[:, 0], [0.6, 0.4, 0.0, 0.0])  # 0.03 m, then the last 0.02 m to the wall, then nothing
    same, clipped = limit_chunk(actions * 0.1, [0.05, 0.0, 0.9], box, max_delta=None, position_scale_m=0.05)
    assert not clipped and np.allclose(same, actions * 0.1)
    back, _ = limit_chunk(np.zeros((1, 7)), [0.2, 0.0, 0.9], box, max_delta=0.5, position_scale_m=0.05)
    assert np.allclose(back[0, :3], [-0.5, 0, 0])  # outside the box: back in, no faster than the limit


def test_orchestrator_config_reads_the_environment(monkeypatch, tmp_path):
    from orchestrator.server import OrchestratorServerConfig

    monkeypatch.setenv("PHOENIX_ORCHESTRATOR_RUN_DIR", str(tmp_path))
    monkeypatch.setenv("PHOENIX_ORCHESTRATOR_MAX_EPISODES", "5")
    monkeypatch.setenv("PHOENIX_ORCHESTRATOR_CHUNK_BUDGET_S", "0.25")
    monkeypatch.setenv("PHOENIX_MPM_URL", "http://mpm:9")
    config = OrchestratorServerConfig.from_env(max_episodes=3)
    assert (config.run_dir, config.max_episodes, config.chunk_budget_s) == (tmp_path, 3, 0.25)
    assert config.servers.mpm == "http://mpm:9" and config.host == "127.0.0.1" and config.port == 8000


def test_the_served_app_refuses_without_its_token(servers, tmp_path):
    from orchestrator.episodes import Servers
    from orchestrator.server import OrchestratorServerConfig, create_app

    config = OrchestratorServerConfig(servers=Servers(**servers), run_dir=tmp_path, auth_token="s3cret")
    with TestClient(create_app(config)) as client:
        assert client.get("/healthz").status_code == 200
        assert client.get("/v1/episodes").status_code == 401
        assert client.get("/v1/episodes", headers={"Authorization": "Bearer s3cret"}).json() == {"episodes": []}


def test_phoenix_up_starts_the_orchestrator_last_pointed_at_the_others(tmp_path):
    from phoenix.cli import up_plan

    policy, mpm = tmp_path / "policy", tmp_path / "mpm"
    policy.mkdir()
    mpm.mkdir()
    plan = up_plan(None, "0.0.0.0", True, {"policy": policy, "mpm": mpm, "mcm": None}, tmp_path / "runs")
    assert [name for name, _ in plan] == ["simulator", "policy", "mpm", "orchestrator"]
    args = dict(zip(plan[-1][1][::2], plan[-1][1][1::2]))
    assert args["--policy"] == "http://127.0.0.1:8003" and args["--simulator"] == "http://127.0.0.1:8004"
    assert args["--run-dir"] == str(tmp_path / "runs")
    assert [n for n, _ in up_plan(None, "127.0.0.1", True, {"policy": policy, "mpm": None, "mcm": None}, tmp_path)] == [
        "simulator", "policy"]  # no MPM: nothing for an orchestrator to run


def test_a_wrist_mcm_makes_a_control_session_ask_for_the_wrist_frames_too(tmp_path):
    """The MCM looks through the camera it learned from: a phoenix session names it in
    `cameras`, and a step whose newest frame lacks it is a 422 naming the images."""
    from orchestrator.control import ControlSession
    from orchestrator.correction_log import CorrectionLog
    from phoenix.schemas.observation import Observation
    from phoenix.schemas.orchestrator import ControlSessionRequest
    from phoenix.serving import ServiceError

    class NoPolicy:
        def create_session(self):
            return "policy-session"

    log = CorrectionLog(tmp_path)
    spec = ControlSessionRequest(task="stack the red cube on the green cube", method="phoenix")
    session = ControlSession(spec, NoPolicy(), object(), object(), log, threading.Lock(), log.start_run({}, {}),
                             chunk_budget_s=0.5, mcm_camera="robot0_eye_in_hand")
    assert session.describe("s").cameras == ["agentview", "robot0_eye_in_hand"]
    png = encode_png(np.zeros((84, 84, 3), np.uint8))
    proprio = {"eef_pos": [0, 0, 1], "eef_quat": [0, 0, 0, 1], "gripper_qpos": [0, 0]}
    with pytest.raises(ServiceError) as missing:
        session.step([Observation(images={"agentview": png}, proprio=proprio)])
    assert missing.value.status == 422 and missing.value.field == "observations.0.images"
    assert "'robot0_eye_in_hand' image (the camera the MCM learned from)" in missing.value.message
    motion = ControlSession(spec.model_copy(update={"method": "motion"}), NoPolicy(), object(), object(), log,
                            threading.Lock(), 1, chunk_budget_s=0.5, mcm_camera="robot0_eye_in_hand")
    assert motion.describe("s").cameras == ["agentview"]
    # A wrist MPM: the MPM's camera first, then the policy's, which its server reads from the same frames.
    wrist = ControlSession(spec.model_copy(update={"method": "motion"}), NoPolicy(), object(), object(), log,
                           threading.Lock(), 1, chunk_budget_s=0.5, mpm_camera="robot0_eye_in_hand", policy_camera="agentview")
    assert wrist.describe("s").cameras == ["robot0_eye_in_hand", "agentview"]
    with pytest.raises(ServiceError) as missing:
        wrist.step([Observation(images={"robot0_eye_in_hand": png}, proprio=proprio)])
    assert "'agentview' image (the policy's camera)" in missing.value.message
    told = ControlSession(spec.model_copy(update={"method": "motion", "camera": "agentview"}), NoPolicy(), object(),
                          object(), log, threading.Lock(), 1, chunk_budget_s=0.5, mpm_camera="robot0_eye_in_hand")
    assert told.describe("s").cameras == ["agentview"]  # the request's camera overrides the served MPM's


def test_a_control_step_asks_for_the_proposals_chunk_while_the_mcm_checks_and_again_when_corrected(tmp_path):
    """Speculation in a control session: one policy call with the robot's frames when the
    proposal stands; when corrected, a second call with no frames (they are in the session's
    history already); a speculative call refused for its frames is sent again with them."""
    from types import SimpleNamespace

    from orchestrator.control import ControlSession
    from orchestrator.correction_log import CorrectionLog
    from orchestrator.rollout import Correction
    from phoenix.schemas.observation import Observation
    from phoenix.schemas.orchestrator import ControlSessionRequest

    class Policy:
        def __init__(self) -> None:
            self.calls, self.refuse, self.lose, self.resets = [], False, False, 0

        def reset_session(self, session_id):
            self.resets += 1

        def create_session(self):
            return "policy-session"

        def info(self):
            return {"details": {"history": 2}}

        def delete_session(self, session_id):
            pass

        def act(self, observations, *, instruction, session_id, seed):
            time.sleep(0.02)
            self.calls.append((len(observations), instruction))
            if self.refuse and observations and instruction == 5:
                raise ServiceClientError("policy", 422, "bad frame", "observations.0.images")
            if self.lose:
                raise ServiceUnavailable("policy", 0, "timed out")
            return SimpleNamespace(actions=[[instruction / 100.0] * 7] * 4)

    class Checker:
        def __init__(self) -> None:
            self.camera, self.flag, self.policy_busy = "agentview", False, []

        def check(self, env, frame, proposal):
            time.sleep(0.05)
            self.policy_busy.append(len(policy.calls))
            return Correction(failure=self.flag, instruction=9 if self.flag else proposal, failure_type="test")

    policy, checker, log = Policy(), Checker(), CorrectionLog(tmp_path)
    spec = ControlSessionRequest(task="lift the red cube", method="phoenix")
    session = ControlSession(spec, policy, object(), object(), log, threading.Lock(), log.start_run({}, {}),
                             chunk_budget_s=0.5)
    session.instructor = SimpleNamespace(next_instruction=lambda env, frame: 5)
    session.corrector = checker
    png = encode_png(np.zeros((84, 84, 3), np.uint8))
    obs = [Observation(images={"agentview": png}, proprio={"eef_pos": [0, 0, 1], "eef_quat": [0, 0, 0, 1],
                                                         "gripper_qpos": [0, 0]})]
    stood = session.step(obs)
    assert policy.calls == [(1, 5)] and stood.instruction.index == 5 and "policy_discarded" not in stood.latency_ms
    assert checker.policy_busy == [1]  # the chunk was ready while the check still ran
    checker.flag = True
    corrected = session.step(obs)
    assert policy.calls[1:] == [(1, 5), (0, 9)] and corrected.actions[0][0] == 0.09
    assert set(corrected.latency_ms) == {"mpm", "mcm", "policy", "policy_discarded"}
    policy.refuse = True
    again = session.step(obs)
    assert policy.calls[3:] == [(1, 5), (1, 9)] and again.actions[0][0] == 0.09
    checker.flag = False
    with pytest.raises(Exception) as refused:  # the proposal stood: its refusal is the robot's 422
        session.step(obs)
    assert getattr(refused.value, "status", None) == 422
    # a timed-out call leaves the session's history unknown: hold, then start it again empty
    policy.refuse, policy.lose = False, True
    held = session.step(obs)
    assert held.hold and "timed out" in held.reason and policy.resets == 0
    policy.lose = False
    resumed = session.step(obs)
    assert not resumed.hold and policy.resets == 1 and policy.calls[-1] == (1, 5)
    session.stop()
    log.close()
