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
                failure_threshold: float | None = None, previous: list[int] | None = None,
                exact_probability: bool = False) -> CorrectResponse:
        """Stateless, so retried on no answer. `previous`: the instructions that ran at the last
        ticks, oldest first, for an MCM trained with a history (`history()`). `exact_probability`:
        P(Yes) on every call, not only the bound that settles most verdicts."""
        body: dict = {"image": image if isinstance(image, str) else encode_png(np.asarray(image)), "task": task}
        if isinstance(proposal, (int, np.integer)) and not isinstance(proposal, bool):
            body["proposal_index"] = int(proposal)
        else:
            body["proposal"] = str(proposal)
        if decoding is not None:
            body["decoding"] = decoding
        if failure_threshold is not None:
            body["failure_threshold"] = failure_threshold
        if previous:
            body["previous"] = [int(i) for i in previous]
        if exact_probability:
            body["exact_probability"] = True
        return CorrectResponse(**self.call("POST", "/v1/correct", json=body, idempotent=True))

    def history(self) -> int:
        """How many earlier instructions the served MCM's question carries (`/v1/info` details.history;
        0 for a server that does not say, such as an older one or an openai relay)."""
        return int(self.info().get("details", {}).get("history") or 0)
