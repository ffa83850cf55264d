"""What the servers cost: the HTTP loop's wall time per tick beside the in-process loop's, and
the orchestrator's control endpoint per control step, in one run.

    .venv/bin/python benchmarks/loop_overhead.py --policy cache/demo/policy_cpu_Stack_D0_200demos_6000steps \\
        --mpm cache/demo/mpm_cpu_Stack_D0_200demos_every_step/model --mcm cache/views/mcm_wrist80_turn2all/model \\
        --task Stack_D0 --seeds 2 --max-steps 120 --control-steps 60

1. The loop both ways (`orchestrator.rollout.run_episode`, the stepped clock). In process: the
   parts of orchestrator/local.py (TaskEnv, PolicyRunner, the MPM and MCM checkpoints, torch at
   `--threads`, 1 by default as every server runs). Over HTTP: the simulator, policy, MPM and MCM
   servers as local processes (`phoenix.launcher.ServiceProcess`, free ports) and the Remote*
   parts of orchestrator/remote.py, built as orchestrator/episodes.py builds them (a simulator
   session per episode seeded like the in-process environment, one policy session, the MPM
   held by `HoldLast`). Same seeds, same samplers (the policy's noise seeded per tick by
   `policy_seed`), MPM and MCM scored decoding (the servers' default, asked for in process), the
   MCM's failure threshold 0.5 both ways. Seeds run alternately (in process then HTTP, then HTTP
   then in process) so a drift in the machine's load hits both ways alike. Both ways write a
   correction log with frames (as `phoenix eval policy` and `phoenix eval table` do), timed on
   its own. A warm-up episode of `--warmup-steps` runs first each way, not counted.
   `--speculate both` (the default, with an MCM) runs every seed both ways twice: serial, and
   speculative (`orchestrator.rollout.Speculation`: the policy is asked for the proposal's chunk
   while the MCM checks it), and prints both ratios and speculative over serial in process.

   Tick time: from the end of one tick (its log row written) to the end of the next; the first
   tick from its MPM call. Per part, the loop's own `Tick.latency`; over HTTP also the client
   call's round trip and the server's `server_ms` from the response (the clients are wrapped in
   this file, nothing is added to the services), so each part splits into server | wire (round
   trip minus `server_ms`: HTTP, JSON, pydantic) | adapter (the part minus its call: decoding the
   simulator's PNGs into arrays). `server_ms` itself includes the servers' own PNG encoding and
   decoding; the PNG line estimates it from an encode and a decode of one of the task's frames timed
   here.

2. The control endpoint: `phoenix serve orchestrator` against the same four servers, one control
   session driven by `examples/robot_client.py`'s `drive` (the simulator's own HTTP API as the
   robot) for `--control-steps` control calls; the client-observed time of each call and what
   the answer reports (`server_ms`, `latency_ms` per server). Method `phoenix` with `--mcm`,
   else `motion`. Target: p50 under 150 ms per control step.

The load average is printed at the start and the end: this is a shared 2-core machine, and
every figure is only as good as the load it ran under.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

PARTS = ("instructor", "corrector", "actor", "env")
NAMES = {"instructor": "mpm", "corrector": "mcm", "actor": "policy", "env": "simulator"}
AGENTVIEW = "agentview"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", type=Path, required=True, help="policy checkpoint directory")
    parser.add_argument("--mpm", type=Path, required=True, help="MPM model directory")
    parser.add_argument("--mcm", type=Path, default=None, help="MCM model directory (Phoenix: MPM + MCM)")
    parser.add_argument("--task", default="Stack_D0")
    parser.add_argument("--seeds", type=int, default=2, help="episodes each way, from --seed on")
    parser.add_argument("--seed", type=int, default=100_000, help="first seed")
    parser.add_argument("--max-steps", type=int, default=120, help="cut every episode here")
    parser.add_argument("--control-steps", type=int, default=60, help="control calls to the orchestrator (0: skip)")
    parser.add_argument("--warmup-steps", type=int, default=8, help="a warm-up episode each way, not counted (0: none)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads in process (the servers run 1)")
    parser.add_argument("--start-timeout", type=float, default=600.0, help="seconds for a server to become healthy")
    parser.add_argument("--speculate", choices=("off", "on", "both"), default="both",
                        help="ask the policy for the proposal's chunk while the MCM checks it (both: each seed runs "
                             "serial and speculative, both ways)")
    parser.add_argument("--out", type=Path, default=None, help="keep the logs and server logs here (default: a temp dir)")
    args = parser.parse_args(argv)
    for name in ("seeds", "max_steps", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    for name in ("control_steps", "warmup_steps"):
        if getattr(args, name) < 0:
            parser.error(f"--{name.replace('_', '-')} must be 0 or more, got {getattr(args, name)}")
    for name in ("policy", "mpm", "mcm"):
        path = getattr(args, name)
        if path is not None and not path.is_dir():
            parser.error(f"--{name}: {path} is not a directory")
    return args


# -- measuring ---------------------------------------------------------------------------------
def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def mean(values: list[float]) -> float:
    return statistics.fmean(values) if values else float("nan")


class Calls:
    """Per-call records of the wrapped clients for the tick in flight: part -> [(round trip ms, server_ms)]."""

    def __init__(self) -> None:
        self.current: dict[str, list[tuple[float, float]]] = {}

    def add(self, part: str, start: float, server_ms: float) -> None:
        self.current.setdefault(part, []).append(((time.perf_counter() - start) * 1e3, float(server_ms)))

    def take(self) -> dict[str, list[tuple[float, float]]]:
        taken, self.current = self.current, {}
        return taken


def timed_client(base: type, method: str, part: str, calls: Calls) -> type:
    """A subclass of a service client whose `method` records each call's round trip and `server_ms` as `part`."""

    def timed(self, *a, **k):
        t = time.perf_counter()
        r = getattr(base, method)(self, *a, **k)
        calls.add(part, t, r.server_ms)
        return r

    return type(f"Timed{base.__name__}", (base,), {method: timed})


