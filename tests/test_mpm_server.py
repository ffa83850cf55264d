"""The MPM server as real processes: /v1/motion, bad input, the OpenAI-compatible endpoints
through the official `openai` SDK, and the `openai` backend against a second instance of our
own server and against a misbehaving upstream (hangs, errors, junk, refused choices)."""

from __future__ import annotations

import base64
import io
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import numpy as np
import openai
import pytest
from PIL import Image

from conftest import RunningServer
from phoenix.imaging import encode_png
from phoenix.vocabulary import VOCABULARY, vocabulary_hash
from phoenix.mllm.motion import mpm_question
from support.mpm import CLASS_ANSWERS, TASK, class_image, shared_tiny_checkpoint

RNG = np.random.default_rng(7)
IMAGES = [class_image(k, rng=RNG) for k in range(4)]


@pytest.fixture(scope="module")
def checkpoint() -> Path:
    return shared_tiny_checkpoint()


@pytest.fixture(scope="module")
def mpm(checkpoint):
    server = RunningServer(["serve", "mpm", "--checkpoint", str(checkpoint)])
    yield server
    server.stop()


@pytest.fixture(scope="module")
def relay(mpm):
    """A second MPM whose backend is the first one, spoken to as an OpenAI-compatible server."""
    name = httpx.get(f"{mpm.url}/v1/models").json()["data"][0]["id"]
    server = RunningServer(["serve", "mpm", "--backend", "openai", "--base-url", f"{mpm.url}/v1", "--model", name,
                            "--timeout", "30"])  # generous: the shared test machine is slow
    yield server
    server.stop()


class FakeUpstream:
    """A loopback OpenAI-compatible server that misbehaves on demand (`mode`)."""

    def __init__(self) -> None:
        self.mode = "ok"
        self.requests: list[dict] = []
        upstream = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                upstream.requests.append(body)
                mode = upstream.mode
                if mode == "hang":
                    time.sleep(3)
                if mode == "close":
                    self.connection.shutdown(socket.SHUT_RDWR)
                    return
                if mode == "reject-choice" and "structured_outputs" in body:
                    return self._send(400, {"error": {"message": "structured_outputs is not supported"}})
                if mode == "error":
                    return self._send(500, {"error": {"message": "CUDA out of memory"}})
                if mode == "not-json":
                    return self._send(200, None, raw=b"<html>gateway</html>")
                content = {"junk": "banana bread with jam", "empty": "   ", "hang": VOCABULARY[3]}.get(
                    mode, "Move the arm upward, gripper closed")  # free text the parser understands
                self._send(200, {"id": "x", "object": "chat.completion", "created": 0, "model": body["model"],
                                 "choices": [{"index": 0, "finish_reason": "eos",
                                              "message": {"role": "assistant", "content": content}}]})

            def _send(self, status: int, payload, raw: bytes | None = None) -> None:
                data = raw if raw is not None else json.dumps(payload).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                try:
                    self.wfile.write(data)
                except BrokenPipeError:  # the client gave up first (the hang mode)
                    pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/v1"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()


@pytest.fixture(scope="module")
def fake_upstream():
    upstream = FakeUpstream()
    yield upstream
    upstream.close()


@pytest.fixture(scope="module")
def gateway(fake_upstream):
    server = RunningServer(["serve", "mpm", "--backend", "openai", "--base-url", fake_upstream.url, "--model", "fake",
                            "--timeout", "1.0"])
    deadline = time.monotonic() + 120  # the snapping embedder loads in the background
    while not httpx.get(f"{server.url}/v1/info").json()["details"]["embedder_ready"] and time.monotonic() < deadline:
        time.sleep(0.5)
    yield server
    server.stop()


def _motion(server, image=None, task=TASK, **extra) -> httpx.Response:
    body = {"image": encode_png(IMAGES[0] if image is None else image), "task": task, **extra}
    return httpx.post(f"{server.url}/v1/motion", json=body, timeout=120)


def _data_uri(image: np.ndarray) -> str:
    return f"data:image/png;base64,{encode_png(image)}"


# --- the local backend ---------------------------------------------------------------------


