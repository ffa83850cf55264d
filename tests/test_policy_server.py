"""The policy server as a real uvicorn process, driven over HTTP (and through its client).

The checkpoint is the cpu preset with untrained weights: everything here is about the wire,
the sessions and the errors, not about what the actions are worth.
"""

from __future__ import annotations

import base64
import io
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from conftest import RunningServer
from PIL import Image
from support.policy_data import write_untrained_checkpoint

from phoenix.client import ServiceClientError
from phoenix.imaging import encode_png
from phoenix.schemas.observation import Observation
from phoenix.vocabulary import VOCABULARY, vocabulary_hash
from services.policy.client import PolicyClient, observation_from_arrays

UP_CLOSED = VOCABULARY.index("I need to move arm upward with gripper closed.")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_untrained_checkpoint(tmp_path_factory.mktemp("policy_ckpt"), tasks=["Lift"])


@pytest.fixture(scope="module")
def server(checkpoint):
    # Two batch workers: the concurrency test below runs batches on two threads at once.
    s = RunningServer(["serve", "policy", "--checkpoint", str(checkpoint), "--threads", "1", "--max-sessions", "3",
                       "--batch-workers", "2"])
    yield s
    s.stop()


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        yield c


def frame(seed: int = 0, size: int = 84) -> dict:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    proprio = {"eef_pos": [0.0, 0.0, 1.0], "eef_quat": [1.0, 0.0, 0.0, 0.0], "gripper_qpos": [0.04, -0.04]}
    return {"images": {"agentview": encode_png(image)}, "proprio": proprio}


def with_image(obs: dict, image: str) -> dict:
    return {**obs, "images": {"agentview": image}}


def png_of(array: np.ndarray, mode: str | None = None) -> str:
    buf = io.BytesIO()
    Image.fromarray(array, mode=mode).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def act(http, **body) -> httpx.Response:
    return http.post("/v1/act", json=body)


# -- health and info -----------------------------------------------------------------------------
def test_health_info_and_openapi(http, server):
    assert http.get("/healthz").json() == {"status": "ok"}
    info = http.get("/v1/info").json()
    assert info["service"] == "policy" and info["vocabulary_hash"] == vocabulary_hash() and info["vocabulary_size"] == 37
    details = info["details"]
    assert details["preset"] == "cpu" and details["history"] == 2 and details["chunk"] == 4
    assert details["checkpoint_id"].startswith("cpu-") and details["camera"] == "agentview" and details["tasks"] == ["Lift"]
    paths = http.get("/openapi.json").json()["paths"]
    assert {"/v1/act", "/v1/sessions", "/v1/sessions/{session_id}", "/v1/sessions/{session_id}/reset"} <= set(paths)


# -- stateless mode ------------------------------------------------------------------------------
def test_stateless_act_by_index_gives_a_chunk(http):
    r = act(http, instruction_index=UP_CLOSED, observations=[frame(0), frame(1)], seed=3)
    assert r.status_code == 200, r.text
    body = r.json()
    actions = np.asarray(body["actions"])
    assert actions.shape == (4, 7) and np.isfinite(actions).all() and np.abs(actions).max() <= 1.0 + 1e-6
    assert body["instruction"] == {"index": UP_CLOSED, "text": VOCABULARY[UP_CLOSED], "match": "index", "similarity": None}
    assert body["frames"] == 2 and body["session_id"] is None
    assert body["sampler"] == "ddim" and body["steps"] == 5 and body["server_ms"] > 0
    assert body["checkpoint_id"] == http.get("/v1/info").json()["details"]["checkpoint_id"]


def test_seeded_requests_repeat_and_samplers_are_selectable(http):
    body = dict(instruction_index=3, observations=[frame(0), frame(1)], seed=11)
    a, b = act(http, **body).json(), act(http, **body).json()
    assert a["actions"] == b["actions"]
    other = act(http, **{**body, "seed": 12}).json()
    assert other["actions"] != a["actions"]
    ddpm = act(http, **{**body, "sampler": "ddpm", "steps": 10}).json()
    assert ddpm["sampler"] == "ddpm" and ddpm["steps"] == 10 and ddpm["actions"] != a["actions"]