def timed_clients(calls: Calls):
    """Subclasses of the four service clients that record every call's round trip and `server_ms`."""
    from services.mcm.client import MCMClient
    from services.mpm.client import MPMClient
    from services.policy.client import PolicyClient
    from services.simulator.client import SimulatorClient

    return (timed_client(SimulatorClient, "step", "env", calls), timed_client(PolicyClient, "act", "actor", calls),
            timed_client(MPMClient, "motion", "instructor", calls), timed_client(MCMClient, "correct", "corrector", calls))


class TimedLog:
    """A CorrectionLog whose frame and row writes are timed (what TickLogger calls)."""

    def __init__(self, log) -> None:
        self._log, self.ms = log, 0.0

    def save_frame(self, *a, **k):
        t = time.perf_counter()
        try:
            return self._log.save_frame(*a, **k)
        finally:
            self.ms += (time.perf_counter() - t) * 1e3

    def log_tick(self, *a, **k):
        t = time.perf_counter()
        try:
            return self._log.log_tick(*a, **k)
        finally:
            self.ms += (time.perf_counter() - t) * 1e3

    def take(self) -> float:
        ms, self.ms = self.ms, 0.0
        return ms

    def __getattr__(self, name):
        return getattr(self._log, name)


class Marked:
    """The instructor, noting when the episode's first tick began."""

    def __init__(self, inner) -> None:
        self.inner, self.first = inner, None

    def next_instruction(self, env, frame) -> int:
        if self.first is None:
            self.first = time.perf_counter()
        return self.inner.next_instruction(env, frame)

    def close(self) -> None:
        self.inner.close()


@dataclass
class TickTimes:
    wall: float
    parts: dict[str, float]  # the loop's Tick.latency
    log: float
    calls: dict[str, list[tuple[float, float]]] = field(default_factory=dict)  # HTTP only
    frames: int = 0  # frames the chunk's steps returned


@dataclass
class Run:
    seed: int
    proposals: list[int]
    decided: list[int]
    steps: int
    success: bool
    reason: str
    ticks: list[TickTimes]
    corrector_errors: int = 0
    failures: int = 0


