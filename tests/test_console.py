"""The operator console: a person in the loop of served episodes (pause, step, override, accept,
reject; the controls held by one named operator), every human action in the correction log and
its export, browser sign-in by session cookie; and the page itself, driven in a real headless
Chromium through Playwright (Debian's chromium: no browser download)."""

from __future__ import annotations

import os
import shutil
import threading
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from support.waiting import wait_until
from typer.testing import CliRunner

from orchestrator.correction_log import open_log
from orchestrator.episodes import Servers
from orchestrator.human_console import human_actions
from orchestrator.server import OrchestratorServerConfig, create_app
from phoenix.cli import app as cli_app
from phoenix.correction_data import CorrectionDataset
from phoenix.launcher import free_port
from phoenix.serving import SESSION_COOKIE, BrowserSessions

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture()
def api(servers, tmp_path):
    config = OrchestratorServerConfig(servers=Servers(**servers), run_dir=tmp_path / "run")
    with TestClient(create_app(config)) as client:
        yield client, tmp_path / "run"


def _refused(answer, status: int, field: str) -> None:
    assert answer.status_code == status, answer.text
    assert any(field in e["field"] for e in answer.json()["errors"]), answer.json()


def _waiting(client, episode_id: int, tick: int) -> dict:
    def found():
        state = client.get(f"/v1/episodes/{episode_id}/console").json()
        return state if state["waiting"] and state["waiting"]["tick"] == tick else None
    return wait_until(found, what=f"tick {tick} to wait")


def test_a_person_decides_ticks_and_every_decision_lands_in_the_log_and_its_export(api, tmp_path):
    client, run_dir = api
    started = client.post("/v1/episodes", json={"task": "Lift", "method": "human", "seed": 7, "max_steps": 400,
                                                "human_every": 1, "human_timeout_s": 60})
    assert started.status_code == 201, started.text
    eid = started.json()["episode_id"]
    base = f"/v1/episodes/{eid}"
    _refused(client.post(f"{base}/pause", json={"key": "not-the-key"}), 403, "key")
    taken = client.post(f"{base}/controls", json={"operator": "Ada"}).json()
    key = taken["key"]
    assert taken["state"]["operator"] == "Ada"
    _refused(client.post(f"{base}/controls", json={"operator": "Bob"}), 409, "operator")
    _refused(client.post(f"{base}/controls", json={"operator": ""}), 422, "body.operator")

    waiting = _waiting(client, eid, 0)["waiting"]
    assert waiting["why"] == "every" and waiting["advice"] is not None and waiting["deadline"] > time.time()
    assert client.get(waiting["frame_url"]).content[:4] == b"\x89PNG"  # the waiting frame, before it is logged
    override = {"key": key, "instruction": 3, "failure_type": "not_above_object", "goal": "grasp the red cube"}
    _refused(client.post(f"{base}/override", json={**override, "failure_type": "sneezing"}), 422, "failure_type")
    _refused(client.post(f"{base}/override", json={**override, "instruction": 37}), 422, "body.instruction")
    _refused(client.post(f"{base}/override", json={**override, "key": "x" * 20}), 403, "key")
    assert client.post(f"{base}/override", json=override).status_code == 200
    _waiting(client, eid, 1)
    assert client.post(f"{base}/reject", json={"key": key}).status_code == 200
    _waiting(client, eid, 2)
    assert client.post(f"{base}/accept", json={"key": key}).status_code == 200
    assert client.post(f"{base}/pause", json={"key": key}).json()["paused"]
    assert _waiting(client, eid, 3)["waiting"]["why"] == "paused"
    assert _waiting(client, eid, 3)["waiting"]["deadline"] is None  # paused: waits until told
    assert client.post(f"{base}/step", json={"key": key}).status_code == 200
    _waiting(client, eid, 4)
    assert client.post(f"{base}/stop").json()["state"] == "stopping"
    wait_until(lambda: client.get(base).json()["state"] == "stopped", what="the stop")
    _refused(client.post(f"{base}/resume", json={"key": key}), 409, "episode_id")
    released = client.request("DELETE", f"{base}/controls", json={"key": key})
    assert released.status_code == 200 and released.json()["state"]["operator"] is None

    ticks = client.get(base).json()["ticks"]
    assert [t["tick"] for t in ticks] == [0, 1, 2, 3]
    first = ticks[0]
    assert (first["decided"]["index"], first["decided_by"], first["operator"], first["human_action"]) == (3, "human", "Ada", "override")
    assert first["failure"] and first["reflection"] == "The gripper is not above the red cube."
    assert "human" in first["latency_ms"] and "corrector" in first["latency_ms"] and first["advice"] is not None
    assert (ticks[1]["human_action"], ticks[1]["failure"], ticks[1]["decided"]) == ("reject", False, ticks[1]["proposal"])
    assert ticks[2]["human_action"] == "accept" and ticks[3]["human_action"] is None  # a step decides nothing

    review = client.get(f"/v1/log/episodes/{eid}").json()
    assert review["episode"]["human_decisions"] == 3 and review["episode"]["operators"] == ["Ada"]
    assert review["ticks"][0]["human"]["operator"] == "Ada" and review["ticks"][0]["decided_by"] == "human"
    listed = next(e for e in client.get("/v1/log/episodes").json()["episodes"] if e["episode_id"] == eid)
    assert listed["reason"] == "stopped" and listed["corrections"] >= 1

    log = open_log(run_dir)
    try:
        actions = [(a["tick"], a["action"], a["operator"]) for a in human_actions(log, eid)]
        assert [a for a in actions if a[1] in ("override", "reject", "accept")] == [
            (0, "override", "Ada"), (1, "reject", "Ada"), (2, "accept", "Ada")]
        assert {"take", "pause", "step"} <= {a[1] for a in actions}
        assert [t["decided_by"] for t in log.ticks(eid)][:3] == ["human"] * 3
    finally:
        log.close()

    out = tmp_path / "corrections"
    result = CliRunner().invoke(cli_app, ["log", "export", str(run_dir), "--to", "corrections", "--out", str(out)])
    assert result.exit_code == 0, result.output
    records = {r.tick: r for r in CorrectionDataset(out).records()}
    assert (records[0].corrector, records[0].operator, records[0].failure, records[0].corrected) == ("human", "Ada", True, 3)
    assert records[0].failure_type == "not_above_object" and records[0].goal == "grasp the red cube"
    assert (records[1].corrector, records[1].failure) == ("human", False) and records[3].corrector == "script"