def test_instruction_text_is_matched_exactly_parsed_or_by_embedding(http):
    obs = [frame(0)]
    exact = act(http, instruction=VOCABULARY[UP_CLOSED], observations=obs).json()["instruction"]
    assert exact["match"] == "exact" and exact["index"] == UP_CLOSED and exact["similarity"] is None
    parsed = act(http, instruction="move the arm up with the gripper closed", observations=obs).json()["instruction"]
    assert parsed["match"] == "parsed" and parsed["index"] == UP_CLOSED
    odd = act(http, instruction="nudge the end effector a tiny bit", observations=obs).json()["instruction"]
    assert odd["match"] == "embedding" and odd["text"] in VOCABULARY and 0 < odd["similarity"] < 1


def test_concurrent_requests_each_get_the_chunk_they_get_alone(http, server):
    """Batched or not, a seeded request's chunk is its own (to float rounding)."""
    bodies = [dict(instruction_index=i, observations=[frame(i), frame(i + 1)], seed=i) for i in range(8)]
    alone = [act(http, **b).json()["actions"] for b in bodies]
    with httpx.Client(base_url=server.url, timeout=120) as other, ThreadPoolExecutor(8) as pool:
        together = list(pool.map(lambda b: other.post("/v1/act", json=b).json()["actions"], bodies))
    for a, b in zip(alone, together):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    batching = http.get("/v1/info").json()["details"]["batching"]
    assert batching["max_batch"] == 32 and batching["batches"] >= 1 and batching["mean_batch"] >= 1
    assert batching["workers"] == 2
    cache = http.get("/v1/info").json()["details"]["frame_cache"]
    assert cache["capacity"] == 4096 and cache["hits"] >= 8  # the same frames again: encoded once


# -- session mode --------------------------------------------------------------------------------
def test_session_keeps_history_resets_and_matches_stateless(http):
    sid = http.post("/v1/sessions").json()["session_id"]
    try:
        first = act(http, session_id=sid, observations=[frame(0)], instruction_index=5, seed=1).json()
        second = act(http, session_id=sid, observations=[frame(1)], instruction_index=5, seed=1).json()
        third = act(http, session_id=sid, observations=[frame(2)], instruction_index=5, seed=1).json()
        assert [first["frames"], second["frames"], third["frames"]] == [1, 2, 2] and third["session_id"] == sid
        # The session's history equals sending the same frames statelessly.
        stateless = act(http, observations=[frame(1), frame(2)], instruction_index=5, seed=1).json()
        assert stateless["actions"] == third["actions"]
        alone = act(http, observations=[frame(0)], instruction_index=5, seed=1).json()
        assert alone["actions"] == first["actions"]
        # Several frames per call, oldest first, are what one frame per call would have been.
        assert http.post(f"/v1/sessions/{sid}/reset").status_code == 200
        both = act(http, session_id=sid, observations=[frame(0), frame(1), frame(2)], instruction_index=5, seed=1).json()
        assert both["frames"] == 2 and both["actions"] == third["actions"]
        assert http.post(f"/v1/sessions/{sid}/reset").status_code == 200
        after = act(http, session_id=sid, observations=[frame(0)], instruction_index=5, seed=1).json()
        assert after["frames"] == 1 and after["actions"] == first["actions"]
    finally:
        http.delete(f"/v1/sessions/{sid}")
    gone = act(http, session_id=sid, observations=[frame(0)], instruction_index=5)
    assert gone.status_code == 404 and "session_id" in gone.json()["detail"]


def test_a_session_acts_again_on_its_frames_when_sent_none(http):
    """A corrected instruction's chunk for the frames already sent (the loop's speculative chunk
    was asked for the proposal): no new frames, the same history."""
    sid = http.post("/v1/sessions").json()["session_id"]
    try:
        empty = act(http, session_id=sid, observations=[], instruction_index=5, seed=1)
        assert empty.status_code == 422 and "no frames yet" in empty.json()["detail"]
        act(http, session_id=sid, observations=[frame(0)], instruction_index=5, seed=1)
        proposal = act(http, session_id=sid, observations=[frame(1)], instruction_index=5, seed=1).json()
        corrected = act(http, session_id=sid, observations=[], instruction_index=9, seed=1).json()
        expected = act(http, observations=[frame(0), frame(1)], instruction_index=9, seed=1).json()
        assert corrected["frames"] == 2 and corrected["actions"] == expected["actions"] != proposal["actions"]
    finally:
        http.delete(f"/v1/sessions/{sid}")
    stateless = act(http, observations=[], instruction_index=5)
    assert stateless.status_code == 422 and "without a session_id" in stateless.json()["detail"]