def run_measured(env, instructor, actor, corrector, task: str, seed: int, max_steps: int, log, run_id: int,
                 method: str, calls: Calls | None, speculate: bool = False) -> Run:
    """One episode through `run_episode`, each tick logged (with its frame) and timed."""
    from orchestrator.correction_log import TickLogger
    from orchestrator.rollout import run_episode

    timed_log = TimedLog(log)
    episode_id = log.start_episode(run_id, task, seed, method)
    logger = TickLogger(timed_log, episode_id, AGENTVIEW, frames=True, decided_by="mcm")
    marked = Marked(instructor)
    times: list[TickTimes] = []
    last = [None]

    def on_tick(tick) -> None:
        logger(tick)
        now = time.perf_counter()
        start = last[0] if last[0] is not None else marked.first
        last[0] = now
        times.append(TickTimes(wall=(now - start) * 1e3, parts=dict(tick.latency), log=timed_log.take(),
                               calls=calls.take() if calls is not None else {}))

    if calls is not None:
        calls.take()  # the reset's records, if any
    episode = run_episode(env, marked, actor, seed, corrector=corrector, max_steps=max_steps, on_tick=on_tick,
                          speculate=speculate)
    log.end_episode(episode_id, episode.success, episode.steps, episode.reason)
    for i, t in enumerate(episode.ticks):
        nxt = episode.ticks[i + 1].step if i + 1 < len(episode.ticks) else episode.steps
        times[i].frames = nxt - t.step
    errors = sum(1 for t in episode.ticks if t.correction is not None and t.correction.error)
    failures = sum(1 for t in episode.ticks if t.correction is not None and t.correction.failure)
    return Run(seed, [t.proposal for t in episode.ticks], episode.instructions, episode.steps, episode.success,
               episode.reason, times, errors, failures)


# -- the two loops -------------------------------------------------------------------------------
class InProcess:
    def __init__(self, args) -> None:
        import torch

        from orchestrator.local import (
            LocalPolicyActor,
            MCMCorrector,
            MPMInstructor,
            checkpoint_camera,
        )
        from services.policy.inference import PolicyRunner

        torch.set_num_threads(args.threads)
        self.args = args
        self.runner = PolicyRunner.from_checkpoint(args.policy)
        self.camera = self.runner.config.image_key.removesuffix("_image")
        self.mpm_camera = checkpoint_camera(args.mpm)
        self.mcm_camera = checkpoint_camera(args.mcm) if args.mcm is not None else self.camera
        self.cameras = tuple(dict.fromkeys((self.camera, self.mpm_camera, self.mcm_camera)))
        self.actor = LocalPolicyActor(self.runner)
        self._MPM, self._MCM = MPMInstructor, MCMCorrector
        self.mpm = self.mcm = None

    def episode(self, seed: int, max_steps: int, log, run_id: int, speculate: bool = False) -> Run:
        from orchestrator.local import LocalEnvironment

        # Built from the episode's seed, as the simulator builds a session (robosuite draws some
        # object sizes when the model is built).
        env = LocalEnvironment(self.args.task, cameras=self.cameras, image_size=self.runner.config.image_size, seed=seed)
        try:
            if self.mpm is None:  # the task text comes from the environment
                self.mpm = self._MPM(self.args.mpm, env.task_text, self.mpm_camera, "scored")
                if self.args.mcm is not None:
                    self.mcm = self._MCM(self.args.mcm, env.task_text, self.mcm_camera, "scored", 0.5)
            return run_measured(env, self.mpm, self.actor, self.mcm, self.args.task, seed, max_steps, log, run_id,
                                "inproc", None, speculate)
        finally:
            env.close()


