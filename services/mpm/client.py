"""A small HTTP client for the MPM server (`POST /v1/motion`).

    with MPMClient("http://127.0.0.1:8001") as mpm:
        answer = mpm.motion(image, "stack the red cube on the green cube")
        answer.instruction.index, answer.instruction.text

Only numpy, httpx and the shared schemas. A motion query is stateless, so it is retried on no
answer like health and info. `reload(checkpoint)` makes the server serve another checkpoint
(lifelong learning's new MPM; the server needs a token or `--allow-reload`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from phoenix.client import ServiceClient
from phoenix.imaging import encode_png
from phoenix.schemas.mpm import MotionResponse, ReloadResponse


class MPMClient(ServiceClient):
    service = "mpm"

    def __init__(self, base_url: str, timeout_s: float = 10.0, **kwargs) -> None:
        super().__init__(base_url, timeout_s, **kwargs)

    def motion(self, image: np.ndarray | str, task: str, decoding: str | None = None) -> MotionResponse:
        """`image`: the upright frame of the MPM's camera (`camera()`; uint8 array, or already base64 PNG/JPEG)."""
        body = {"image": image if isinstance(image, str) else encode_png(np.asarray(image)), "task": task}
        if decoding is not None:
            body["decoding"] = decoding
        return MotionResponse(**self.call("POST", "/v1/motion", json=body, idempotent=True))

    def reload(self, checkpoint: Path | str, timeout_s: float = 300.0) -> ReloadResponse:
        """Serve `checkpoint` (a directory on the server's disk) from now on; the new checkpoint id.
        Not retried: a reload that timed out may still finish, and a second would load it again."""
        body = {"checkpoint": str(checkpoint)}
        return ReloadResponse(**self.call("POST", "/v1/admin/reload", json=body, timeout=timeout_s))