def test_client_round_trip_and_errors(server):
    with PolicyClient(server.url) as client:
        assert client.health() and client.info()["details"]["history"] == 2
        sid = client.create_session()
        obs = observation_from_arrays({"agentview": np.zeros((84, 84, 3), np.uint8)}, [0.0] * 9)
        chunk = client.act([obs], instruction="I need to move arm left with gripper open.", session_id=sid)
        assert len(chunk.actions) == 4 and chunk.instruction.match == "exact" and chunk.frames == 1
        # A simulator observation (the shared model) posts as it is.
        by_index = client.act([Observation(**frame(0))] * 2, instruction=UP_CLOSED, seed=0)
        assert by_index.instruction.match == "index" and by_index.frames == 2
        client.reset_session(sid)
        client.delete_session(sid)
        with pytest.raises(ServiceClientError) as err:
            client.delete_session(sid)
        assert err.value.status == 404 and err.value.field == "session_id" and "session_id" in err.value.detail


def test_sessions_are_bounded_per_client_and_idle_ones_reclaimed(checkpoint):
    """Two clients (told apart by their bearer tokens): one at its bound is refused while the
    other still gets sessions; once its sessions sit idle, it takes one of its own back."""
    s = RunningServer(["serve", "policy", "--checkpoint", str(checkpoint), "--max-sessions", "4",
                       "--max-sessions-per-client", "2", "--reclaim-idle", "1"])
    try:
        fuzzer = httpx.Client(base_url=s.url, timeout=60, headers={"Authorization": "Bearer fuzz"})
        robot = httpx.Client(base_url=s.url, timeout=60, headers={"Authorization": "Bearer robot"})
        first = [fuzzer.post("/v1/sessions").json()["session_id"] for _ in range(2)]
        refused = fuzzer.post("/v1/sessions")
        assert refused.status_code == 429 and "this client holds 2 policy sessions" in refused.json()["detail"]
        assert robot.post("/v1/sessions").status_code == 200
        time.sleep(1.2)
        assert fuzzer.post("/v1/sessions").status_code == 200  # its longest-idle session was taken back
        gone = fuzzer.post("/v1/act", json={"session_id": first[0], "observations": [frame(0)], "instruction_index": 1})
        assert gone.status_code == 404 and "reclaimed" in gone.json()["detail"]
        details = robot.get("/v1/info").json()["details"]
        assert details["reclaims"] == 1 and details["max_sessions_per_client"] == 2
    finally:
        s.stop()


def test_session_limit_is_a_429(http):
    made = []
    try:
        for _ in range(10):
            r = http.post("/v1/sessions")
            if r.status_code != 200:
                break
            made.append(r.json()["session_id"])
        assert r.status_code == 429 and "policy sessions are in use" in r.json()["detail"] and len(made) <= 3
    finally:
        for sid in made:
            http.delete(f"/v1/sessions/{sid}")


