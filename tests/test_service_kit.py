"""The service kit every server and client shares: one error type and its wire shape, the
bounded session store with idle expiry, and the client base's retry policy (retry only what
is harmless to repeat)."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from phoenix.client import ServiceClient, ServiceClientError, ServiceUnavailable
from phoenix.serving import ServiceError, install_common
from phoenix.sessions import SessionStore


def test_service_error_answers_its_status_field_and_message():
    app = FastAPI()
    install_common(app)

    @app.get("/thing")
    def thing():
        raise ServiceError(404, "session_id", "no session 'x'")

    @app.post("/v1/chat/completions")
    def chat():
        raise ServiceError(400, "body.stream", "streaming is not supported")

    with TestClient(app) as client:
        r = client.get("/thing")
        assert r.status_code == 404
        assert r.json() == {"detail": "session_id: no session 'x'", "errors": [{"field": "session_id", "message": "no session 'x'"}]}
        # OpenAI routes also carry OpenAI's error object, so its SDKs show the message.
        r = client.post("/v1/chat/completions")
        assert r.status_code == 400 and r.json()["error"]["param"] == "body.stream"
        assert r.json()["error"]["message"] == "body.stream: streaming is not supported"


class Closable:
    def __init__(self) -> None:
        self.closed = False

    def close(self) -> None:
        self.closed = True


def test_session_store_bounds_expires_and_closes():
    store: SessionStore[Closable] = SessionStore(2, idle_timeout_s=0.2, kind="widget session")
    a_key, a = store.create(Closable)
    b_key, b = store.create(Closable)
    with pytest.raises(ServiceError) as full:
        store.create(Closable)
    assert full.value.status == 429 and "all 2 widget sessions are in use" in full.value.message
    assert store.get(a_key) is a
    store.delete(a_key)
    assert a.closed and len(store) == 1
    with pytest.raises(ServiceError) as gone:
        store.get(a_key)
    assert gone.value.status == 404 and gone.value.field == "session_id"
    time.sleep(0.3)
    c_key, c = store.create(Closable)  # b expired idle, so there is room again
    assert b.closed and len(store) == 1 and store.get(c_key) is c
    store.close_all()
    assert c.closed and len(store) == 0


def test_one_client_cannot_take_every_session_and_idle_ones_are_reclaimed():
    """The fuzzing story: a client that opened its bound of sessions and went quiet neither
    blocks other clients nor itself past `reclaim_idle_s`; sessions in use are never reclaimed."""
    store: SessionStore[Closable] = SessionStore(4, idle_timeout_s=600, kind="widget session", max_per_client=2,
                                                 reclaim_idle_s=0.2)
    a1, _ = store.create(Closable, "fuzzer")
    a2, item2 = store.create(Closable, "fuzzer")
    with pytest.raises(ServiceError) as bound:
        store.create(Closable, "fuzzer")
    assert bound.value.status == 429 and "this client holds 2 widget sessions" in bound.value.message
    b1, _ = store.create(Closable, "robot")  # another client still gets sessions
    b2, _ = store.create(Closable, "robot")
    time.sleep(0.3)
    with store.use(a1):  # in use: not reclaimable, however long it sat idle before
        a3, _ = store.create(Closable, "fuzzer")  # the fuzzer's own idle a2 is taken back
    assert item2.closed and store.reclaims == 1 and len(store) == 4
    with pytest.raises(ServiceError) as gone:
        store.get(a2)
    assert gone.value.status == 404 and "reclaimed" in gone.value.message
    # A full table: a new client takes the longest-idle session of anyone.
    time.sleep(0.3)
    c1, _ = store.create(Closable, "newcomer")
    assert len(store) == 4 and store.reclaims == 2
    survivors = {k for k in (a1, a3, b1, b2) if _exists(store, k)}
    assert len(survivors) == 3 and store.get(c1) is not None


def test_a_full_table_with_only_busy_or_fresh_sessions_still_refuses():
    store: SessionStore[Closable] = SessionStore(1, idle_timeout_s=600, reclaim_idle_s=60)
    store.create(Closable, "a")
    with pytest.raises(ServiceError) as full:
        store.create(Closable, "b")
    assert full.value.status == 429 and "all 1 sessions are in use" in full.value.message
    with pytest.raises(ValueError, match="max_per_client"):
        SessionStore(2, 1.0, max_per_client=0)


def _exists(store, key) -> bool:
    try:
        store.get(key)
        return True
    except ServiceError:
        return False


def test_a_session_in_use_is_not_reaped_and_its_idle_clock_starts_after_the_call():
    store: SessionStore[Closable] = SessionStore(2, idle_timeout_s=0.2)
    key, item = store.create(Closable)
    with store.use(key):
        time.sleep(0.4)  # a long call: longer than the idle timeout
        assert store.reap_idle() == [] and not item.closed
    assert store.reap_idle() == []  # the clock restarted when the call ended
    time.sleep(0.3)
    assert store.reap_idle() == [key] and item.closed


def test_a_failed_build_frees_its_slot():
    store: SessionStore[Closable] = SessionStore(1, idle_timeout_s=60)

    def broken() -> Closable:
        raise ValueError("no such camera")

    with pytest.raises(ValueError):
        store.create(broken)
    store.create(Closable)  # the slot was given back


class BrokenClose(Closable):
    def close(self) -> None:
        self.closed = True
        raise RuntimeError("the shadow environment would not shut down")


def test_a_session_whose_close_raises_is_freed_and_does_not_stop_the_others(caplog):
    """Session 9's 429: sessions whose close raised stayed counted until the table was full."""
    store: SessionStore[Closable] = SessionStore(2, idle_timeout_s=0.2)
    key, broken = store.create(BrokenClose)
    store.delete(key)  # no error to the client: the session is gone either way
    assert broken.closed and len(store) == 0 and "its slot is freed anyway" in caplog.text
    first, _ = store.create(BrokenClose)
    _, healthy = store.create(Closable)
    time.sleep(0.3)
    assert len(store.reap_idle()) == 2 and len(store) == 0 and healthy.closed  # expiry went on past the raise
    store.create(Closable)
    store.create(Closable)  # both slots usable again
    with pytest.raises(ServiceError):
        store.get(first)