class OverHTTP:
    def __init__(self, args, urls: dict[str, str]) -> None:
        from orchestrator.remote import (
            RemoteMCMCorrector,
            RemoteMPMInstructor,
            RemotePolicyActor,
            served_camera,
        )
        from orchestrator.rollout import HoldLast

        self.args, self.calls = args, Calls()
        Sim, Policy, MPM, MCM = timed_clients(self.calls)
        self.sim, self.policy, self.mpm = Sim(urls["simulator"]), Policy(urls["policy"]), MPM(urls["mpm"])
        self.mcm = MCM(urls["mcm"]) if "mcm" in urls else None
        self.image_size = self.policy.info()["details"]["image_size"]
        self.actor = RemotePolicyActor(self.policy)
        self.mpm_camera = served_camera(self.mpm)
        self.mcm_camera = served_camera(self.mcm) if self.mcm is not None else AGENTVIEW
        self.cameras = tuple(dict.fromkeys((AGENTVIEW, self.mpm_camera, self.mcm_camera)))
        self._parts = (RemoteMPMInstructor, RemoteMCMCorrector, HoldLast)

    def episode(self, seed: int, max_steps: int, log, run_id: int, speculate: bool = False) -> Run:
        from orchestrator.remote import RemoteEnvironment

        RemoteMPMInstructor, RemoteMCMCorrector, HoldLast = self._parts
        env = RemoteEnvironment(self.sim, self.args.task, cameras=self.cameras, image_size=self.image_size, seed=seed,
                                image_history=self.actor.history_length)
        try:  # as orchestrator/episodes.py's run_logged_episode builds them
            instructor = HoldLast(RemoteMPMInstructor(self.mpm, env.task_text, self.mpm_camera))
            corrector = RemoteMCMCorrector(self.mcm, env.task_text, self.mcm_camera) if self.mcm is not None else None
            return run_measured(env, instructor, self.actor, corrector, self.args.task, seed, max_steps, log, run_id,
                                "http", self.calls, speculate)
        finally:
            env.close()

    def close(self) -> None:
        self.actor.close()
        for c in (self.sim, self.policy, self.mpm, self.mcm):
            if c is not None:
                c.close()


def start_servers(args, logs: Path) -> dict[str, object]:
    """The four servers, started side by side (each healthy on return)."""
    from phoenix.launcher import ServiceProcess

    plan = {"simulator": ["serve", "simulator", "--max-sessions", "4"],
            "policy": ["serve", "policy", "--checkpoint", str(args.policy)],
            "mpm": ["serve", "mpm", "--checkpoint", str(args.mpm)]}
    if args.mcm is not None:
        plan["mcm"] = ["serve", "mcm", "--checkpoint", str(args.mcm)]
    with ThreadPoolExecutor(len(plan)) as pool:
        futures = {name: pool.submit(ServiceProcess, cmd, timeout_s=args.start_timeout, log_path=logs / f"{name}.log")
                   for name, cmd in plan.items()}
        started, error = {}, None
        for name, f in futures.items():
            try:
                started[name] = f.result()
            except (RuntimeError, OSError) as exc:  # stop the others, then say which one
                error = error or RuntimeError(f"{name}: {exc}")
    if error is not None:
        for p in started.values():
            p.stop()
        raise error
    return started


# -- PNG cost, for the breakdown -----------------------------------------------------------------
def png_costs(image: np.ndarray, reps: int = 40) -> tuple[float, float]:
    """ms to encode and to decode one frame as the simulator's wire does (base64 PNG)."""
    from phoenix.imaging import decode_image, encode_png
    from services.simulator.server import WIRE_PNG_LEVEL

    data = encode_png(image, WIRE_PNG_LEVEL)
    t = time.perf_counter()
    for _ in range(reps):
        encode_png(image, WIRE_PNG_LEVEL)
    enc = (time.perf_counter() - t) * 1e3 / reps
    t = time.perf_counter()
    for _ in range(reps):
        decode_image(data)
    dec = (time.perf_counter() - t) * 1e3 / reps
    return enc, dec


# -- the control endpoint --------------------------------------------------------------------------
def control_benchmark(args, urls: dict[str, str], logs: Path, mcm_camera: str, speculate: bool = False,
                      steps: int | None = None) -> dict:
    """`steps` control calls (default `--control-steps`) to a fresh orchestrator."""
    steps = steps or args.control_steps
    import importlib.util

    from orchestrator.client import OrchestratorClient
    from phoenix.launcher import ServiceProcess

    spec = importlib.util.spec_from_file_location("robot_client", ROOT / "examples" / "robot_client.py")
    robot_client = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(robot_client)
    observed: list[float] = []

    class TimedOrchestrator(OrchestratorClient):
        def control_step(self, *a, **k):
            t = time.perf_counter()
            r = super().control_step(*a, **k)
            observed.append((time.perf_counter() - t) * 1e3)
            return r

    robot_client.OrchestratorClient = TimedOrchestrator  # drive() exactly as the example runs it, timed
    cmd = ["serve", "orchestrator", "--run-dir", str(logs / "orchestrator_run"),
           "--speculate" if speculate else "--no-speculate",
           *(a for n in ("simulator", "policy", "mpm", "mcm") if n in urls for a in (f"--{n}", urls[n]))]
    orch = ServiceProcess(cmd, timeout_s=args.start_timeout, log_path=logs / "orchestrator.log")
    answers = []

    class Enough(Exception):
        pass

    def on_chunk(answer, session_id) -> None:
        answers.append(answer)
        if len(answers) >= steps:
            raise Enough

    method = "phoenix" if "mcm" in urls else "motion"
    try:
        try:
            robot_client.drive(orch.url, urls["simulator"], args.task, steps=10 * steps, method=method,
                               seed=args.seed, on_chunk=on_chunk)
        except Enough:
            pass
    finally:
        orch.stop()
    return {"method": method, "observed": observed, "answers": answers, "mcm_camera": mcm_camera, "speculate": speculate}


