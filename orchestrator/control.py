"""Control sessions: an external robot controller sends its own observations and gets action
chunks (`POST /v1/control/sessions/{id}/step`), the orchestrator asking the MPM, the MCM
(method `phoenix`) and the policy, as the loop does for the simulator.

A real arm needs guards the simulator does not: every chunk is clipped to the session's per-step
limit and workspace box before it leaves (the end effector's path predicted from the last
observed `eef_pos` and the controller's metres per action unit), carries a deadline after which
the robot must hold rather than run stale actions, and a stopped session answers every later
step with `hold`. Each step is a tick of the correction log (method "control"); the chunk as
the policy made it and as sent, and whether clipping changed it, go to the `control_chunks`
table beside the log's own.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np

from orchestrator.correction_log import CorrectionLog, TickLogger
from orchestrator.remote import PolicyRefused, RemoteMCMCorrector, RemoteMPMInstructor, RemotePolicyActor
from orchestrator.rollout import EpisodeAborted, Frame, HoldLast, Speculation, Tick, decide, policy_seed
from phoenix.client import ServiceClientError
from phoenix.imaging import ImageDecodeError, decode_image
from phoenix.schemas.common import MatchedInstruction
from phoenix.schemas.observation import Observation
from phoenix.schemas.orchestrator import (ControlSessionRequest, ControlSessionResponse, ControlStepResponse,
                                          CorrectionInfo, Workspace)
from phoenix.serving import ServiceError
from phoenix.timing import elapsed_ms
from services.mcm.client import MCMClient
from services.mpm.client import MPMClient
from services.policy.client import PolicyClient

EPS = 1e-9


def limit_chunk(actions: np.ndarray, eef_pos, workspace: Workspace | None, max_delta: float | None,
                position_scale_m: float) -> tuple[np.ndarray, bool]:
    """(chunk, 7) actions clipped to [-1, 1], to `max_delta` on the six arm components, and so
    that the predicted end-effector position stays inside `workspace`; and whether any changed.
    The gripper (last component) is only kept in [-1, 1]."""
    out = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
    limit = 1.0 if max_delta is None else max_delta
    out[:, :6] = np.clip(out[:, :6], -limit, limit)
    if workspace is not None:
        lo, hi = np.asarray(workspace.min), np.asarray(workspace.max)
        position = np.asarray(eef_pos, dtype=np.float64)
        for action in out:
            target = np.clip(position + action[:3] * position_scale_m, lo, hi)
            # Outside the box already, the way back in is itself bounded by the per-step limit.
            action[:3] = np.clip((target - position) / position_scale_m, -limit, limit)
            position = position + action[:3] * position_scale_m
    return out, bool(np.any(np.abs(out - np.asarray(actions, dtype=np.float64)) > EPS))


class ControlSession:
    """One robot's session: a policy-server session (its frame history), the MPM (its last
    instruction held while it is briefly away) and, for `phoenix`, the MCM. Steps run one at a
    time: the policy's history must receive the frames in order."""

    def __init__(self, spec: ControlSessionRequest, policy: PolicyClient, mpm: MPMClient, mcm: MCMClient | None,
                 log: CorrectionLog, log_lock: threading.Lock, run_id: int, *, chunk_budget_s: float,
                 max_held: int = 5, mcm_camera: str | None = None, mpm_camera: str | None = None,
                 policy_camera: str | None = None, speculate: bool = True) -> None:
        """`mpm_camera` / `mcm_camera`: the cameras the served MPM and MCM learned from (their
        servers' /v1/info; the request's `camera` overrides the MPM's; None: agentview, and the
        MPM's for the MCM); `policy_camera`: the policy's, which its server reads from the same
        observations. Every step's newest frame must carry them all.
        `speculate`: the policy is asked for the proposal's chunk while the MCM checks it (as
        `orchestrator.rollout.Speculation` does in the episode loop)."""
        self.spec, self.log, self.log_lock = spec, log, log_lock
        self.chunk_budget_s = chunk_budget_s
        self.camera = spec.camera or mpm_camera or "agentview"  # the MPM's, and the one the log keeps
        self.instructor = HoldLast(RemoteMPMInstructor(mpm, spec.task, self.camera), max_held)
        self.corrector = None
        if spec.method == "phoenix" and mcm:
            self.corrector = RemoteMCMCorrector(mcm, spec.task, mcm_camera or self.camera)
        self.needs = {self.camera: "the camera the MPM looks at"}  # camera -> why, in the order to report them
        if policy_camera:
            self.needs.setdefault(policy_camera, "the policy's camera")
        if self.corrector:
            self.needs.setdefault(self.corrector.camera, "the camera the MCM learned from")
        self.cameras = list(self.needs)
        try:
            self.actor = RemotePolicyActor(policy)
        except ServiceClientError as exc:
            raise ServiceError(503, None, f"the policy server gave no session: {exc}") from None
        with log_lock:
            self.episode_id = log.start_episode(run_id, spec.task, spec.seed, "control")
        self.logger = TickLogger(log, self.episode_id, self.camera, frames=True, decided_by="mcm")
        self.ticks = self.frames_seen = self.last_step = 0
        self.stopped = False
        self.lock = threading.Lock()
        self.speculation = Speculation(self.actor)  # serial unless started
        self.speculate = speculate and self.corrector is not None

    def describe(self, session_id: str) -> ControlSessionResponse:
        s = self.spec
        return ControlSessionResponse(session_id=session_id, episode_id=self.episode_id, task=s.task, method=s.method,
                                      chunk_budget_s=self.chunk_budget_s, workspace=s.workspace, max_delta=s.max_delta,
                                      cameras=self.cameras)

    def _frame(self, observations: list[Observation]) -> Frame:
        """The newest observation as the loop's frame (its camera decoded for the log); a
        missing or broken image is the caller's fault (422 naming it)."""
        n = len(observations) - 1
        last = observations[n]
        for camera, why in self.needs.items():
            if camera not in last.images:
                raise ServiceError(422, f"observations.{n}.images", f"no {camera!r} image ({why}); got {sorted(last.images)}")
        data = last.images[self.camera]
        try:
            image = decode_image(data)
        except ImageDecodeError as exc:
            raise ServiceError(422, f"observations.{n}.images.{self.camera}", str(exc)) from None
        step = last.step if last.step is not None else self.frames_seen + n
        return Frame(images={self.camera: image}, proprio=last.proprio.flat(), step=step, wire=last)

    def step(self, observations: list[Observation]) -> ControlStepResponse:
        with self.lock:
            if self.stopped:
                return ControlStepResponse(hold=True, reason="stopped")
            start = time.perf_counter()
            frame = self._frame(observations)
            self.frames_seen += len(observations)
            if self.actor.lost is not None and not self._restart_history():
                return ControlStepResponse(hold=True, reason=f"policy failed: {self.actor.lost}", server_ms=elapsed_ms(start))
            self.actor.observe_wire(observations)
            seed = policy_seed(self.spec.seed, self.ticks)
            start_chunk = (lambda p: self.speculation.start(p, seed)) if self.speculate else None
            try:
                proposal, correction, decided, latency = decide(None, self.instructor, self.corrector, frame, start_chunk)
            except EpisodeAborted as exc:  # the MPM stayed away too long: nothing safe to run
                self._abandon()
                return ControlStepResponse(hold=True, reason=str(exc), server_ms=elapsed_ms(start))
            except BaseException:
                self._abandon()  # the next step must not overlap this one's chunk on the session
                raise
            try:
                proposed, spent = self.speculation.chunk(decided, seed)
            except PolicyRefused as exc:  # the robot's frames: say which field
                self.actor.drop_pending()
                raise ServiceError(422, exc.field or "observations", exc.detail) from None
            except EpisodeAborted as exc:  # a new history starts with the next step's frames
                self.actor.drop_pending()
                return ControlStepResponse(hold=True, reason=str(exc), server_ms=elapsed_ms(start))
            sent, clipped = limit_chunk(proposed, frame.wire.proprio.eef_pos, self.spec.workspace, self.spec.max_delta,
                                        self.spec.position_scale_m)
            latency.update(spent)
            tick = Tick(self.ticks, frame.step, proposal, decided, correction, frame, latency, success=False)
            deadline = time.time() + self.chunk_budget_s
            with self.log_lock:
                self.logger(tick)
                self.log.db.execute("INSERT INTO control_chunks VALUES (?, ?, ?, ?, ?, ?)",
                                    (self.episode_id, tick.tick, int(clipped), json.dumps(proposed.tolist()),
                                     json.dumps(sent.tolist()), deadline))
            self.ticks += 1
            self.last_step = frame.step
            names = {"instructor": "mpm", "corrector": "mcm", "actor": "policy", "actor_discarded": "policy_discarded"}
            return ControlStepResponse(
                hold=False, tick=tick.tick, actions=sent.tolist(), clipped=clipped,
                proposal=MatchedInstruction.of_index(proposal), instruction=MatchedInstruction.of_index(decided),
                correction=None if correction is None else CorrectionInfo(
                    failure=correction.failure, failure_type=correction.failure_type, reflection=correction.reflection,
                    goal=correction.goal, error=correction.error),
                latency_ms={names[k]: round(v, 2) for k, v in latency.items()}, server_ms=elapsed_ms(start),
                deadline=deadline, budget_s=self.chunk_budget_s,
            )

    def _abandon(self) -> None:
        """A step that sends no chunk: its frames are not kept for the next."""
        self.speculation.drop()
        self.actor.drop_pending()

    def _restart_history(self) -> bool:
        """After a policy failure that left the session's history unknown, start it again empty."""
        try:
            self.actor.reset()
        except ServiceClientError:
            return False
        return True

    def stop(self, reason: str = "stopped") -> None:
        """Every later step answers hold; the log's episode ends and the policy session goes."""
        with self.lock:
            if self.stopped:
                return
            self.stopped = True
            self.speculation.close()
            with self.log_lock:
                self.log.end_episode(self.episode_id, False, self.last_step, reason)
            try:
                self.actor.close()
            except ServiceClientError:
                pass  # the policy server expires it itself

    def close(self) -> None:
        """Deleted or expired (the session table calls this)."""
        self.stop("closed")