def test_an_unanswered_tick_runs_its_proposal_and_a_queued_override_takes_the_next_tick(api):
    client, _ = api
    eid = client.post("/v1/episodes", json={"task": "Lift", "method": "human", "seed": 8, "max_steps": 8,
                                            "human_every": 1, "human_timeout_s": 0.3}).json()["episode_id"]
    done = wait_until(lambda: (d := client.get(f"/v1/episodes/{eid}").json())["state"] != "running" and d, what="the end")
    assert done["state"] == "done" and [t["decided"] == t["proposal"] for t in done["ticks"]] == [True, True]
    assert all("no decision from the console" in t["corrector_error"] for t in done["ticks"])

    eid = client.post("/v1/episodes", json={"task": "Lift", "method": "motion", "seed": 9, "max_steps": 400}).json()["episode_id"]
    key = client.post(f"/v1/episodes/{eid}/controls", json={"operator": "Cy"}).json()["key"]
    queued = client.post(f"/v1/episodes/{eid}/override", json={
        "key": key, "instruction": 0, "failure_type": "overshooting", "goal": "lift the red cube",
        "reflection": "Too far, slow down."}).json()
    ticks_then = client.get(f"/v1/episodes/{eid}").json()["tick_count"]
    decided = wait_until(lambda: [t for t in client.get(f"/v1/episodes/{eid}").json()["ticks"] if t["human_action"]],
                    what="the override to run")
    assert queued["queued_override"] is None or queued["queued_override"]["index"] == 0
    assert decided[0]["tick"] >= ticks_then and decided[0]["decided"]["index"] == 0
    assert decided[0]["reflection"] == "Too far, slow down." and decided[0]["operator"] == "Cy"
    client.post(f"/v1/episodes/{eid}/stop")
    wait_until(lambda: client.get(f"/v1/episodes/{eid}").json()["state"] == "stopped", what="the stop")