# -- printing ----------------------------------------------------------------------------------------
def row(label: str, values: list[str], width: int = 10) -> str:
    return f"  {label:<22}" + "".join(f"{v:>{width}}" for v in values)


def report_loop(local: list[Run], remote: list[Run], enc: float, dec: float, n_cameras: int, mcm: bool,
                history: int) -> float:
    lt = [t for r in local for t in r.ticks]
    ht = [t for r in remote for t in r.ticks]
    lw, hw = [t.wall for t in lt], [t.wall for t in ht]
    lw_nolog, hw_nolog = [t.wall - t.log for t in lt], [t.wall - t.log for t in ht]
    print(f"\n1. loop wall time per tick ({len(lt)} ticks in process, {len(ht)} over HTTP)")
    print(row("", ["mean ms", "p50 ms", "p90 ms"]))
    print(row("in process", [f"{mean(lw):.1f}", f"{pct(lw, 50):.1f}", f"{pct(lw, 90):.1f}"]))
    print(row("HTTP", [f"{mean(hw):.1f}", f"{pct(hw, 50):.1f}", f"{pct(hw, 90):.1f}"]))
    ratio = mean(hw) / mean(lw)
    print(f"  ratio HTTP / in process: mean {ratio:.3f}x, p50 {pct(hw, 50) / pct(lw, 50):.3f}x (target <= 1.10x); "
          f"without the log writes: mean {mean(hw_nolog) / mean(lw_nolog):.3f}x")

    parts = [p for p in PARTS if p != "corrector" or mcm]
    print("\n  per tick, mean ms       in-proc      HTTP    server      wire   adapter  HTTP-inproc")
    total_l = total_h = 0.0
    for p in parts:
        lp = mean([t.parts.get(p, 0.0) for t in lt])
        hp = mean([t.parts.get(p, 0.0) for t in ht])
        server = mean([sum(s for _, s in t.calls.get(p, [])) for t in ht])
        trip = mean([sum(c for c, _ in t.calls.get(p, [])) for t in ht])
        total_l, total_h = total_l + lp, total_h + hp
        print(row(NAMES[p], [f"{lp:.1f}", f"{hp:.1f}", f"{server:.1f}", f"{trip - server:.1f}", f"{hp - trip:.1f}",
                             f"{hp - lp:+.1f}"]))
    ll, hl = mean([t.log for t in lt]), mean([t.log for t in ht])
    print(row("correction log", [f"{ll:.1f}", f"{hl:.1f}", "", "", "", f"{hl - ll:+.1f}"]))
    lo = mean(lw) - total_l - ll
    ho = mean(hw) - total_h - hl
    print(row("rest of the loop", [f"{lo:.1f}", f"{ho:.1f}", "", "", "", f"{ho - lo:+.1f}"]))
    print(row("tick", [f"{mean(lw):.1f}", f"{mean(hw):.1f}", "", "", "", f"{mean(hw) - mean(lw):+.1f}"]))
    # PNG work per tick over HTTP: the simulator encodes the chunk's newest H frames of every
    # camera (the images asked for), this process decodes them; the policy server decodes their
    # agentview, the MPM one frame, the MCM one (of its camera) per call.
    frames = min(history, mean([t.frames for t in ht]))
    mcm_calls = mean([len(t.calls.get("corrector", [])) for t in ht]) if mcm else 0.0
    png = frames * n_cameras * (enc + dec) + frames * dec + dec + mcm_calls * dec
    print(f"  PNG (estimate): {enc:.2f} ms to encode, {dec:.2f} ms to decode an 84x84 frame here; {frames:.1f} frames x "
          f"{n_cameras} camera(s) per tick with images -> ~{png:.1f} ms per tick, inside server_ms and adapter")
    print("  server = the servers' own server_ms (their PNG work included); wire = round trip minus server_ms "
          "(HTTP, JSON, pydantic); adapter = the part minus its call (decoding the returned frames)")
    return ratio


