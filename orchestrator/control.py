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
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from orchestrator.correction_log import CorrectionLog, TickLogger
from orchestrator.remote import RemoteMCMCorrector, RemoteMPMInstructor
from orchestrator.rollout import EpisodeAborted, Frame, HoldLast, Tick, policy_seed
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
                 max_held: int = 5, mcm_camera: str | None = None, speculate: bool = True) -> None:
        """`mcm_camera`: the camera the served MCM learned from (the server's /v1/info), which
        every step must then carry beside the session's own; None: the session's camera.
        `speculate`: the policy is asked for the proposal's chunk while the MCM checks it (as
        `orchestrator.rollout.Speculation` does in the episode loop)."""
        self.spec, self.policy, self.log, self.log_lock = spec, policy, log, log_lock
        self.chunk_budget_s = chunk_budget_s
        self.instructor = HoldLast(RemoteMPMInstructor(mpm, spec.task, spec.camera), max_held)
        self.corrector = None
        if spec.method == "phoenix" and mcm:
            self.corrector = RemoteMCMCorrector(mcm, spec.task, mcm_camera or spec.camera)
        self.cameras = [spec.camera] + ([self.corrector.camera] if self.corrector and self.corrector.camera != spec.camera else [])
        try:
            self.policy_session = policy.create_session()
        except ServiceClientError as exc:
            raise ServiceError(503, None, f"the policy server gave no session: {exc}") from None
        with log_lock:
            self.episode_id = log.start_episode(run_id, spec.task, spec.seed, "control")
        self.logger = TickLogger(log, self.episode_id, spec.camera, frames=True, decided_by="mcm")
        self.ticks = self.frames_seen = self.last_step = 0
        self.stopped = False
        self.lock = threading.Lock()
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="control-chunk") if speculate and self.corrector else None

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
        for camera, why in zip(self.cameras, ("the session's camera", "the camera the MCM learned from")):
            if camera not in last.images:
                raise ServiceError(422, f"observations.{n}.images", f"no {camera!r} image ({why}); got {sorted(last.images)}")
        data = last.images[self.spec.camera]
        try:
            image = decode_image(data)
        except ImageDecodeError as exc:
            raise ServiceError(422, f"observations.{n}.images.{self.spec.camera}", str(exc)) from None
        step = last.step if last.step is not None else self.frames_seen + n
        return Frame(images={self.spec.camera: image}, proprio=last.proprio.flat(), step=step, wire=last)

    def step(self, observations: list[Observation]) -> ControlStepResponse:
        with self.lock:
            if self.stopped:
                return ControlStepResponse(hold=True, reason="stopped")
            start = time.perf_counter()
            frame = self._frame(observations)
            self.frames_seen += len(observations)
            try:
                proposal = self.instructor.next_instruction(None, frame)
            except EpisodeAborted as exc:  # the MPM stayed away too long: nothing safe to run
                return ControlStepResponse(hold=True, reason=str(exc), server_ms=elapsed_ms(start))
            t1 = time.perf_counter()
            seed = policy_seed(self.spec.seed, self.ticks)
            speculative = self.pool.submit(self._act, observations, proposal, seed) if self.pool is not None else None
            try:
                correction = self.corrector.check(None, frame, proposal) if self.corrector is not None else None
            except BaseException:
                if speculative is not None:  # the next step must not overlap this one's chunk on the session
                    speculative.exception()
                raise
            decided = correction.instruction if correction is not None and correction.failure else proposal
            t2 = time.perf_counter()
            try:
                answer, spent = self._chunk(speculative, observations, proposal, decided, seed)
            except ServiceClientError as exc:
                if exc.status in (400, 413, 422):  # the robot's frames: say which field
                    raise ServiceError(422, exc.field or "observations", exc.detail) from None
                return ControlStepResponse(hold=True, reason=f"policy failed: {exc}", server_ms=elapsed_ms(start))
            proposed = np.asarray(answer.actions, dtype=np.float64)
            sent, clipped = limit_chunk(proposed, frame.wire.proprio.eef_pos, self.spec.workspace, self.spec.max_delta,
                                        self.spec.position_scale_m)
            latency = {"instructor": (t1 - start) * 1e3, **spent}
            if self.corrector is not None:
                latency["corrector"] = (t2 - t1) * 1e3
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

    def _act(self, observations: list[Observation], instruction: int, seed: int):
        t = time.perf_counter()
        answer = self.policy.act(observations, instruction=instruction, session_id=self.policy_session, seed=seed)
        return answer, (time.perf_counter() - t) * 1e3

    def _chunk(self, speculative: Future | None, observations: list[Observation], proposal: int, decided: int,
               seed: int):
        """The policy's answer for `decided` and its ms ({"actor": ..., "actor_discarded": ...}).
        A speculative chunk for the proposal is used when the proposal stood; else the policy
        acts again on the frames the speculative call already put in the session's history
        (none sent). A speculative call refused for its frames (4xx: nothing entered the
        history) is the serial order's failure when the proposal stood, and is sent again with
        the frames when it did not; any other failure of it is this step's."""
        if speculative is None:
            answer, ms = self._act(observations, decided, seed)
            return answer, {"actor": ms}
        try:
            answer, ms = speculative.result()
        except ServiceClientError as exc:
            if decided == proposal or exc.status not in (400, 413, 422):
                raise
            answer, ms = self._act(observations, decided, seed)
            return answer, {"actor": ms}
        if decided == proposal:
            return answer, {"actor": ms}
        fresh, fresh_ms = self._act([], decided, seed)
        return fresh, {"actor": fresh_ms, "actor_discarded": ms}

    def stop(self, reason: str = "stopped") -> None:
        """Every later step answers hold; the log's episode ends and the policy session goes."""
        with self.lock:
            if self.stopped:
                return
            self.stopped = True
            if self.pool is not None:
                self.pool.shutdown(wait=True)
            with self.log_lock:
                self.log.end_episode(self.episode_id, False, self.last_step, reason)
            try:
                self.policy.delete_session(self.policy_session)
            except ServiceClientError:
                pass  # the policy server expires it itself

    def close(self) -> None:
        """Deleted or expired (the session table calls this)."""
        self.stop("closed")