def test_the_console_helpers_and_bad_input(api):
    client, _ = api
    options = client.get("/v1/console/options").json()
    assert len(options["vocabulary"]) == 37 and options["vocabulary"][0]["directions"] == []
    assert {"motion", "phoenix", "human", "oracle"} == set(options["methods"])
    assert "Lift" in [t["name"] for t in options["tasks"]] and len(options["failure_types"]) == 12
    taxonomy = client.get("/v1/console/taxonomy", params={"task": "Stack_D0", "variant": "color"}).json()
    assert taxonomy["subgoals"][0] == "grasp the blue cube"
    text = client.get("/v1/console/reflection", params={"failure_type": "not_closing", "goal": "grasp the can"}).json()
    assert text["reflection"] == "The gripper is around the can but is not closing."
    _refused(client.get("/v1/console/reflection", params={"failure_type": "x", "goal": "g"}), 422, "failure_type")
    _refused(client.post("/v1/episodes", json={"task": "Lift", "method": "human", "seed": 1, "human_timeout_s": 0}),
             422, "body.human_timeout_s")
    _refused(client.post("/v1/episodes/424242/controls", json={"operator": "Ada"}), 404, "episode_id")
    _refused(client.get("/v1/log/episodes/424242"), 404, "episode_id")
    page = client.get("/console")
    assert page.status_code == 200 and "<script" in page.text and "http" not in page.text.split("<body")[0].replace(
        "http-equiv", "")  # nothing fetched from elsewhere


def test_in_human_mode_only_flagged_ticks_wait_and_accepting_runs_the_mcm_correction(tmp_path):
    import numpy as np

    from orchestrator.correction_log import CorrectionLog
    from orchestrator.human_console import EpisodeConsole
    from orchestrator.rollout import Correction, Frame

    log = CorrectionLog(tmp_path)
    console = EpisodeConsole(1, "human", log, threading.Lock(), every=0, timeout_s=30)
    frame = Frame(images={"agentview": np.zeros((8, 8, 3), np.uint8)}, proprio=np.zeros(9), step=0)
    fine = Correction(failure=False, instruction=3)
    assert console.decide(0, frame, 3, fine, None) is None and console.state().waiting is None  # not flagged: no wait
    flagged = Correction(failure=True, instruction=7, failure_type="not_closing", reflection="r", goal="g")
    answer: list = []
    worker = threading.Thread(target=lambda: answer.append(console.decide(1, frame, 3, flagged, None)))
    worker.start()
    waiting = wait_until(lambda: console.state().waiting, 10, "the flagged tick to wait")
    assert (waiting.why, waiting.default.index, waiting.advice.instruction.index) == ("flagged", 3, 7)  # the proposal stands by default
    assert console.pending_image(1).shape == (8, 8, 3)
    key = console.take("Ada")
    console.accept(key)
    worker.join(10)
    assert answer == [flagged]
    log.close()


def test_a_browser_signs_in_once_for_a_session_cookie(servers, tmp_path):
    config = OrchestratorServerConfig(servers=Servers(**servers), run_dir=tmp_path, auth_token="s3cret-token")
    with TestClient(create_app(config)) as client:
        assert client.get("/console").status_code == 200  # the page itself signs in
        assert client.get("/console/static/console.js").status_code == 200
        _refused(client.get("/v1/episodes"), 401, "authorization")
        _refused(client.post("/v1/auth/session", json={"token": "guess"}), 401, "token")
        answer = client.post("/v1/auth/session", json={"token": "s3cret-token"})
        assert answer.status_code == 200 and answer.json()["expires"] > time.time()
        cookie = answer.headers["set-cookie"].lower()
        assert "httponly" in cookie and "samesite=strict" in cookie and cookie.startswith(SESSION_COOKIE)
        assert client.get("/v1/episodes").status_code == 200  # the cookie now stands for the token
        assert client.delete("/v1/auth/session").status_code == 200
        _refused(client.get("/v1/episodes"), 401, "authorization")
    sessions = BrowserSessions(ttl_s=0.05)
    session, _ = sessions.issue()
    assert sessions.valid(session)
    time.sleep(0.1)
    assert not sessions.valid(session)  # sessions expire


