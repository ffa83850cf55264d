"""The orchestrator as a FastAPI server (`phoenix serve orchestrator`): Algorithm 1 against the
simulator, policy, MPM and MCM servers, and a control endpoint for external robot controllers.
Every tick goes to the correction log of the run directory (one run per server start).

- `POST /v1/episodes` {task, variant?, method, seed, max_steps?, clock?, rate_hz?} -> the episode's
  id; it runs in a background thread, on the `stepped` clock (default) or the `realtime` one at
  `rate_hz` (orchestrator/realtime.py). `GET /v1/episodes`, `GET /v1/episodes/{id}` (state and ticks),
  `GET /v1/episodes/{id}/events` (server-sent events: the ticks so far, then each new one, then
  `end`; `Last-Event-ID` resumes after that tick), `GET /v1/episodes/{id}/frames/{tick}.png`,
  `POST /v1/episodes/{id}/stop` (ends after the current tick, reason "stopped").
- `POST /v1/control/sessions`, `POST /v1/control/sessions/{id}/step`, `POST .../{id}/stop`,
  `DELETE /v1/control/sessions/{id}` (orchestrator/control.py).
- The operator console, `GET /console`, and its routes: take the controls of an episode, pause,
  step, override, accept or reject; review the log (orchestrator/console/). With `?state=true`
  the event stream also sends `event: state` (no id) whenever the console state changes.
- `GET /v1/results`: the pictures under the run directory and each `--results` folder (evaluation
  tables, lifelong curves, any PNG) with the markdown table beside each; `GET /v1/results/{index}`
  or `GET /v1/results/{root}/{path}` serves one (nothing outside those folders).
- `POST /v1/auth/session` {token} -> a session cookie for browsers (with a token configured).
- `GET /healthz`, `GET /v1/info`.

An episode whose simulator or policy fails ends with the reason recorded; the request that
started it has already been answered, so no failure of a server it calls becomes a 500 here.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import FastAPI, Header, Path as PathParam, Query, Request
from fastapi.responses import FileResponse, Response, StreamingResponse

from phoenix import __version__
from phoenix.schemas.common import ErrorResponse
from phoenix.schemas.orchestrator import (ControlSessionRequest, ControlSessionResponse, ControlStepRequest,
                                          ControlStepResponse, EpisodeDetail, EpisodeList, ResultList,
                                          ResultPicture, StartEpisodeRequest, StopResponse)
from phoenix.serving import (BrowserSessions, ServiceError, client_identity, install_auth, install_common, install_health_and_info,
                             token_from_env)
from phoenix.sessions import SessionStore
from orchestrator.console import PAGE_PATHS, PAGE_PREFIXES, install_console
from orchestrator.control import ControlSession
from orchestrator.correction_log import CorrectionLog
from orchestrator.episodes import EpisodeBoard, Servers
from services.mcm.client import MCMClient
from services.mpm.client import MPMClient
from services.policy.client import PolicyClient

MAX_BODY_BYTES = 8 * 1024 * 1024  # a control step carries up to 16 frames
POLL_S = 0.05  # how often an event stream looks for new ticks (a copy of a list: costs the episode nothing)
KEEPALIVE_S = 15.0  # a comment line this often keeps idle proxies from closing a quiet stream
_ERRORS = {404: {"model": ErrorResponse}, 422: {"model": ErrorResponse}, 429: {"model": ErrorResponse},
           503: {"model": ErrorResponse}}
ENV = "PHOENIX_ORCHESTRATOR"


@dataclass(frozen=True)
class OrchestratorServerConfig:
    servers: Servers = field(default_factory=Servers.resolve)
    run_dir: Path = Path("runs/orchestrator")
    host: str = "127.0.0.1"
    port: int = 8000
    max_episodes: int = 2  # running at once: each holds a simulator and a policy session
    max_control_sessions: int = 8
    idle_timeout_s: float = 600.0  # control sessions
    chunk_budget_s: float = 0.5  # a chunk's deadline: its answer's time plus this
    max_held: int = 5  # ticks the last instruction is held while the MPM is away
    keep_episodes: int = 256  # finished episodes kept in memory (the log keeps them all)
    timeout_s: float = 30.0  # per call to a server
    auth_token: str | None = None  # this server's bearer token (servers.api_key is the one it sends)
    insecure: bool = False
    browser_session_s: float = 12 * 3600.0  # how long a console sign-in lasts
    results: tuple[Path, ...] = ()  # folders whose pictures (eval tables, lifelong curves) the review shows
    speculate: bool = True  # ask the policy for the proposal's chunk while the MCM checks it

    @classmethod
    def from_env(cls, **overrides) -> "OrchestratorServerConfig":
        """PHOENIX_ORCHESTRATOR_{HOST, PORT, RUN_DIR, MAX_EPISODES, MAX_CONTROL_SESSIONS, IDLE_TIMEOUT_S,
        CHUNK_BUDGET_S, MAX_HELD, KEEP_EPISODES, TIMEOUT_S, INSECURE, SPECULATE, SERVERS_CONFIG (a JSON file of
        URLs)}; the servers' URLs as `Servers.resolve` reads them (unless `servers` is given); the
        token from the variable that PHOENIX_AUTH_TOKEN_ENV names. `overrides` (flags) win."""
        def env(name: str, default, kind=str):
            value = os.environ.get(f"{ENV}_{name}")
            return kind(value) if value not in (None, "") else default

        servers = overrides.pop("servers", None) or Servers.resolve(env("SERVERS_CONFIG", None, Path))
        values = dict(
            servers=servers,
            run_dir=env("RUN_DIR", cls.run_dir, Path), host=env("HOST", cls.host), port=env("PORT", cls.port, int),
            max_episodes=env("MAX_EPISODES", cls.max_episodes, int),
            max_control_sessions=env("MAX_CONTROL_SESSIONS", cls.max_control_sessions, int),
            idle_timeout_s=env("IDLE_TIMEOUT_S", cls.idle_timeout_s, float),
            chunk_budget_s=env("CHUNK_BUDGET_S", cls.chunk_budget_s, float), max_held=env("MAX_HELD", cls.max_held, int),
            keep_episodes=env("KEEP_EPISODES", cls.keep_episodes, int), timeout_s=env("TIMEOUT_S", cls.timeout_s, float),
            insecure=env("INSECURE", "0") in ("1", "true", "yes"),
            speculate=env("SPECULATE", "1") in ("1", "true", "yes"),
            auth_token=token_from_env(os.environ.get("PHOENIX_AUTH_TOKEN_ENV")),
        )
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)


def _waiting_frame(board: EpisodeBoard, episode_id: int, tick: int) -> bytes | None:
    """The PNG of a tick waiting for a person (its frame is logged only once it runs)."""
    import io

    from PIL import Image

    try:
        image = board.get(episode_id).console.pending_image(tick)
    except ServiceError:
        return None
    if image is None:
        return None
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()


MAX_RESULTS = 500  # pictures listed; a results folder is a handful of tables and curves
MAX_MARKDOWN = 64 * 1024
_RESULT_KINDS = {"table.png": "table", "lifelong.png": "lifelong"}


def _result_pictures(roots: list[Path]) -> list[ResultPicture]:
    """Every PNG under the roots (the run directory's own tick frames left out), newest first."""
    found: list[tuple[float, int, str, Path]] = []
    for root_index, root in enumerate(roots):
        if not root.is_dir():
            continue
        base = root.resolve()
        for file in root.rglob("*.png"):
            rel = file.relative_to(root)
            if root_index == 0 and rel.parts[0] == "frames":
                continue
            try:
                if not file.is_file() or not file.resolve().is_relative_to(base):
                    continue  # a link that leads outside the folder
                found.append((file.stat().st_mtime, root_index, rel.as_posix(), file))
            except OSError:
                continue
    found.sort(key=lambda f: (-f[0], f[1], f[2]))
    pictures = []
    for index, (modified, root_index, rel, file) in enumerate(found[:MAX_RESULTS]):
        markdown = file.with_suffix(".md")
        text = None
        if markdown.is_file() and markdown.resolve().is_relative_to(roots[root_index].resolve()):
            with contextlib.suppress(OSError, UnicodeDecodeError):
                text = markdown.read_bytes()[:MAX_MARKDOWN].decode("utf-8")
        pictures.append(ResultPicture(index=index, root=root_index, path=rel, kind=_RESULT_KINDS.get(file.name, "other"),
                                      modified=modified, url=f"/v1/results/{index}", markdown=text))
    return pictures


def _result_file(roots: list[Path], ref: str) -> Path:
    """The file that `ref` (a listing index, or ROOT/PATH) names, never one outside its folder."""
    if ref.isdigit():
        pictures = _result_pictures(roots)
        if int(ref) >= len(pictures):
            raise ServiceError(404, "index", f"no result {ref}: GET /v1/results lists {len(pictures)}")
        picture = pictures[int(ref)]
        root_text, rel = str(picture.root), picture.path
    else:
        root_text, _, rel = ref.partition("/")
    if not root_text.isdigit() or int(root_text) >= len(roots):
        raise ServiceError(422, "root", f"a folder number below {len(roots)} (0 the run directory), got {root_text[:40]!r}")
    root = roots[int(root_text)].resolve()
    parts = Path(rel).parts
    if not rel or rel.startswith("/") or "\\" in rel or ".." in parts:
        raise ServiceError(422, "path", "a path inside the results folder (no '..', not absolute)")
    file = (root / rel).resolve()
    if not file.is_relative_to(root):
        raise ServiceError(422, "path", "that path leads outside the results folder")
    if file.suffix not in (".png", ".md"):
        raise ServiceError(422, "path", "only the pictures (.png) and their tables (.md) are served")
    if int(root_text) == 0 and file.relative_to(root).parts[:1] == ("frames",):
        raise ServiceError(404, "path", "tick frames are served by /v1/episodes/{id}/frames/{tick}.png")
    if not file.is_file():
        raise ServiceError(404, "path", f"no file {rel[:200]!r} in results folder {root_text}")
    return file


def _sse(event: str, data: str, event_id: int) -> str:
    return f"id: {event_id}\nevent: {event}\ndata: {data}\n\n"


def create_app(config: OrchestratorServerConfig | None = None) -> FastAPI:
    config = config or OrchestratorServerConfig.from_env()
    servers = config.servers
    log = CorrectionLog(config.run_dir)
    log_lock = threading.Lock()  # one SQLite connection, written by every episode thread and control step
    infos = servers.infos()
    run_id = log.start_run({"server": "orchestrator", "max_episodes": config.max_episodes,
                            "chunk_budget_s": config.chunk_budget_s, "max_held": config.max_held,
                            "speculate": config.speculate},
                           servers.run_row(infos))
    # What a robot must send: the camera and frame size the policy was trained on, and for
    # `phoenix` the camera the MCM learned from (a wrist MCM needs the wrist frames too).
    def details(name: str) -> dict:
        return infos.get(name, {}).get("info", {}).get("details", {})

    policy_details = details("policy")
    expects = {k: policy_details[k] for k in ("camera", "image_size", "chunk") if k in policy_details}
    if servers.mcm:
        expects["mcm_camera"] = details("mcm").get("camera", "agentview")
    if servers.mpm:  # an MPM may look through another camera than the policy (data mpm --camera)
        expects["mpm_camera"] = details("mpm").get("camera", "agentview")
    board = EpisodeBoard(servers, log, log_lock, run_id, max_running=config.max_episodes, keep=config.keep_episodes,
                         max_held=config.max_held, speculate=config.speculate)
    controls: SessionStore[ControlSession] = SessionStore(config.max_control_sessions, config.idle_timeout_s,
                                                          kind="control session")
    key, timeout = servers.api_key, config.timeout_s
    policy = PolicyClient(servers.policy, timeout, api_key=key)  # httpx clients are thread-safe: shared by sessions
    mpm = MPMClient(servers.mpm, timeout, api_key=key) if servers.mpm else None
    mcm = MCMClient(servers.mcm, timeout, api_key=key) if servers.mcm else None

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI):
        yield
        # Shutdown (Ctrl-C): running episodes end after their current tick with everything written.
        await asyncio.to_thread(board.close)
        controls.close_all()
        for client in (policy, mpm, mcm):
            if client is not None:
                client.close()
        log.close()

    app = FastAPI(title="Phoenix orchestrator", version=__version__, lifespan=lifespan)
    app.state.board, app.state.controls, app.state.log = board, controls, log
    install_common(app, max_body_bytes=MAX_BODY_BYTES)
    install_auth(app, config.auth_token, browser_sessions=BrowserSessions(config.browser_session_s),
                 open_paths=PAGE_PATHS, open_prefixes=PAGE_PREFIXES)
    install_health_and_info(app, "orchestrator", lambda: {
        "servers": servers.urls(), "run_dir": str(config.run_dir), "run_id": run_id,
        "episodes_running": sum(e.reason is None for e in board.list()), "max_episodes": config.max_episodes,
        "control_sessions": len(controls), "max_control_sessions": config.max_control_sessions,
        "chunk_budget_s": config.chunk_budget_s, "policy_expects": expects,
    })

    # -- episodes -------------------------------------------------------------------------------
    @app.post("/v1/episodes", response_model=EpisodeDetail, status_code=201, responses=_ERRORS)
    def start_episode(req: StartEpisodeRequest) -> EpisodeDetail:
        if req.method in ("motion", "phoenix", "human") and servers.mpm is None:
            raise ServiceError(422, "method", f"{req.method} needs an MPM server; this orchestrator has none configured")
        if req.method == "phoenix" and servers.mcm is None:
            raise ServiceError(422, "method", "phoenix needs an MCM server; this orchestrator has none configured")
        if req.method == "human" and servers.mcm is None and req.human_every == 0:
            raise ServiceError(422, "human_every", "without an MCM to flag ticks, human needs human_every >= 1")
        return board.start(req).detail()

    @app.get("/v1/episodes", response_model=EpisodeList)
    def list_episodes() -> EpisodeList:
        return EpisodeList(episodes=[e.summary() for e in board.list()])

    @app.get("/v1/episodes/{episode_id}", response_model=EpisodeDetail, responses=_ERRORS)
    def get_episode(episode_id: int) -> EpisodeDetail:
        return board.get(episode_id).detail()

    @app.post("/v1/episodes/{episode_id}/stop", response_model=StopResponse, responses=_ERRORS)
    def stop_episode(episode_id: int) -> StopResponse:
        episode = board.get(episode_id)
        episode.stop.set()
        episode.console.wake()  # a tick waiting for a person ends now
        summary = episode.summary()
        return StopResponse(id=str(episode_id), state="stopping" if summary.state == "running" else summary.state)

    @app.get("/v1/episodes/{episode_id}/events", responses={**_ERRORS, 200: {"content": {"text/event-stream": {}}}})
    async def episode_events(episode_id: int, request: Request,
                             last_event_id: str | None = Header(None, description="resume after this tick"),
                             state: bool = Query(False, description="also send `event: state` (the console state, "
                                                                    "no id) on every change")):
        episode = board.get(episode_id)
        first = 0
        if last_event_id is not None:
            if not last_event_id.strip().lstrip("-").isdigit():
                raise ServiceError(422, "last-event-id", f"a tick number, got {last_event_id[:40]!r}")
            first = max(0, int(last_event_id) + 1)

        async def stream():
            nonlocal first
            quiet_since = time.monotonic()
            version = -1
            while True:
                events, end = episode.since(first)
                for e in events:
                    yield _sse("tick", e.model_dump_json(), e.tick)
                    first = e.tick + 1
                if state and episode.console.version != version and end is None:  # after the ticks it follows
                    snapshot = episode.console.state()
                    version = snapshot.version
                    yield f"event: state\ndata: {snapshot.model_dump_json()}\n\n"
                if end is not None:
                    yield _sse("end", end.model_dump_json(), first)
                    return
                if events:
                    quiet_since = time.monotonic()
                elif time.monotonic() - quiet_since > KEEPALIVE_S:
                    yield ": keepalive\n\n"
                    quiet_since = time.monotonic()
                if await request.is_disconnected():
                    return
                await asyncio.sleep(POLL_S)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    @app.get("/v1/episodes/{episode_id}/frames/{tick}.png", response_class=FileResponse,
             responses={**_ERRORS, 200: {"content": {"image/png": {}}}})
    def episode_frame(episode_id: int, tick: int = PathParam(ge=0)) -> Response:
        # From the log, so control sessions' frames (their log episode id) are served the same way.
        with log_lock:
            row = log.db.execute("SELECT frame FROM ticks WHERE episode_id=? AND tick=?", (episode_id, tick)).fetchone()
        if row is None:
            waiting = _waiting_frame(board, episode_id, tick)
            if waiting is not None:
                return Response(waiting, media_type="image/png", headers={"Cache-Control": "no-store"})
            raise ServiceError(404, "tick", f"episode {episode_id} has no tick {tick} in this server's log")
        if row[0] is None:
            raise ServiceError(404, "tick", f"tick {tick} of episode {episode_id} was logged without a frame")
        return FileResponse(config.run_dir / row[0], media_type="image/png")

    # -- review: result pictures ------------------------------------------------------------------
    result_roots = [config.run_dir, *config.results]

    @app.get("/v1/results", response_model=ResultList)
    def list_results() -> ResultList:
        return ResultList(roots=[str(r) for r in result_roots], results=_result_pictures(result_roots))

    @app.get("/v1/results/{ref:path}", response_class=FileResponse,
             responses={**_ERRORS, 200: {"content": {"image/png": {}, "text/markdown": {}}}})
    def result_file(ref: str) -> Response:
        file = _result_file(result_roots, ref)
        media = "image/png" if file.suffix == ".png" else "text/markdown; charset=utf-8"
        return FileResponse(file, media_type=media, headers={"Cache-Control": "no-cache"})

    methods = (["phoenix"] if servers.mpm and servers.mcm else []) + (["motion", "human"] if servers.mpm else []) + ["oracle"]
    install_console(app, board, log, log_lock, methods)

    # -- control sessions for external robot controllers ---------------------------------------
    @app.post("/v1/control/sessions", response_model=ControlSessionResponse, status_code=201, responses=_ERRORS)
    def create_control_session(req: ControlSessionRequest, request: Request) -> ControlSessionResponse:
        if mpm is None:
            raise ServiceError(422, "method", "control needs an MPM server; this orchestrator has none configured")
        if req.method == "phoenix" and mcm is None:
            raise ServiceError(422, "method", "phoenix needs an MCM server; this orchestrator has none configured")
        session_id, session = controls.create(lambda: ControlSession(
            req, policy, mpm, mcm, log, log_lock, run_id, chunk_budget_s=config.chunk_budget_s, max_held=config.max_held,
            mcm_camera=expects.get("mcm_camera"), mpm_camera=expects.get("mpm_camera"),
            policy_camera=expects.get("camera"), speculate=config.speculate), client_identity(request))
        return session.describe(session_id)

    @app.post("/v1/control/sessions/{session_id}/step", response_model=ControlStepResponse, responses=_ERRORS)
    def control_step(session_id: str, req: ControlStepRequest) -> ControlStepResponse:
        with controls.use(session_id) as session:
            return session.step(req.observations)

    @app.post("/v1/control/sessions/{session_id}/stop", response_model=StopResponse, responses=_ERRORS)
    def stop_control_session(session_id: str) -> StopResponse:
        controls.get(session_id).stop()
        return StopResponse(id=session_id, state="stopped")

    @app.delete("/v1/control/sessions/{session_id}", response_model=StopResponse, responses=_ERRORS)
    def delete_control_session(session_id: str) -> StopResponse:
        controls.delete(session_id)
        return StopResponse(id=session_id, state="deleted")

    return app
