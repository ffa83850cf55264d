"""A small HTTP client for the simulator service.

It imports only the shared schemas and httpx, so the orchestrator, an external controller or a
test can use it without loading robosuite. Observations come back as the shared wire model
(`phoenix.schemas.observation.Observation`), ready to post to the policy as they are;
`decode_observation` turns one into arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from phoenix.client import ServiceClient
from phoenix.imaging import decode_image
from phoenix.schemas.observation import Observation
from phoenix.schemas.simulator import CreateSessionResponse, OracleResponse, PrivilegedStateResponse, StepResponse


@dataclass
class DecodedObservation:
    images: dict[str, np.ndarray]  # camera -> upright uint8 (S, S, 3)
    proprio: np.ndarray  # (9,) eef pos, eef quat (xyzw), gripper qpos
    step: int | None


def decode_observation(obs: Observation) -> DecodedObservation:
    return DecodedObservation({cam: decode_image(b64) for cam, b64 in obs.images.items()}, obs.proprio.flat(), obs.step)


class SimulatorClient(ServiceClient):
    service = "simulator"

    def __init__(self, base_url: str, timeout_s: float = 60.0, **kwargs) -> None:
        super().__init__(base_url, timeout_s, **kwargs)

    def tasks(self) -> list[dict]:
        return self.call("GET", "/v1/tasks", idempotent=True)

    def create_session(self, task: str, seed: int | None = None, cameras: tuple[str, ...] = ("agentview",),
                       image_size: int = 84, variant: str | None = None, **options) -> CreateSessionResponse:
        body = {"task": task, "seed": seed, "cameras": list(cameras), "image_size": image_size, "variant": variant, **options}
        return CreateSessionResponse(**self.call("POST", "/v1/sessions", json=body))

    def reset(self, session_id: str, seed: int | None = None) -> StepResponse:
        """Reset to `seed`'s initial state; retried (a repeat lands on the same state)."""
        return StepResponse(**self.call("POST", f"/v1/sessions/{session_id}/reset", json={"seed": seed}, idempotent=seed is not None))

    def step(self, session_id: str, actions: np.ndarray, return_observations: int | str = 1,
             render: bool = True, return_images: int | str = "all") -> StepResponse:
        """Run a chunk (never retried: a repeat would run it twice). `return_observations`:
        the last N steps' observations, or 'all' (one per executed step); `return_images`: how
        many of those, the newest, carry images. `render=False` skips the cameras: the
        observations carry no images."""
        chunk = np.atleast_2d(np.asarray(actions, dtype=np.float64))
        body = {"actions": chunk.tolist(), "return_observations": return_observations}
        if not render:
            body["render"] = False
        if return_images != "all":
            body["return_images"] = return_images
        return StepResponse(**self.call("POST", f"/v1/sessions/{session_id}/step", json=body))

    def observation(self, session_id: str) -> Observation:
        return Observation(**self.call("GET", f"/v1/sessions/{session_id}/observation", idempotent=True))

    def privileged(self, session_id: str) -> PrivilegedStateResponse:
        return PrivilegedStateResponse(**self.call("GET", f"/v1/sessions/{session_id}/privileged", idempotent=True))

    def oracle(self, session_id: str, proposal: int | None = None, *, threshold: float = 0.3,
               kinds: str = "all") -> OracleResponse:
        """The scripted corrector at the current state: the oracle's instruction, the expert's
        phase and subgoal, and with `proposal` its verdict (needs a --privileged server)."""
        params: dict = {"threshold": threshold, "kinds": kinds}
        if proposal is not None:
            params["proposal"] = int(proposal)
        return OracleResponse(**self.call("GET", f"/v1/sessions/{session_id}/oracle", params=params, idempotent=True))

    def close_session(self, session_id: str) -> None:
        self.call("DELETE", f"/v1/sessions/{session_id}")