def test_health_and_info(mpm, checkpoint):
    assert httpx.get(f"{mpm.url}/healthz").json() == {"status": "ok"}
    info = httpx.get(f"{mpm.url}/v1/info").json()
    assert info["service"] == "mpm" and info["vocabulary_hash"] == vocabulary_hash() and info["vocabulary_size"] == 37
    details = info["details"]
    assert details["backend"] == "local" and details["preset"] == "cpu" and details["checkpoint"] == str(checkpoint)
    assert details["checkpoint_vocabulary_hash"] == vocabulary_hash()
    assert httpx.get(f"{mpm.url}/openapi.json").json()["paths"].keys() >= {"/v1/motion", "/v1/chat/completions"}


@pytest.mark.parametrize("decoding", ["scored", "greedy"])
def test_motion_answers_what_the_model_learned(mpm, decoding):
    for image, answer in zip(IMAGES, CLASS_ANSWERS):
        r = _motion(mpm, image, decoding=decoding)
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["instruction"]["text"] == answer and VOCABULARY[body["instruction"]["index"]] == answer
        assert body["decoding"] == decoding and body["backend"] == "local"
        assert body["in_vocabulary"] and body["raw_text"] == answer
        assert body["instruction"]["match"] == ("scored" if decoding == "scored" else "exact")
        assert 0.5 < body["score"] <= 1.0 and body["server_ms"] > 0


def test_concurrent_scored_and_greedy_requests_get_their_own_answers(mpm):
    """Scored requests go through the server's batcher, greedy ones beside it under the model
    lock: mixed and concurrent, every answer is the one the request gets alone."""
    from concurrent.futures import ThreadPoolExecutor

    jobs = [(image, answer, decoding) for image, answer in zip(IMAGES, CLASS_ANSWERS) for decoding in ("scored", "greedy")] * 2
    with ThreadPoolExecutor(8) as pool:
        bodies = list(pool.map(lambda job: _motion(mpm, job[0], decoding=job[2]).json(), jobs))
    assert [b["instruction"]["text"] for b in bodies] == [answer for _, answer, _ in jobs]
    assert [b["decoding"] for b in bodies] == [decoding for _, _, decoding in jobs]
    batching = httpx.get(f"{mpm.url}/v1/info").json()["details"]["batching"]
    assert batching["max_batch"] == 32 and batching["batches"] >= 1


def test_default_decoding_is_scored_and_jpeg_and_data_uri_accepted(mpm):
    buf = io.BytesIO()
    Image.fromarray(IMAGES[1]).save(buf, format="JPEG", quality=95)
    uri = "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode()
    r = httpx.post(f"{mpm.url}/v1/motion", json={"image": uri, "task": TASK}, timeout=120)
    assert r.status_code == 200 and r.json()["decoding"] == "scored"
    assert r.json()["instruction"]["text"] == CLASS_ANSWERS[1]


def _gif() -> str:
    buf = io.BytesIO()
    Image.fromarray(IMAGES[0]).save(buf, format="GIF")
    return base64.b64encode(buf.getvalue()).decode()


@pytest.mark.parametrize(
    "body, field, words",
    [
        ({"image": "not base64!!", "task": TASK}, "body.image", "base64"),
        ({"image": base64.b64encode(b"hello world").decode(), "task": TASK}, "body.image", "PNG or JPEG"),
        ({"image": _gif(), "task": TASK}, "body.image", "PNG or JPEG"),
        ({"image": encode_png(IMAGES[0]), "task": "   "}, "body.task", "empty"),
        ({"image": encode_png(IMAGES[0])}, "body.task", "required"),
        ({"image": "", "task": TASK}, "body.image", ""),
        ({"image": encode_png(IMAGES[0]), "task": TASK, "decoding": "beam"}, "body.decoding", ""),
        ({"image": encode_png(IMAGES[0]), "task": TASK, "temperature": 1}, "body.temperature", ""),
        ({"image": encode_png(IMAGES[0]), "task": "x" * 501}, "body.task", ""),
    ],
)
def test_bad_motion_input_is_a_422_naming_the_field(mpm, body, field, words):
    r = httpx.post(f"{mpm.url}/v1/motion", json=body, timeout=120)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert field in detail and words in detail


