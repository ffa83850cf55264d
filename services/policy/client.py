"""A small HTTP client for the policy server (the robot side of openpi's client/server split).

    client = PolicyClient("http://127.0.0.1:8003")
    session = client.create_session()
    chunk = client.act(image, proprio, instruction="I need to move arm upward with gripper closed.",
                       session_id=session)
    chunk.actions   # 4 x 7, run open-loop at 20 Hz

Only numpy, httpx and the shared schemas: no torch on the client.
"""

from __future__ import annotations

from collections.abc import Sequence

import httpx
import numpy as np

from phoenix.imaging import encode_png
from phoenix.schemas.policy import ActResponse


class PolicyClientError(RuntimeError):
    """The server refused a request; `status` and the server's `detail` message."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"policy server answered {status}: {detail}")
        self.status, self.detail = status, detail


def observation_payload(image: np.ndarray | str, proprio: Sequence[float]) -> dict:
    """An upright uint8 (S, S, 3) image (or an already encoded base64 PNG) and 9-D proprio."""
    return {"image": image if isinstance(image, str) else encode_png(np.asarray(image)), "proprio": [float(x) for x in proprio]}


class PolicyClient:
    def __init__(self, base_url: str, timeout: float = 30.0) -> None:
        self.http = httpx.Client(base_url=base_url, timeout=timeout)

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def _call(self, method: str, path: str, **kwargs) -> dict:
        response = self.http.request(method, path, **kwargs)
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise PolicyClientError(response.status_code, str(detail))
        return response.json()

    def health(self) -> bool:
        return self._call("GET", "/healthz").get("status") == "ok"

    def info(self) -> dict:
        return self._call("GET", "/v1/info")

    def create_session(self) -> str:
        return self._call("POST", "/v1/sessions")["session_id"]

    def reset_session(self, session_id: str) -> None:
        self._call("POST", f"/v1/sessions/{session_id}/reset")

    def delete_session(self, session_id: str) -> None:
        self._call("DELETE", f"/v1/sessions/{session_id}")

    def act(
        self,
        image: np.ndarray | str,
        proprio: Sequence[float],
        *,
        instruction: str | int,
        session_id: str,
        **options,
    ) -> ActResponse:
        """Session mode: send the newest frame; the server keeps the history."""
        body = {**_instruction(instruction), "session_id": session_id, "observation": observation_payload(image, proprio), **options}
        return ActResponse(**self._call("POST", "/v1/act", json=body))

    def act_stateless(
        self,
        frames: Sequence[tuple[np.ndarray | str, Sequence[float]]],
        *,
        instruction: str | int,
        **options,
    ) -> ActResponse:
        """Stateless mode: send the last H (image, proprio) frames, oldest first."""
        body = {**_instruction(instruction), "observations": [observation_payload(i, p) for i, p in frames], **options}
        return ActResponse(**self._call("POST", "/v1/act", json=body))


def _instruction(instruction: str | int) -> dict:
    if isinstance(instruction, (int, np.integer)) and not isinstance(instruction, bool):
        return {"instruction_index": int(instruction)}
    return {"instruction": instruction}
