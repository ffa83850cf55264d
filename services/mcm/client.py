"""A small HTTP client for the MCM server (`POST /v1/correct`); numpy, httpx and the schemas only.

    with MCMClient("http://127.0.0.1:8002") as mcm:
        verdict = mcm.correct(image, "stack the red cube on the green cube", proposal=12)
        verdict.failure, verdict.reflection, verdict.instruction.index
"""

from __future__ import annotations

import numpy as np

from phoenix.client import ServiceClient
from phoenix.imaging import encode_png
from phoenix.schemas.mcm import CorrectResponse


class MCMClient(ServiceClient):
    service = "mcm"

    def __init__(self, base_url: str, timeout_s: float = 10.0, **kwargs) -> None:
        super().__init__(base_url, timeout_s, **kwargs)

    def correct(self, image: np.ndarray | str, task: str, proposal: int | str, decoding: str | None = None,
                failure_threshold: float | None = None) -> CorrectResponse:
        """Stateless, so retried on no answer."""
        body: dict = {"image": image if isinstance(image, str) else encode_png(np.asarray(image)), "task": task}
        if isinstance(proposal, (int, np.integer)) and not isinstance(proposal, bool):
            body["proposal_index"] = int(proposal)
        else:
            body["proposal"] = str(proposal)
        if decoding is not None:
            body["decoding"] = decoding
        if failure_threshold is not None:
            body["failure_threshold"] = failure_threshold
        return CorrectResponse(**self.call("POST", "/v1/correct", json=body, idempotent=True))