# -- bad input: 4xx naming the field --------------------------------------------------------------
def _bad_image(kind: str) -> str:
    rng = np.random.default_rng(0)
    if kind == "size":
        return encode_png(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
    if kind == "gray":
        return png_of(rng.integers(0, 256, (84, 84), dtype=np.uint8), "L")
    if kind == "rgba":
        return png_of(rng.integers(0, 256, (84, 84, 4), dtype=np.uint8), "RGBA")
    if kind == "base64":
        return "not base64 at all!!"
    if kind == "garbage":
        return base64.b64encode(b"\x00" * 100).decode()
    raise ValueError(kind)


@pytest.mark.parametrize(
    "kind,message",
    [
        ("size", "must be 84x84, got 64x64"),
        ("gray", "3 channels"),
        ("rgba", "3 channels"),
        ("base64", "not valid base64"),
        ("garbage", "not a decodable"),
    ],
)
def test_bad_images_are_422_naming_the_frame(http, kind, message):
    bad = with_image(frame(0), _bad_image(kind))
    r = act(http, instruction_index=1, observations=[frame(1), bad])
    assert r.status_code == 422 and r.json()["detail"].startswith("observations.1.images.agentview") and message in r.json()["detail"]
    sid = http.post("/v1/sessions").json()["session_id"]
    try:
        r = act(http, instruction_index=1, session_id=sid, observations=[frame(1), bad])
        assert r.status_code == 422 and r.json()["detail"].startswith("observations.1.images.agentview")
        # Neither frame of the refused request entered the history.
        ok = act(http, instruction_index=1, session_id=sid, observations=[frame(0)]).json()
        assert ok["frames"] == 1
    finally:
        http.delete(f"/v1/sessions/{sid}")


@pytest.mark.parametrize(
    "body,field",
    [
        ({"instruction_index": 1, "observations": [{**frame(0), "proprio": [0.0] * 9}]}, "observations.0.proprio"),
        ({"instruction_index": 1, "observations": [{**frame(0), "proprio": {**frame(0)["proprio"], "eef_pos": [0.0] * 2}}]},
         "observations.0.proprio.eef_pos"),
        ({"instruction_index": 1, "observations": [{**frame(0), "proprio": {**frame(0)["proprio"], "eef_quat": [0.0] * 5}}]},
         "observations.0.proprio.eef_quat"),
        ({"instruction_index": 1, "observations": [{**frame(0), "images": {}}]}, "observations.0.images"),
        ({"instruction_index": 1, "observations": [{**frame(0), "images": {"robot0_eye_in_hand": frame(0)["images"]["agentview"]}}]},
         "observations.0.images: no 'agentview' image"),
        ({"instruction": "", "observations": [frame(0)]}, "instruction"),
        ({"instruction": "   ", "observations": [frame(0)]}, "instruction"),
        ({"instruction_index": 37, "observations": [frame(0)]}, "instruction_index"),
        ({"instruction_index": -1, "observations": [frame(0)]}, "instruction_index"),
        ({"observations": [frame(0)]}, "instruction"),
        ({"instruction": "x", "instruction_index": 2, "observations": [frame(0)]}, "instruction"),
        ({"instruction_index": 1}, "observations"),
        ({"instruction_index": 1, "observations": []}, "observations"),
        ({"instruction_index": 1, "observations": [frame(0)] * 3}, "observations"),
        ({"instruction_index": 1, "observations": [frame(0)], "observation": frame(0)}, "observation"),
        ({"instruction_index": 1, "session_id": "abc"}, "observations"),
        ({"instruction_index": 1, "observations": [frame(0)], "sampler": "euler"}, "sampler"),
        ({"instruction_index": 1, "observations": [frame(0)], "steps": 101}, "steps"),
        ({"instruction_index": 1, "observations": [frame(0)], "steps": 0}, "steps"),
        ({"instruction_index": 1, "observations": [frame(0)], "temperature": 1}, "temperature"),
        ({"instruction_index": 1, "observations": [{"images": frame(0)["images"]}]}, "observations.0.proprio"),
    ],
)
def test_bad_requests_are_422_naming_the_field(http, body, field):
    r = act(http, **body)
    assert r.status_code == 422, r.text
    assert field in r.json()["detail"], r.json()


def test_nan_and_infinity_in_proprio_are_422(http):
    for token in ("NaN", "Infinity", "-Infinity"):
        raw = ('{"instruction_index": 1, "observations": [{"images": {"agentview": "%s"}, "proprio": {"eef_pos": [0, 0, %s], '
               '"eef_quat": [0, 0, 0, 1], "gripper_qpos": [0, 0]}}]}') % (frame(0)["images"]["agentview"], token)
        r = http.post("/v1/act", content=raw, headers={"content-type": "application/json"})
        assert r.status_code == 422 and "observations.0.proprio.eef_pos.2" in r.json()["detail"], r.text


def test_unknown_session_and_bodies_too_large(http):
    r = act(http, instruction_index=1, session_id="nope", observations=[frame(0)])
    assert r.status_code == 404 and "session_id" in r.json()["detail"] and "nope" in r.json()["detail"]
    assert http.delete("/v1/sessions/nope").status_code == 404
    assert http.post("/v1/sessions/nope/reset").status_code == 404
    huge = http.post("/v1/act", content=b"{" + b" " * (9 * 1024 * 1024) + b"}", headers={"content-type": "application/json"})
    assert huge.status_code == 413
    assert http.post("/v1/act", content=b"{not json", headers={"content-type": "application/json"}).status_code == 422


def test_serve_with_a_bad_checkpoint_exits_2(tmp_path):
    from typer.testing import CliRunner

    from phoenix.cli import app

    result = CliRunner().invoke(app, ["serve", "policy", "--checkpoint", str(tmp_path)])
    assert result.exit_code == 2 and "config.json not found" in result.output