def report_agreement(local: list[Run], remote: list[Run]) -> None:
    print("\n  decisions, per seed (in process vs HTTP):")
    for a, b in zip(local, remote):
        same_d, same_p = a.decided == b.decided, a.proposals == b.proposals
        where = ""
        if not same_d:
            n = next((i for i, (x, y) in enumerate(zip(a.decided, b.decided)) if x != y), min(len(a.decided), len(b.decided)))
            where = f"; first differs at tick {n}"
        print(f"  seed {a.seed}: {len(a.decided)} / {len(b.decided)} ticks, decided {'agree' if same_d else 'DIFFER'}, "
              f"proposals {'agree' if same_p else 'DIFFER'}{where}; steps {a.steps} / {b.steps}, "
              f"success {a.success} / {b.success}, reason {a.reason} / {b.reason}; MCM failures {a.failures} / "
              f"{b.failures}, MCM errors {a.corrector_errors} / {b.corrector_errors}")


def report_control(result: dict) -> None:
    answers, observed = result["answers"], result["observed"]
    served = [a for a in answers if not a.hold]
    flagged = sum(1 for a in served if a.correction is not None and a.correction.failure)
    print(f"\n2. control endpoint, method {result['method']}{', speculative' if result['speculate'] else ''}: "
          f"{len(observed)} control calls, {len(served)} chunks, "
          f"{len(answers) - len(served)} hold(s), {flagged} MCM failure(s) flagged")
    print(row("", ["p50 ms", "p90 ms", "p99 ms", "mean ms"]))

    def line(label: str, values: list[float]) -> None:
        print(row(label, [f"{pct(values, 50):.1f}", f"{pct(values, 90):.1f}", f"{pct(values, 99):.1f}",
                          f"{mean(values):.1f}"]))

    pairs = [(o, a) for o, a in zip(observed, answers) if not a.hold]
    line("client-observed", [o for o, _ in pairs])
    line("orchestrator server_ms", [a.server_ms for _, a in pairs if a.server_ms is not None])
    line("wire (client - server)", [o - a.server_ms for o, a in pairs if a.server_ms is not None])
    for name in ("mpm", "mcm", "policy", "policy_discarded"):
        values = [a.latency_ms[name] for _, a in pairs if name in a.latency_ms]
        if values:
            line(f"  {name} (as called)", values)
    if result["method"] == "phoenix":  # the session names what every step carries (the MCM's own camera too)
        print(f"  the MCM saw {result['mcm_camera']!r}: robot_client sends the cameras the orchestrator's "
              "policy_expects names")
    p50 = pct([o for o, _ in pairs], 50)
    print(f"  p50 {p50:.1f} ms per control step: {'meets' if p50 < 150 else 'misses'} the < 150 ms target")


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    from orchestrator.correction_log import CorrectionLog

    started_at = time.time()
    print(f"loop_overhead: {datetime.now().astimezone().isoformat(timespec='seconds')}, "
          f"commit {_commit()}, {os.cpu_count()} cores, load average {_load()}")
    print(f"  task {args.task}, seeds {args.seed}..{args.seed + args.seeds - 1}, max steps {args.max_steps}, "
          f"MCM {'yes' if args.mcm else 'no'}, torch threads in process {args.threads}, control calls {args.control_steps}, "
          f"speculate {args.speculate}")
    out = args.out or Path(tempfile.mkdtemp(prefix="phoenix-loop-overhead-"))
    out.mkdir(parents=True, exist_ok=True)
    servers = start_servers(args, out)
    urls = {name: p.url for name, p in servers.items()}
    print(f"  servers up after {time.time() - started_at:.0f} s; logs in {out}")
    http = None
    try:
        local = InProcess(args)
        http = OverHTTP(args, urls)
        if local.mcm_camera != http.mcm_camera:
            print(f"  NOTE: MCM camera in process {local.mcm_camera!r}, served {http.mcm_camera!r}")
        print(f"  cameras rendered: {', '.join(local.cameras)} (policy: {local.camera}; MPM: {local.mpm_camera}; MCM: {local.mcm_camera})")
        llog, hlog = CorrectionLog(out / "inproc_log"), CorrectionLog(out / "http_log")
        config = {"benchmark": "loop_overhead", "task": args.task, "seed": args.seed, "max_steps": args.max_steps}
        lrun, hrun = llog.start_run({**config, "way": "in process"}, {}), hlog.start_run({**config, "way": "HTTP"}, urls)
        if args.warmup_steps:
            local.episode(args.seed, args.warmup_steps, llog, lrun)
            http.episode(args.seed, args.warmup_steps, hlog, hrun)
        schedules = {"off": [False], "on": [True], "both": [False, True]}[args.speculate] if args.mcm else [False]
        runs: dict[bool, tuple[list[Run], list[Run]]] = {spec: ([], []) for spec in schedules}
        for i, seed in enumerate(range(args.seed, args.seed + args.seeds)):
            for spec in schedules:
                lruns, hruns = runs[spec]
                if i % 2 == 0:
                    lruns.append(local.episode(seed, args.max_steps, llog, lrun, spec))
                hruns.append(http.episode(seed, args.max_steps, hlog, hrun, spec))
                if i % 2 == 1:  # every other seed HTTP first: a drift in the load hits both ways alike
                    lruns.append(local.episode(seed, args.max_steps, llog, lrun, spec))
                print(f"  seed {seed}{' speculative' if spec else ''}: in process "
                      f"{mean([t.wall for t in lruns[-1].ticks]):.0f} ms/tick, HTTP {mean([t.wall for t in hruns[-1].ticks]):.0f} "
                      f"ms/tick ({len(hruns[-1].ticks)} ticks)", flush=True)
        llog.close()
        hlog.close()
        enc, dec = png_costs(_first_frame(args, local))
        for spec, (lruns, hruns) in runs.items():
            print(f"\n=== {'speculative: the policy asked for the proposal while the MCM checks it' if spec else 'serial'} ===")
            report_loop(lruns, hruns, enc, dec, len(local.cameras), args.mcm is not None, http.actor.history_length)
            report_agreement(lruns, hruns)
        if len(runs) == 2:
            serial_in = [t.wall for r in runs[False][0] for t in r.ticks]
            for label, way in (("in process", 0), ("HTTP", 1)):
                spec = [t.wall for r in runs[True][way] for t in r.ticks]
                print(f"  speculative {label} / serial in process: mean {mean(spec) / mean(serial_in):.3f}x")
            same = all(a.decided == b.decided and a.steps == b.steps for a, b in zip(runs[False][1], runs[True][1]))
            print(f"  serial and speculative HTTP episodes: decisions and steps {'agree' if same else 'DIFFER'}")
        http.close()
        http = None
        if args.control_steps:
            # Each schedule twice, alternating, half the calls each time: a drift in the load hits both alike.
            controls: dict[bool, dict] = {}
            for _ in range(2 if len(schedules) == 2 else 1):
                for spec in schedules:
                    part = control_benchmark(args, urls, out, local.mcm_camera, spec,
                                             max(1, args.control_steps // len(schedules)))
                    if spec in controls:
                        for key in ("observed", "answers"):
                            controls[spec][key] += part[key]
                    else:
                        controls[spec] = part
            for result in controls.values():
                report_control(result)
    finally:
        if http is not None:
            http.close()
        for p in servers.values():
            p.stop()
    print(f"\nload average at the end {_load()}; {time.time() - started_at:.0f} s in all")


def _first_frame(args, local: InProcess) -> np.ndarray:
    """A real frame of the task (its reset) for the PNG timing."""
    from orchestrator.local import LocalEnvironment

    env = LocalEnvironment(args.task, cameras=(local.camera,), image_size=local.runner.config.image_size, seed=args.seed)
    try:
        return env.reset(args.seed).images[local.camera]
    finally:
        env.close()


def _load() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], check=False, cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


if __name__ == "__main__":
    main()
