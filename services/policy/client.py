"""A small HTTP client for the policy server (the robot side of openpi's client/server split).

    client = PolicyClient("http://127.0.0.1:8003")
    session = client.create_session()
    # every frame since the last call, oldest first (the 4 frames of the chunk just executed)
    chunk = client.act(observations, instruction="I need to move arm upward with gripper closed.",
                       session_id=session)
    chunk.actions   # 4 x 7, run open-loop at 20 Hz

Observations are the shared `phoenix.schemas.observation.Observation` (what the simulator
returns, or a robot's own frames, see `observation_from_arrays`). Only numpy, httpx and the
shared schemas: no torch on the client.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from phoenix.client import ServiceClient
from phoenix.imaging import encode_png
from phoenix.schemas.observation import Observation, Proprio
from phoenix.schemas.policy import ActResponse


def observation_from_arrays(images: dict[str, np.ndarray | str], proprio: Sequence[float], step: int | None = None) -> Observation:
    """Camera name -> upright uint8 (S, S, 3) image (or an already encoded base64 PNG), and the
    9-D proprio (eef pos, eef quat xyzw, gripper qpos)."""
    encoded = {cam: img if isinstance(img, str) else encode_png(np.asarray(img)) for cam, img in images.items()}
    return Observation(images=encoded, proprio=Proprio.from_flat(proprio), step=step)


class PolicyClient(ServiceClient):
    service = "policy"

    def create_session(self) -> str:
        return self.call("POST", "/v1/sessions")["session_id"]

    def reset_session(self, session_id: str) -> None:
        self.call("POST", f"/v1/sessions/{session_id}/reset", idempotent=True)

    def delete_session(self, session_id: str) -> None:
        self.call("DELETE", f"/v1/sessions/{session_id}")

    def act(
        self,
        observations: Sequence[Observation],
        *,
        instruction: str | int,
        session_id: str | None = None,
        **options,
    ) -> ActResponse:
        """Session mode (`session_id`): every frame since the last call, oldest first; never
        retried, a repeat would push the frames twice. Stateless: the last H frames; retried."""
        body = {
            **_instruction(instruction),
            "observations": [o.model_dump(mode="json") for o in observations],
            **({"session_id": session_id} if session_id is not None else {}),
            **options,
        }
        return ActResponse(**self.call("POST", "/v1/act", json=body, idempotent=session_id is None))


def _instruction(instruction: str | int) -> dict:
    if isinstance(instruction, (int, np.integer)) and not isinstance(instruction, bool):
        return {"instruction_index": int(instruction)}
    return {"instruction": instruction}
