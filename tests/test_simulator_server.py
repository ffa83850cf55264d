"""The simulator server as a real uvicorn process, driven over HTTP."""

from __future__ import annotations

import base64
import io
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from PIL import Image

from phoenix.vocabulary import VOCABULARY, vocabulary_hash

ZERO = [0.0] * 6 + [-1.0]


def decode(b64: str) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(b64))))


@pytest.fixture(scope="module")
def client(simulator_server):
    with httpx.Client(base_url=simulator_server.url, timeout=120) as c:
        yield c


@pytest.fixture(scope="module")
def session(client):
    r = client.post("/v1/sessions", json={"task": "Lift", "seed": 7})
    assert r.status_code == 200, r.text
    body = r.json()
    yield body
    client.delete(f"/v1/sessions/{body['session_id']}")


def test_health_info_openapi_and_tasks(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    info = client.get("/v1/info").json()
    assert info["service"] == "simulator" and info["vocabulary_hash"] == vocabulary_hash()
    assert "/v1/sessions/{session_id}/step" in client.get("/openapi.json").json()["paths"]
    tasks = {t["name"]: t for t in client.get("/v1/tasks").json()}
    assert set(tasks) >= {"Lift", "Stack_D0", "Stack_D1", "StackThree_D0", "StackThree_D1", "PickPlaceCan", "NutAssemblySquare"}
    assert tasks["Lift"]["horizon"] == 400 and tasks["StackThree_D1"]["horizon"] == 500
    assert tasks["NutAssemblySquare"]["horizon"] == 500
    assert tasks["Stack_D0"]["description"] == "stack the red cube on the green cube"


def test_session_gives_an_observation(session):
    obs = session["observations"][-1]
    image = decode(obs["images"]["agentview"])
    assert image.shape == (84, 84, 3) and image.dtype == np.uint8
    assert len(obs["proprio"]["eef_pos"]) == 3 and len(obs["proprio"]["eef_quat"]) == 4
    assert len(obs["proprio"]["gripper_qpos"]) == 2
    assert obs["step"] == 0 and session["horizon"] == 400 and session["description"] == "lift the red cube"


def test_step_one_action_and_a_chunk(client, session):
    sid = session["session_id"]
    client.post(f"/v1/sessions/{sid}/reset", json={"seed": 7})
    r = client.post(f"/v1/sessions/{sid}/step", json={"actions": [[0, 0, 1, 0, 0, 0, -1]]})
    assert r.status_code == 200, r.text
    assert r.json()["observations"][-1]["step"] == 1 and r.json()["steps_executed"] == 1
    before = r.json()["observations"][-1]["proprio"]["eef_pos"]
    r = client.post(f"/v1/sessions/{sid}/step", json={"actions": [[0, 0, 1, 0, 0, 0, -1]] * 4})
    body = r.json()
    assert body["observations"][-1]["step"] == 5 and body["steps_executed"] == 4 and body["server_ms"] > 0
    assert body["observations"][-1]["proprio"]["eef_pos"][2] > before[2] + 0.03  # it went up
    assert client.get(f"/v1/sessions/{sid}/observation").json()["step"] == 5
    # A 20 Hz policy's history needs every step's frame: 'all', or the last N, oldest first.
    every = client.post(f"/v1/sessions/{sid}/step", json={"actions": [ZERO] * 4, "return_observations": "all"}).json()
    assert [o["step"] for o in every["observations"]] == [6, 7, 8, 9]
    assert all(set(o["images"]) == {"agentview"} for o in every["observations"])
    last2 = client.post(f"/v1/sessions/{sid}/step", json={"actions": [ZERO] * 4, "return_observations": 2}).json()
    assert [o["step"] for o in last2["observations"]] == [12, 13]
    # render=false skips the cameras: no images come back (none were made), the state moves on.
    up = [[0, 0, 1, 0, 0, 0, -1]] * 2
    blind = client.post(f"/v1/sessions/{sid}/step", json={"actions": up, "return_observations": "all", "render": False}).json()
    assert [o["step"] for o in blind["observations"]] == [14, 15]
    assert all(o["images"] == {} for o in blind["observations"])
    assert blind["observations"][-1]["proprio"]["eef_pos"] != last2["observations"][-1]["proprio"]["eef_pos"]
    seen = client.post(f"/v1/sessions/{sid}/step", json={"actions": [ZERO]}).json()["observations"][-1]
    assert seen["images"] != last2["observations"][-1]["images"]  # rendered again, after the arm moved
    # return_images N: only the newest N observations carry images (a policy's history H).
    some = client.post(f"/v1/sessions/{sid}/step",
                       json={"actions": [ZERO] * 4, "return_observations": "all", "return_images": 2}).json()
    assert [bool(o["images"]) for o in some["observations"]] == [False, False, True, True]
    assert set(some["observations"][-1]["images"]) == {"agentview"}
    for field, value in (("return_observations", 0), ("return_images", -1), ("return_images", "some")):
        bad = client.post(f"/v1/sessions/{sid}/step", json={"actions": [ZERO], field: value})
        assert bad.status_code == 422 and field in bad.json()["detail"]


def test_reset_with_a_seed_is_repeatable(client, session):
    sid = session["session_id"]
    a = client.post(f"/v1/sessions/{sid}/reset", json={"seed": 3}).json()["observations"][-1]
    client.post(f"/v1/sessions/{sid}/step", json={"actions": [ZERO] * 2})
    b = client.post(f"/v1/sessions/{sid}/reset", json={"seed": 3}).json()["observations"][-1]
    c = client.post(f"/v1/sessions/{sid}/reset", json={"seed": 4}).json()["observations"][-1]
    assert a["step"] == b["step"] == 0
    np.testing.assert_array_equal(decode(a["images"]["agentview"]), decode(b["images"]["agentview"]))
    assert not np.array_equal(decode(a["images"]["agentview"]), decode(c["images"]["agentview"]))


@pytest.mark.parametrize(
    "body, field",
    [
        ({"actions": [[0.0] * 6]}, "body.actions.0"),
        ({"actions": [[0.0] * 8]}, "body.actions.0"),
        ({"actions": [[0, 0, 1.5, 0, 0, 0, 0]]}, "body.actions.0.2"),
        ({"actions": []}, "body.actions"),
        ({"actions": [ZERO] * 65}, "body.actions"),
        ({"actions": [["a"] * 7]}, "body.actions.0.0"),
        ({"actions": [ZERO], "extra": 1}, "body.extra"),
        ({}, "body.actions"),
    ],
)
def test_bad_actions_get_422_naming_the_field(client, session, body, field):
    r = client.post(f"/v1/sessions/{session['session_id']}/step", json=body)
    assert r.status_code == 422
    assert field in r.json()["detail"]


@pytest.mark.parametrize("token", [b"NaN", b"Infinity", b"-Infinity"])
def test_non_finite_actions_are_refused(client, session, token):
    body = b'{"actions": [[' + token + b', 0, 0, 0, 0, 0, 0]]}'
    r = client.post(f"/v1/sessions/{session['session_id']}/step", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert "body.actions.0.0" in r.json()["detail"] and "finite" in r.json()["detail"]


def test_malformed_and_oversized_bodies(client, session):
    url = f"/v1/sessions/{session['session_id']}/step"
    r = client.post(url, content=b'{"actions": [[0,', headers={"content-type": "application/json"})
    assert r.status_code == 422 and "JSON" in r.json()["detail"]
    r = client.post(url, content=b'{"actions": []}' + b" " * (2 << 20), headers={"content-type": "application/json"})
    assert r.status_code == 413


@pytest.mark.parametrize(
    "body, status, words",
    [
        ({"task": "Nope"}, 400, "task: unknown task 'Nope'"),
        ({"task": "Lift", "variant": "color"}, 400, "variant: task 'Lift' has no variant 'color'"),
        ({"task": "Lift", "cameras": ["sky"]}, 400, "unknown camera"),
        ({"task": "Lift", "image_size": 4}, 422, "body.image_size"),
        ({"task": "Lift", "seed": -1}, 422, "body.seed"),
        ({"task": ""}, 422, "body.task"),
        ({"seed": 1}, 422, "body.task"),
    ],
)
def test_bad_session_requests(client, body, status, words):
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == status, r.text
    assert words in r.json()["detail"]


def test_unknown_and_closed_sessions_are_404(client):
    for method, path in [("post", "/step"), ("post", "/reset"), ("get", "/observation"), ("delete", "")]:
        kwargs = {"json": {"actions": [ZERO]}} if path == "/step" else {}
        r = getattr(client, method)(f"/v1/sessions/nosuchsession{path}", **kwargs)
        assert r.status_code == 404 and "nosuchsession" in r.json()["detail"]
    sid = client.post("/v1/sessions", json={"task": "Lift", "cameras": []}).json()["session_id"]
    assert client.delete(f"/v1/sessions/{sid}").status_code == 200
    r = client.post(f"/v1/sessions/{sid}/step", json={"actions": [ZERO]})
    assert r.status_code == 404 and "deleted" in r.json()["detail"]


def test_session_limit_is_a_clear_429(client, session):
    # the server allows 3; `session` holds one
    extra = [client.post("/v1/sessions", json={"task": "Lift", "cameras": []}).json()["session_id"] for _ in range(2)]
    try:
        r = client.post("/v1/sessions", json={"task": "Lift", "cameras": []})
        assert r.status_code == 429 and "all 3 simulator sessions are in use" in r.json()["detail"]
    finally:
        for sid in extra:
            client.delete(f"/v1/sessions/{sid}")
    assert client.post(f"/v1/sessions/{session['session_id']}/step", json={"actions": [ZERO]}).status_code == 200


def test_stepping_past_the_horizon_is_409_until_reset(client):
    sid = client.post("/v1/sessions", json={"task": "Lift", "cameras": [], "seed": 0}).json()["session_id"]
    try:
        steps, done = 0, False
        while not done:
            body = client.post(f"/v1/sessions/{sid}/step", json={"actions": [ZERO] * 64}).json()
            steps += body["steps_executed"]
            done = body["done"]
        assert steps == 400 and body["observations"][-1]["images"] == {} and not body["success"]
        r = client.post(f"/v1/sessions/{sid}/step", json={"actions": [ZERO]})
        assert r.status_code == 409 and "horizon" in r.json()["detail"]
        client.post(f"/v1/sessions/{sid}/reset", json={})
        assert client.post(f"/v1/sessions/{sid}/step", json={"actions": [ZERO]}).status_code == 200
    finally:
        client.delete(f"/v1/sessions/{sid}")


def test_two_sessions_step_concurrently_and_independently(client):
    ids = [client.post("/v1/sessions", json={"task": "Stack_D0", "seed": s}).json()["session_id"] for s in (1, 2)]
    try:
        def run(sid: str, direction: float) -> dict:
            body = {}
            for _ in range(3):
                body = client.post(f"/v1/sessions/{sid}/step", json={"actions": [[0, direction, 0, 0, 0, 0, -1]] * 2}).json()
            return body

        with ThreadPoolExecutor(2) as pool:
            left, right = pool.map(run, ids, (-1.0, 1.0))
        assert left["observations"][-1]["step"] == right["observations"][-1]["step"] == 6
        assert left["observations"][-1]["proprio"]["eef_pos"][1] < -0.03 < 0.03 < right["observations"][-1]["proprio"]["eef_pos"][1]
        assert decode(left["observations"][-1]["images"]["agentview"]).shape == (84, 84, 3)
    finally:
        for sid in ids:
            client.delete(f"/v1/sessions/{sid}")


def test_privileged_state_is_off_by_default(client, session):
    r = client.get(f"/v1/sessions/{session['session_id']}/privileged")
    assert r.status_code == 403 and "--privileged" in r.json()["detail"]


def test_privileged_state_and_idle_expiry(privileged_server):
    with httpx.Client(base_url=privileged_server.url, timeout=120) as c:
        sid = c.post("/v1/sessions", json={"task": "Stack_D0", "seed": 5, "cameras": []}).json()["session_id"]
        state = c.get(f"/v1/sessions/{sid}/privileged").json()
        assert set(state["objects"]) == {"cubeA", "cubeB"}
        assert len(state["objects"]["cubeA"]["pos"]) == 3 and not state["objects"]["cubeA"]["grasped"]
        assert len(state["sim_state"]) > 10 and state["task"] == "Stack_D0"
        assert state["phase"] != "unknown" and "red cube" in state["subgoal"]
        time.sleep(6)  # idle timeout is 3 s on this server
        assert c.post(f"/v1/sessions/{sid}/step", json={"actions": [ZERO]}).status_code == 404


def test_the_client_drives_a_session_and_raises_readable_errors(simulator_server):
    from phoenix.client import ServiceClientError
    from services.simulator.client import SimulatorClient, decode_observation

    with SimulatorClient(simulator_server.url) as sim:
        created = sim.create_session("Lift", seed=2)
        sid = created.session_id
        try:
            obs = decode_observation(created.observation)
            assert created.horizon == 400 and obs.images["agentview"].shape == (84, 84, 3) and obs.proprio.shape == (9,)
            outcome = sim.step(sid, np.tile([0, 0, 0.5, 0, 0, 0, -1], (4, 1)), return_observations="all")
            assert outcome.steps_executed == 4 and outcome.observation.step == 4 and len(outcome.observations) == 4
            assert outcome.observation.proprio.eef_pos[2] > created.observation.proprio.eef_pos[2]
            with pytest.raises(ServiceClientError) as err:
                sim.step(sid, np.zeros(6))
            assert err.value.status == 422 and "body.actions.0" in err.value.detail
        finally:
            sim.close_session(sid)
        with pytest.raises(ServiceClientError, match="404"):
            sim.reset(sid)


def test_the_oracle_route_judges_a_proposal_at_the_sessions_state(client, privileged_server):
    sid = client.post("/v1/sessions", json={"task": "Stack_D0", "cameras": [], "seed": 1}).json()["session_id"]
    try:
        r = client.get(f"/v1/sessions/{sid}/oracle")
        assert r.status_code == 403 and "--privileged" in r.json()["detail"]
    finally:
        client.delete(f"/v1/sessions/{sid}")
    with httpx.Client(base_url=privileged_server.url, timeout=60) as c:
        sid = c.post("/v1/sessions", json={"task": "Stack_D0", "seed": 5, "cameras": []}).json()["session_id"]
        plain = c.get(f"/v1/sessions/{sid}/oracle").json()
        assert plain["phase"] == "approach" and "red cube" in plain["goal"] and plain["proposal"] is None
        assert plain["oracle_instruction"] == VOCABULARY[plain["oracle_index"]] and plain["step"] == 0
        agree = c.get(f"/v1/sessions/{sid}/oracle", params={"proposal": plain["oracle_index"]}).json()
        assert agree["failure"] is False and agree["decided"] == plain["oracle_index"]
        wrong = (plain["oracle_index"] + 18) % 37  # the same motion with the other gripper state
        judged = c.get(f"/v1/sessions/{sid}/oracle", params={"proposal": wrong}).json()
        assert judged["failure"] and judged["disagreement"] == "gripper" and judged["decided"] == plain["oracle_index"]
        assert "red cube" in judged["reflection"] and judged["failure_type"]
        lenient = c.get(f"/v1/sessions/{sid}/oracle", params={"proposal": wrong, "kinds": "opposite"}).json()
        assert lenient["failure"] is False and lenient["decided"] == wrong and lenient["rule"] == ["opposite"]
        bad = c.get(f"/v1/sessions/{sid}/oracle", params={"kinds": "sideways"})
        assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "kinds"
        bad = c.get(f"/v1/sessions/{sid}/oracle", params={"proposal": 37})
        assert bad.status_code == 422 and "proposal" in bad.json()["detail"]
        c.delete(f"/v1/sessions/{sid}")


def test_a_session_closes_its_environment_even_when_a_corrector_shadow_will_not_close():
    from services.simulator.sessions import Session

    class BrokenShadow:
        def close(self) -> None:
            raise RuntimeError('No "geom" with name cubeA_g0_vis')

    session = Session(task="Lift", cameras=())
    closed = []
    env_close = session.env.close
    session.env.close = lambda: (closed.append("env"), env_close())
    session.correctors[0.3] = BrokenShadow()
    with pytest.raises(RuntimeError, match="cubeA_g0_vis"):
        session.close()
    assert closed == ["env"] and session.executor._shutdown
    session.close()  # a second close is a no-op