def test_huge_payload_and_huge_image_are_refused(mpm):
    r = httpx.post(f"{mpm.url}/v1/motion", content=b'{"image": "' + b"A" * (9 * 1024 * 1024) + b'", "task": "x"}',
                   headers={"content-type": "application/json"}, timeout=120)
    assert r.status_code == 413 and "larger than" in r.json()["detail"]
    big = np.zeros((1100, 1100, 3), np.uint8)
    r = _motion(mpm, big)
    assert r.status_code == 422 and "body.image" in r.json()["detail"] and "1024" in r.json()["detail"]


# --- OpenAI-compatible endpoints, through the official SDK -----------------------------------


@pytest.fixture(scope="module")
def client(mpm) -> openai.OpenAI:
    return openai.OpenAI(base_url=f"{mpm.url}/v1", api_key="unused", max_retries=0, timeout=120)


def _messages(image: np.ndarray, text: str) -> list[dict]:
    return [{"role": "system", "content": "You are a robot."},
            {"role": "user", "content": [{"type": "image_url", "image_url": {"url": _data_uri(image)}},
                                         {"type": "text", "text": text}]}]


def test_openai_sdk_models_and_chat(client, mpm):
    models = client.models.list()
    name = models.data[0].id
    assert [m.id for m in models.data] == ["phoenix-mpm-cpu"] == [name]
    for image, answer in zip(IMAGES, CLASS_ANSWERS):
        completion = client.chat.completions.create(model=name, messages=_messages(image, mpm_question(TASK)),
                                                    temperature=0, max_tokens=32)
        assert completion.choices[0].message.content == answer
        assert completion.choices[0].finish_reason == "stop"
        assert completion.usage.completion_tokens > 0 and completion.usage.prompt_tokens > 16


def test_openai_sdk_constrained_choice_matches_scored_motion(client, mpm):
    name = client.models.list().data[0].id
    for image in IMAGES:
        scored = _motion(mpm, image, decoding="scored").json()["instruction"]["text"]
        for extra in ({"structured_outputs": {"choice": list(VOCABULARY)}}, {"guided_choice": list(VOCABULARY)}):
            completion = client.chat.completions.create(model=name, messages=_messages(image, mpm_question(TASK)),
                                                        extra_body=extra)
            assert completion.choices[0].message.content == scored
    # A choice list that excludes the learned answer: the best of what is offered.
    offered = [VOCABULARY[5], VOCABULARY[30]]
    completion = client.chat.completions.create(model=name, messages=_messages(IMAGES[0], mpm_question(TASK)),
                                                extra_body={"guided_choice": offered})
    assert completion.choices[0].message.content in offered


def test_openai_sdk_sampling_and_token_limit(client):
    name = client.models.list().data[0].id
    short = client.chat.completions.create(model=name, messages=_messages(IMAGES[0], mpm_question(TASK)), max_tokens=2)
    assert short.choices[0].finish_reason == "length" and short.usage.completion_tokens == 2
    sampled = client.chat.completions.create(model=name, messages=_messages(IMAGES[0], mpm_question(TASK)),
                                             temperature=1.0, seed=3)
    assert isinstance(sampled.choices[0].message.content, str)


def test_openai_sdk_errors_are_clear(client):
    name = client.models.list().data[0].id
    with pytest.raises(openai.NotFoundError, match="GET /v1/models"):
        client.chat.completions.create(model="gpt-4o", messages=_messages(IMAGES[0], "hi"))
    with pytest.raises(openai.UnprocessableEntityError, match="image_url"):
        client.chat.completions.create(model=name, messages=[{"role": "user", "content": "no image"}])
    remote = [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": "https://example.com/x.png"}},
                                           {"type": "text", "text": "hi"}]}]
    with pytest.raises(openai.UnprocessableEntityError, match="data: URI"):
        client.chat.completions.create(model=name, messages=remote)
    broken = [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": "data:image/png;base64,AAAA"}},
                                           {"type": "text", "text": "hi"}]}]
    with pytest.raises(openai.UnprocessableEntityError, match="messages.0.content.0.image_url.url"):
        client.chat.completions.create(model=name, messages=broken)
    with pytest.raises(openai.BadRequestError, match="stream"):
        client.chat.completions.create(model=name, messages=_messages(IMAGES[0], "hi"), stream=True)
    with pytest.raises(openai.UnprocessableEntityError):
        client.chat.completions.create(model=name, messages=_messages(IMAGES[0], "hi"), n=2)