def _write_results(folder: Path) -> None:
    """What `phoenix eval table` writes (table.md, table.csv, table.png), by its own writer."""
    from orchestrator.table_eval import Cell, write_table

    folder.mkdir(parents=True, exist_ok=True)
    write_table({("Lift", "motion"): Cell(3, 5), ("Lift", "phoenix"): Cell(4, 5)}, ["Lift"], ["motion", "phoenix"], folder)


def test_the_review_serves_the_evaluation_tables_and_lifelong_curves_and_nothing_outside_their_folders(servers, tmp_path):
    from PIL import Image

    run_dir, extra = tmp_path / "run", tmp_path / "results"
    _write_results(extra / "eval")
    (extra / "curve").mkdir(parents=True)
    Image.new("RGB", (20, 10), "white").save(extra / "curve" / "lifelong.png")
    (extra / "curve" / "lifelong.md").write_text("# Lifelong learning: Lift\n")
    (tmp_path / "secret.png").write_bytes(b"\x89PNG not for you")
    (extra / "escape.png").symlink_to(tmp_path / "secret.png")  # a link out of the folder is neither listed nor served
    config = OrchestratorServerConfig(servers=Servers(**servers), run_dir=run_dir, results=(extra,))
    with TestClient(create_app(config)) as client:
        (run_dir / "frames" / "1").mkdir(parents=True)
        Image.new("RGB", (4, 4)).save(run_dir / "frames" / "1" / "00000.png")  # tick frames are not results
        Image.new("RGB", (4, 4)).save(run_dir / "plot.png")
        listed = client.get("/v1/results").json()
        assert listed["roots"] == [str(run_dir), str(extra)]
        by_path = {(r["root"], r["path"]): r for r in listed["results"]}
        assert set(by_path) == {(0, "plot.png"), (1, "eval/table.png"), (1, "curve/lifelong.png")}
        table, curve, other = by_path[(1, "eval/table.png")], by_path[(1, "curve/lifelong.png")], by_path[(0, "plot.png")]
        assert (table["kind"], curve["kind"], other["kind"]) == ("table", "lifelong", "other")
        assert "| Method | Lift | Mean |" in table["markdown"] and curve["markdown"].startswith("# Lifelong")
        assert other["markdown"] is None and abs(table["modified"] - (extra / "eval" / "table.png").stat().st_mtime) < 1e-3
        assert [r["index"] for r in listed["results"]] == [0, 1, 2]
        assert [r["modified"] for r in listed["results"]] == sorted((r["modified"] for r in listed["results"]), reverse=True)

        served = client.get(table["url"])
        assert served.status_code == 200 and served.headers["content-type"] == "image/png"
        assert served.content == (extra / "eval" / "table.png").read_bytes()
        assert client.get("/v1/results/1/eval/table.png").content == served.content  # by folder and path
        assert client.get("/v1/results/1/eval/table.md").text.startswith("| Method")
        assert client.get("/v1/results/1/curve/lifelong.png").content[:4] == b"\x89PNG"

        _refused(client.get("/v1/results/1/..%2Fsecret.png"), 422, "path")
        _refused(client.get("/v1/results/1/eval/..%2F..%2Fsecret.png"), 422, "path")
        _refused(client.get("/v1/results/1/%2Fetc%2Fpasswd"), 422, "path")
        _refused(client.get("/v1/results/1/escape.png"), 422, "path")  # the link resolves outside
        _refused(client.get("/v1/results/1/eval/table.csv"), 422, "path")  # pictures and their tables only
        _refused(client.get("/v1/results/0/frames/1/00000.png"), 404, "path")
        _refused(client.get("/v1/results/7/table.png"), 422, "root")
        _refused(client.get("/v1/results/x/table.png"), 422, "root")
        _refused(client.get("/v1/results/99"), 404, "index")
        _refused(client.get("/v1/results/1/eval/nothing.png"), 404, "path")