class Flaky:
    """A loopback server answering 503 to the first `failures` requests, then 200."""

    def __init__(self, failures: int) -> None:
        self.failures, self.hits = failures, 0
        flaky = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def _answer(self) -> None:
                flaky.hits += 1
                status = 503 if flaky.hits <= flaky.failures else 200
                body = json.dumps({"status": "ok"} if status == 200 else {"detail": "warming up"}).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            do_GET = do_POST = _answer

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()


def test_only_idempotent_calls_are_retried():
    flaky = Flaky(failures=2)
    try:
        with ServiceClient(flaky.url, timeout_s=5, retries=2) as client:
            assert client.health()  # two 503s, then the answer
            assert flaky.hits == 3
            flaky.failures, flaky.hits = 1, 0
            with pytest.raises(ServiceClientError) as refused:
                client.call("POST", "/v1/sessions/x/step", json={})  # a step: never repeated
            assert refused.value.status == 503 and flaky.hits == 1 and "warming up" in refused.value.detail
    finally:
        flaky.close()


def test_a_server_that_is_not_there_is_unavailable_not_refused():
    from phoenix.launcher import free_port

    with ServiceClient(f"http://127.0.0.1:{free_port()}", timeout_s=1, retries=1) as client:
        with pytest.raises(ServiceUnavailable) as down:
            client.info()
    assert down.value.status == 0 and "cannot reach" in down.value.detail


def test_a_bearer_token_guards_every_route_but_healthz():
    from phoenix.serving import install_auth, install_health_and_info

    app = FastAPI()
    install_common(app)
    install_auth(app, "s3cret")
    install_health_and_info(app, "test", dict)
    with TestClient(app) as client:
        assert client.get("/healthz").status_code == 200
        missing = client.get("/v1/info")
        assert missing.status_code == 401 and missing.json()["errors"][0]["field"] == "authorization"
        assert missing.headers["www-authenticate"] == "Bearer"
        assert client.get("/v1/info", headers={"Authorization": "Bearer nope"}).status_code == 401
        assert client.get("/v1/info", headers={"Authorization": "Bearer s3cret"}).json()["service"] == "test"


