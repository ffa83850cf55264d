"""A small HTTP client for the simulator service.

It imports only the shared schemas and httpx, so the orchestrator, an external controller or a
test can use it without loading robosuite.
"""

from __future__ import annotations

from dataclasses import dataclass

import httpx
import numpy as np

from phoenix.imaging import decode_image
from phoenix.schemas.simulator import ObservationMsg


class SimulatorError(RuntimeError):
    """The server refused a request; `status` and `detail` say why."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"simulator answered {status}: {detail}")
        self.status = status
        self.detail = detail


@dataclass
class ClientObservation:
    images: dict[str, np.ndarray]
    proprio: np.ndarray  # (9,) eef pos, eef quat (xyzw), gripper qpos
    step: int

    @classmethod
    def from_msg(cls, msg: ObservationMsg | dict) -> "ClientObservation":
        msg = msg if isinstance(msg, ObservationMsg) else ObservationMsg.model_validate(msg)
        p = msg.proprio
        return cls(
            images={cam: decode_image(b64) for cam, b64 in msg.images.items()},
            proprio=np.array([*p.eef_pos, *p.eef_quat, *p.gripper_qpos], dtype=np.float32),
            step=msg.step,
        )


@dataclass
class StepOutcome:
    observation: ClientObservation
    reward: float
    done: bool
    success: bool
    steps_executed: int
    server_ms: float


class SimulatorClient:
    def __init__(self, base_url: str, timeout_s: float = 60.0) -> None:
        self._http = httpx.Client(base_url=base_url, timeout=timeout_s)

    def _call(self, method: str, path: str, **kwargs) -> dict:
        response = self._http.request(method, path, **kwargs)
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise SimulatorError(response.status_code, str(detail))
        return response.json()

    def tasks(self) -> list[dict]:
        return self._call("GET", "/v1/tasks")

    def info(self) -> dict:
        return self._call("GET", "/v1/info")

    def create_session(self, task: str, seed: int | None = None, cameras: tuple[str, ...] = ("agentview",),
                       image_size: int = 84, variant: str | None = None) -> tuple[str, dict, ClientObservation]:
        """Returns (session_id, the session's metadata, the first observation)."""
        body = self._call("POST", "/v1/sessions", json={
            "task": task, "seed": seed, "cameras": list(cameras), "image_size": image_size, "variant": variant,
        })
        return body["session_id"], body, ClientObservation.from_msg(body["observation"])

    def reset(self, session_id: str, seed: int | None = None) -> ClientObservation:
        body = self._call("POST", f"/v1/sessions/{session_id}/reset", json={"seed": seed})
        return ClientObservation.from_msg(body["observation"])

    def step(self, session_id: str, actions: np.ndarray) -> StepOutcome:
        chunk = np.atleast_2d(np.asarray(actions, dtype=np.float64))
        body = self._call("POST", f"/v1/sessions/{session_id}/step", json={"actions": chunk.tolist()})
        return StepOutcome(
            observation=ClientObservation.from_msg(body["observation"]), reward=body["reward"], done=body["done"],
            success=body["success"], steps_executed=body["steps_executed"], server_ms=body["server_ms"],
        )

    def observation(self, session_id: str) -> ClientObservation:
        return ClientObservation.from_msg(self._call("GET", f"/v1/sessions/{session_id}/observation"))

    def privileged(self, session_id: str) -> dict:
        return self._call("GET", f"/v1/sessions/{session_id}/privileged")

    def close_session(self, session_id: str) -> None:
        self._call("DELETE", f"/v1/sessions/{session_id}")

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "SimulatorClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