# -- the page in a real browser ---------------------------------------------------------------
TOKEN = "console-test-token"


class _LiveOrchestrator:
    """The orchestrator app on a loopback port, served by uvicorn in a thread (a browser needs
    real HTTP; in process, the test reads its log directly)."""

    def __init__(self, config: OrchestratorServerConfig) -> None:
        import uvicorn

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(create_app(config), host="127.0.0.1", port=self.port, log_level="warning",
                                                    timeout_graceful_shutdown=2))  # open event streams end then
        self.thread = threading.Thread(target=self.server.run, name="console-orchestrator", daemon=True)
        self.thread.start()
        wait_until(lambda: self.server.started, 30, "the orchestrator to listen")

    def drop_connections(self) -> None:
        """Cut every open connection (the event streams among them), as a lost network would."""
        for connection in list(self.server.server_state.connections):
            connection.loop.call_soon_threadsafe(connection.transport.close)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)


@pytest.fixture(scope="module")
def live(servers, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("console-run")
    server = _LiveOrchestrator(OrchestratorServerConfig(servers=Servers(**servers), run_dir=run_dir, auth_token=TOKEN))
    yield server, run_dir
    server.stop()


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install -e '.[test]' (scripts/setup.sh)")
    if CHROMIUM is None:
        pytest.skip("no chromium executable (scripts/setup.sh installs Debian's chromium)")
    with sync_api.sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, headless=True)
        yield chromium
        chromium.close()


@pytest.fixture()
def open_page(browser, live):
    """Signed-in console pages, each in its own browser context (its own cookie), closed after
    the test whatever happened (an open event stream would hold the server's shutdown)."""
    contexts = []

    def open_one():
        contexts.append(browser.new_context(viewport={"width": 1280, "height": 900}))
        return _signed_in_page(contexts[-1].new_page(), live)

    yield open_one
    for context in contexts:
        context.close()


def _signed_in_page(page, live):
    server, _ = live
    page.goto(f"{server.url}/console")
    page.wait_for_selector("#signin[open]")  # the API answered 401: the page asks for the token
    page.fill("#signin-token", TOKEN)
    page.keyboard.press("Enter")
    page.wait_for_function("!document.getElementById('signin').open")
    page.wait_for_function("document.querySelectorAll('#start-task option').length > 3")
    return page


def _start(page, method: str, task: str = "Lift", **fields: str) -> None:
    """Start an episode from the page's form; `fields` fill the `#start-*` inputs (max_steps ->
    #start-max-steps)."""
    page.select_option("#start-task", task)
    page.select_option("#start-method", method)
    for name, value in fields.items():
        page.fill(f"#start-{name.replace('_', '-')}", value)
    page.click("#start-button")