# --- the openai backend ----------------------------------------------------------------------


def test_openai_backend_against_our_own_server(relay, mpm):
    info = httpx.get(f"{relay.url}/v1/info").json()["details"]
    assert info["backend"] == "openai" and info["base_url"] == f"{mpm.url}/v1"
    for image, answer in zip(IMAGES, CLASS_ANSWERS):
        r = _motion(relay, image)
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["instruction"]["text"] == answer == _motion(mpm, image).json()["instruction"]["text"]
        assert body["decoding"] == "remote-constrained" and body["backend"] == "openai"
        assert body["in_vocabulary"] and body["instruction"]["match"] == "exact" and body["upstream_ms"] > 0
    # Its own OpenAI endpoint relays too.
    relay_client = openai.OpenAI(base_url=f"{relay.url}/v1", api_key="x", max_retries=0, timeout=120)
    name = relay_client.models.list().data[0].id
    completion = relay_client.chat.completions.create(model=name, messages=_messages(IMAGES[2], mpm_question(TASK)))
    assert completion.choices[0].message.content == CLASS_ANSWERS[2]


def test_openai_backend_snaps_free_text(gateway, fake_upstream):
    fake_upstream.mode = "ok"
    r = _motion(gateway)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["instruction"]["text"] == "I need to move arm upward with gripper closed."
    assert body["raw_text"] == "Move the arm upward, gripper closed" and not body["in_vocabulary"]
    assert body["instruction"]["match"] == "parsed" and body["decoding"] == "remote-constrained"
    sent = fake_upstream.requests[-1]
    assert sent["structured_outputs"]["choice"] == list(VOCABULARY) and sent["temperature"] == 0
    image_part, text_part = sent["messages"][0]["content"]
    assert image_part["image_url"]["url"].startswith("data:image/png;base64,")
    assert text_part["text"] == mpm_question(TASK)


def test_a_conversation_reaches_the_upstream_with_the_image_in_its_first_turn(gateway, fake_upstream):
    """The shared OpenAI routes pass earlier turns on (the MCM's second question needs them)."""
    fake_upstream.mode = "ok"
    messages = [
        {"role": "user", "content": [{"type": "image_url", "image_url": {"url": _data_uri(IMAGES[0])}},
                                     {"type": "text", "text": "first question"}]},
        {"role": "assistant", "content": "first answer"},
        {"role": "user", "content": "second question"},
    ]
    r = httpx.post(f"{gateway.url}/v1/chat/completions", json={"model": "fake", "messages": messages}, timeout=60)
    assert r.status_code == 200, r.text
    sent = fake_upstream.requests[-1]["messages"]
    assert [m["role"] for m in sent] == ["user", "assistant", "user"]
    assert sent[0]["content"][0]["image_url"]["url"].startswith("data:image/png;base64,")
    assert sent[0]["content"][1]["text"] == "first question"
    assert sent[1]["content"] == "first answer" and sent[2]["content"] == "second question"
    # A conversation whose last turn is not the user's is refused, naming the field.
    r = httpx.post(f"{gateway.url}/v1/chat/completions", json={"model": "fake", "messages": messages[:2]}, timeout=60)
    assert r.status_code == 422 and r.json()["error"]["param"] == "body.messages.1.role"