def test_exposing_a_server_beyond_loopback_needs_a_token_or_insecure(monkeypatch):
    from typer.testing import CliRunner

    from phoenix.cli import app
    from phoenix.serving import check_exposure

    check_exposure("127.0.0.1", None, False)
    check_exposure("0.0.0.0", "t", False)
    check_exposure("0.0.0.0", None, True)
    with pytest.raises(ValueError, match="--insecure"):
        check_exposure("0.0.0.0", None, False)
    runner = CliRunner()
    for command in (["serve", "simulator"], ["serve", "policy", "--checkpoint", "x"], ["serve", "mpm", "--checkpoint", "x"],
                    ["serve", "mcm", "--checkpoint", "x"]):
        result = runner.invoke(app, [*command, "--host", "0.0.0.0"])
        assert result.exit_code == 2 and "--insecure" in " ".join(result.output.split()), command
    monkeypatch.delenv("NO_SUCH_TOKEN", raising=False)
    result = runner.invoke(app, ["serve", "simulator", "--auth-token-env", "NO_SUCH_TOKEN"])
    assert result.exit_code == 2 and "not set" in result.output


def test_a_real_server_with_a_token_and_a_client_that_sends_it(monkeypatch):
    from conftest import RunningServer

    from services.simulator.client import SimulatorClient

    monkeypatch.setenv("PHOENIX_TEST_TOKEN", "tok-123")
    server = RunningServer(["serve", "simulator", "--auth-token-env", "PHOENIX_TEST_TOKEN", "--max-sessions", "1"])
    try:
        with SimulatorClient(server.url, api_key="tok-123") as good, SimulatorClient(server.url) as anonymous:
            assert good.info()["service"] == "simulator" and anonymous.health()
            with pytest.raises(ServiceClientError) as refused:
                anonymous.tasks()
            assert refused.value.status == 401 and refused.value.field == "authorization"
    finally:
        server.stop()


def test_phoenix_up_checks_its_options_before_starting_anything(tmp_path):
    from typer.testing import CliRunner

    from phoenix.cli import app

    runner = CliRunner()
    result = runner.invoke(app, ["up", "--services", "simulator,policy"])
    assert result.exit_code == 2 and "--policy-checkpoint" in result.output
    result = runner.invoke(app, ["up", "--mpm-checkpoint", str(tmp_path / "nope")])
    assert result.exit_code == 2 and "is not a directory" in " ".join(result.output.split())
    result = runner.invoke(app, ["up", "--services", "simulator,teleporter"])
    assert result.exit_code == 2 and "unknown service" in result.output


@pytest.mark.parametrize("signal_name", ["SIGTERM", "SIGINT"])
def test_phoenix_up_stops_its_services_on_sigterm_and_on_sigint_in_the_background(tmp_path, signal_name):
    """`make demo` starts `phoenix up` in the background of a script (SIGINT ignored there) and
    stops it with a signal: the servers must go with it, not be left holding their ports."""
    import os
    import signal
    import socket
    import subprocess
    import sys

    from phoenix.launcher import DEFAULT_PORTS

    port = DEFAULT_PORTS["simulator"]
    with socket.socket() as probe:
        if probe.connect_ex(("127.0.0.1", port)) == 0:
            pytest.skip(f"port {port} is in use (a simulator running here?)")
    log = tmp_path / "up.log"
    # As a non-interactive shell starts a background job: SIGINT ignored (inherited by Python).
    proc = subprocess.Popen([sys.executable, "-m", "phoenix.cli", "up", "--services", "simulator",
                             "--log-dir", str(tmp_path / "logs")], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.monotonic() + 180
        while "all healthy" not in log.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.5)
        proc.send_signal(getattr(signal, signal_name))
        proc.wait(timeout=60)
        with socket.socket() as probe:
            assert probe.connect_ex(("127.0.0.1", port)) != 0, "the simulator outlived phoenix up"
        assert "stopping" in log.read_text()
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)


def test_servers_parse_http_in_c_and_refuse_an_unknown_parser(monkeypatch):
    """run_server's default takes httptools and uvloop (dependencies: the pure-Python h11 parser
    holds the interpreter lock a batched model needs); PHOENIX_HTTP names another, or is refused."""
    import typer
    import uvicorn
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    from phoenix.serving import run_server

    config = uvicorn.Config(FastAPI(), http="auto", loop="auto")
    config.load()
    assert config.http_protocol_class is HttpToolsProtocol
    import uvloop  # noqa: F401  (uvicorn's loop="auto" takes it when importable)

    monkeypatch.setenv("PHOENIX_HTTP", "h2")
    with pytest.raises(typer.Exit) as refused:
        run_server(FastAPI(), "127.0.0.1", 0)
    assert refused.value.exit_code == 2