def _wait_for_ticks(page, expression: str, timeout_s: float = 120) -> None:
    """Wait for the episode to get on (a tick count), saying where the page stood if it did not:
    under the parallel suite the tiny servers share 2 cores with trainings, so ticks come slowly."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_function(expression, timeout=timeout_s * 1000)
    except PlaywrightTimeout as exc:
        raise AssertionError(
            f"not true after {timeout_s:.0f} s: {expression}; the page shows tick {_tick_shown(page)}, "
            f"status {page.text_content('#status')!r}, outcome {page.text_content('#outcome')!r}, "
            f"waiting {page.text_content('#waiting')!r}") from exc


def _tick_shown(page) -> int:
    text = page.text_content("#tick-number")
    return int(text) if text and text.strip().isdigit() else -1


def test_an_operator_watches_pauses_and_overrides_by_keyboard_and_the_log_says_who(open_page, live, tmp_path):
    server, run_dir = live
    page = open_page()
    cookies = page.context.cookies()
    assert any(c["name"] == SESSION_COOKIE and c["httpOnly"] and c["sameSite"] == "Strict" for c in cookies)
    _start(page, "phoenix", seed="4242")
    _wait_for_ticks(page, "Number(document.getElementById('tick-number').textContent) >= 2")
    first_src = page.get_attribute("#frame", "src")
    page.wait_for_function(f"(img => img.src.includes('/frames/') && !img.src.endsWith('{first_src}') && img.complete "
                           "&& img.naturalWidth > 0)(document.getElementById('frame'))", timeout=30_000)  # frames update
    episode_id = int(page.evaluate("location.hash").split("=")[1])

    # Keyboard only: name, take the controls, pause, compose forward + right, send.
    page.focus("#operator-name")
    page.keyboard.type("Grace")
    page.keyboard.press("Tab")  # the name is committed; focus moves to "Take the controls"
    page.keyboard.press("Enter")
    page.wait_for_selector("#holder:has-text('Grace holds the controls')")
    page.keyboard.press("Tab")  # leave the button: shortcuts act on the page
    page.evaluate("document.activeElement.blur()")
    page.keyboard.press("Space")
    page.wait_for_selector("#waiting:not([hidden])", timeout=30_000)
    paused_at = int(page.get_attribute("#waiting", "data-tick"))
    assert "paused" in page.text_content("#waiting")
    page.keyboard.press("w")
    page.keyboard.press("d")
    assert "forward and right" in page.text_content("#instruction")
    page.select_option("#failure-type", "wrong_direction")
    page.evaluate("document.activeElement.blur()")
    page.wait_for_function("document.getElementById('reflection').value.includes('wrong way')")
    shot = Path(os.environ.get("PHOENIX_CONSOLE_SCREENSHOT", tmp_path / "console.png"))
    page.screenshot(path=str(shot), full_page=True)
    page.keyboard.press("Enter")
    row = page.wait_for_selector("#ticks tr.human", timeout=30_000)
    assert "forward and right" in row.text_content() and "Grace" in row.text_content()

    # A reload re-attaches, catches up with every tick so far, and keeps the controls.
    shown = page.locator("#ticks tbody tr").count()
    page.reload()  # the cookie signs the page in again
    page.wait_for_function(f"document.querySelectorAll('#ticks tbody tr').length >= {shown}", timeout=30_000)
    page.wait_for_selector("#holder:has-text('Grace holds the controls')")
    assert page.locator("#ticks tr.human").count() == 1
    # A state older than the page's (an action's answer overtaken by the stream) changes nothing.
    assert page.evaluate("(() => { const s = ui.console; onState({...s, version: s.version - 1, paused: !s.paused});"
                         " return ui.console === s; })()")
    page.keyboard.press("Space")  # resume
    _wait_for_ticks(page, f"Number(document.getElementById('tick-number').textContent) > {paused_at + 2}")
    page.click("#stop")
    page.wait_for_selector("#outcome:has-text('stopped')", timeout=30_000)

    log = open_log(run_dir)
    try:
        decided = [a for a in human_actions(log, episode_id) if a["action"] == "override"]
        assert [(a["tick"], a["operator"], a["failure_type"]) for a in decided] == [(paused_at, "Grace", "wrong_direction")]
        tick = next(t for t in log.ticks(episode_id) if t["tick"] == paused_at)
        assert tick["decided_by"] == "human" and "forward and right" in log_text(tick["decided"])
    finally:
        log.close()
    out = tmp_path / "corrections"
    result = CliRunner().invoke(cli_app, ["log", "export", str(run_dir), "--to", "corrections", "--out", str(out)])
    assert result.exit_code == 0, result.output
    human = [r for r in CorrectionDataset(out).records() if r.corrector == "human"]
    assert [(r.tick, r.operator, r.failure) for r in human] == [(paused_at, "Grace", True)]

    # Review: the episode in the list, its timeline with the person's tick highlighted, scrubbable.
    page.click("#tab-review")
    page.wait_for_selector(f"#episodes button[aria-label='timeline of episode {episode_id}']").click()
    page.wait_for_selector("#strip button.human")
    page.focus("#scrub")
    for _ in range(paused_at):
        page.keyboard.press("ArrowRight")
    assert "Grace" in page.text_content("#timeline-detail")


def log_text(index: int) -> str:
    from phoenix.vocabulary import VOCABULARY

    return VOCABULARY[index]


def test_a_person_answers_ticks_in_human_mode_and_watchers_see_who_holds_the_controls(open_page, live):
    server, _ = live
    operator, watcher = open_page(), open_page()
    _start(operator, "human", every="1", timeout="60", max_steps="12")
    operator.wait_for_selector("#waiting:not([hidden])", timeout=60_000)
    episode = operator.evaluate("location.hash")
    watcher.goto(f"{server.url}/console{episode}")
    watcher.wait_for_selector("#waiting:not([hidden])", timeout=30_000)
    operator.fill("#operator-name", "Hopper")
    operator.click("#take")
    watcher.wait_for_selector("#holder:has-text('Hopper holds the controls')")
    assert watcher.is_disabled("#accept")  # a watcher cannot act
    operator.evaluate("document.activeElement.blur()")

    def when_waiting(tick: int, *keys: str) -> None:
        operator.wait_for_selector(f"#waiting[data-tick='{tick}']:not([hidden])", timeout=30_000)
        operator.wait_for_function("!document.getElementById('accept').disabled")
        for key in keys:
            operator.keyboard.press(key)

    when_waiting(0, "y")  # accept
    when_waiting(1, "r")  # reject
    when_waiting(2, "x", "Enter")  # override: the slight adjustment
    operator.wait_for_selector("#outcome:has-text('done')", timeout=60_000)
    watcher.wait_for_selector("#outcome:has-text('done')", timeout=30_000)
    rows = watcher.locator("#ticks tr.human")
    assert rows.count() == 3 and "Hopper, override" in rows.nth(0).text_content()


def test_the_review_shows_the_evaluation_table_as_a_picture_with_its_markdown(open_page, live):
    _, run_dir = live
    _write_results(run_dir / "tables")
    page = open_page()
    page.click("#tab-review")
    page.wait_for_function("(img => img && img.complete && img.naturalWidth > 100)"
                           "(document.querySelector('#results figure.table img'))", timeout=30_000)
    figure = page.locator("#results figure.table")
    assert figure.get_attribute("data-path") == "tables/table.png"
    assert "| Method | Lift | Mean |" in figure.locator("pre").text_content()
    assert "evaluation table" in figure.locator("img").get_attribute("alt")


def test_the_page_catches_up_with_every_tick_once_after_a_dropped_connection(open_page, live):
    import httpx

    server, _ = live
    page = open_page()
    _start(page, "motion", seed="77", max_steps="240")
    _wait_for_ticks(page, "Number(document.getElementById('tick-number').textContent) >= 2")
    episode = int(page.evaluate("location.hash").split("=")[1])
    auth = {"Authorization": f"Bearer {TOKEN}"}

    def server_ticks() -> int:
        return httpx.get(f"{server.url}/v1/episodes/{episode}", headers=auth).json()["tick_count"]

    page.context.set_offline(True)  # the network goes (a reconnect fails) ...
    server.drop_connections()  # ... and the open stream with it
    page.wait_for_function("ui.drops > 0", timeout=15_000)
    seen_offline = page.evaluate("ui.ticks.length")
    wait_until(lambda: server_ticks() >= seen_offline + 3, 60, "ticks while the page is offline")
    page.context.set_offline(False)  # the browser's own retry resumes after the last tick seen (Last-Event-ID)
    _wait_for_ticks(page, f"ui.ticks.length > {seen_offline + 2}")
    # A stream the browser gave up on: the page opens a new one, which starts from tick 0.
    page.evaluate("ui.source.close(); ui.source.dispatchEvent(new Event('error'))")
    page.wait_for_function("ui.streams === 2", timeout=15_000)
    page.wait_for_selector("#outcome:has-text('done')", timeout=120_000)
    total = server_ticks()
    assert total > seen_offline + 2
    shown = page.evaluate("ui.ticks.map((t) => t.tick)")
    assert shown == list(range(total))  # every tick, none twice, in order
    rows = page.evaluate("[...document.querySelectorAll('#ticks tbody tr')].map((r) => Number(r.cells[0].textContent))")
    assert rows == list(range(total))[::-1]
    assert page.evaluate("ui.drops") >= 2