def test_the_mpm_client_and_the_environment_configuration(mpm, checkpoint, monkeypatch):
    from services.mpm.client import MPMClient
    from services.mpm.server import MPMServerConfig

    with MPMClient(mpm.url) as client:
        assert client.health() and client.info()["service"] == "mpm"
        answer = client.motion(IMAGES[1], TASK)
    assert answer.instruction.text == CLASS_ANSWERS[1] and answer.decoding == "scored"
    monkeypatch.setenv("PHOENIX_MPM_CHECKPOINT", str(checkpoint))
    monkeypatch.setenv("PHOENIX_MPM_DECODING", "greedy")
    monkeypatch.setenv("PHOENIX_MPM_API_KEY_ENV", "MY_UPSTREAM_KEY")
    monkeypatch.setenv("MY_UPSTREAM_KEY", "sk-test")
    config = MPMServerConfig.from_env()
    assert config.checkpoint == checkpoint and config.decoding == "greedy" and config.api_key == "sk-test"
    monkeypatch.delenv("PHOENIX_MPM_BATCH_WORKERS", raising=False)
    assert MPMServerConfig.from_env().batch.workers == 2  # two scoring batches at once by default
    monkeypatch.setenv("PHOENIX_MPM_BATCH_WORKERS", "1")
    assert MPMServerConfig.from_env().batch.workers == 1


@pytest.mark.parametrize(
    "mode, status, words",
    [
        ("hang", 504, "did not answer within 1 s"),
        ("error", 502, "answered 500: CUDA out of memory"),
        ("close", 502, "cannot reach upstream"),
        ("not-json", 502, "not a chat completion"),
        ("empty", 502, "no text"),
        ("junk", 502, "not a motion instruction"),
    ],
)
def test_openai_backend_failures_are_clear_and_prompt(gateway, fake_upstream, mode, status, words):
    fake_upstream.mode = mode
    start = time.perf_counter()
    r = _motion(gateway)
    assert time.perf_counter() - start < 10
    assert r.status_code == status, r.text
    assert words in r.json()["detail"] and fake_upstream.url in r.json()["detail"]
    fake_upstream.mode = "ok"
    assert _motion(gateway).status_code == 200  # and it recovers


def test_openai_backend_falls_back_when_choices_are_refused(fake_upstream, tmp_path):
    fake_upstream.mode = "reject-choice"
    server = RunningServer(["serve", "mpm", "--backend", "openai", "--base-url", fake_upstream.url, "--model", "fake"])
    try:
        first = _motion(server)
        assert first.status_code == 200, first.text
        assert first.json()["decoding"] == "remote-free"
        assert "structured_outputs" not in fake_upstream.requests[-1]
        assert httpx.get(f"{server.url}/v1/info").json()["details"]["constrained_choice_supported"] is False
    finally:
        server.stop()
        fake_upstream.mode = "ok"


def test_serve_command_errors_exit_2(tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    for args, words in (
        (["serve", "mpm"], "--checkpoint"),
        (["serve", "mpm", "--checkpoint", str(tmp_path / "none")], "no such checkpoint"),
        (["serve", "mpm", "--backend", "openai", "--model", "m"], "--base-url"),
        (["serve", "mpm", "--backend", "openai", "--base-url", "ftp://x", "--model", "m"], "http://"),
        (["serve", "mpm", "--backend", "openai", "--base-url", "http://x/v1", "--model", "m", "--api-key-env",
          "PHOENIX_TEST_UNSET_KEY"], "not set"),
    ):
        r = subprocess.run([sys.executable, "-m", "phoenix.cli", *args], cwd=root, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, (args, r.stderr[-500:])


def test_the_server_names_the_camera_its_mpm_learned_from(mpm):
    from orchestrator.remote import RemoteMPMInstructor, served_camera
    from services.mpm.client import MPMClient

    # The tiny checkpoint records no camera: agentview, as for every MPM before cameras were recorded.
    assert httpx.get(f"{mpm.url}/v1/info").json()["details"]["camera"] == "agentview"
    with MPMClient(mpm.url) as client:
        assert client.camera() == "agentview" == served_camera(client)
        assert RemoteMPMInstructor(client, TASK).camera == "agentview"
        assert RemoteMPMInstructor(client, TASK, camera="robot0_eye_in_hand").camera == "robot0_eye_in_hand"
    assert served_camera(None) == "agentview"
