"""A small HTTP client for the MPM server (`POST /v1/motion`).

    with MPMClient("http://127.0.0.1:8001") as mpm:
        answer = mpm.motion(image, "stack the red cube on the green cube")
        answer.instruction.index, answer.instruction.text

Only numpy, httpx and the shared schemas. A motion query is stateless, so it is retried on no
answer like health and info.
"""

from __future__ import annotations

import numpy as np

from phoenix.client import ServiceClient
from phoenix.imaging import encode_png
from phoenix.schemas.mpm import MotionResponse


class MPMClient(ServiceClient):
    service = "mpm"

    def __init__(self, base_url: str, timeout_s: float = 10.0, **kwargs) -> None:
        super().__init__(base_url, timeout_s, **kwargs)

    def motion(self, image: np.ndarray | str, task: str, decoding: str | None = None) -> MotionResponse:
        """`image`: the upright agentview frame (uint8 array, or already base64 PNG/JPEG)."""
        body = {"image": image if isinstance(image, str) else encode_png(np.asarray(image)), "task": task}
        if decoding is not None:
            body["decoding"] = decoding
        return MotionResponse(**self.call("POST", "/v1/motion", json=body, idempotent=True))
