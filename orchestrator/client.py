"""A small HTTP client for the orchestrator server: episodes, their event streams and frames,
and control sessions for a robot controller.

    with OrchestratorClient("http://127.0.0.1:8000") as orch:
        episode = orch.start_episode("Lift", "phoenix", seed=1, max_steps=40)
        for event, data in orch.events(episode.episode_id):
            print(event, data)     # tick ... tick, then end

Only httpx and the shared schemas. Starting an episode or a control step is never retried (a
repeat would start a second episode or push the frames twice); reads are.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence

import httpx

from phoenix.client import ServiceClient, ServiceUnavailable, _refused
from phoenix.schemas.observation import Observation
from phoenix.schemas.orchestrator import (ControlSessionResponse, ControlStepResponse, EndEvent, EpisodeDetail,
                                          EpisodeSummary, TickEvent)


class OrchestratorClient(ServiceClient):
    service = "orchestrator"

    def start_episode(self, task: str, method: str, seed: int, *, variant: str | None = None,
                      max_steps: int | None = None, clock: str = "stepped", rate_hz: float | None = None,
                      render: str | None = None) -> EpisodeDetail:
        """`clock` "realtime" runs on the wall clock at `rate_hz`, rendering `render` ("all" or
        "needed") frames; the server's defaults where None."""
        body = {"task": task, "method": method, "seed": seed, "variant": variant, "max_steps": max_steps, "clock": clock}
        body.update({k: v for k, v in (("rate_hz", rate_hz), ("render", render)) if v is not None})
        return EpisodeDetail(**self.call("POST", "/v1/episodes", json=body))

    def episodes(self) -> list[EpisodeSummary]:
        return [EpisodeSummary(**e) for e in self.call("GET", "/v1/episodes", idempotent=True)["episodes"]]

    def episode(self, episode_id: int) -> EpisodeDetail:
        return EpisodeDetail(**self.call("GET", f"/v1/episodes/{episode_id}", idempotent=True))

    def stop_episode(self, episode_id: int) -> str:
        return self.call("POST", f"/v1/episodes/{episode_id}/stop", idempotent=True)["state"]

    def frame(self, episode_id: int, tick: int) -> bytes:
        """The logged PNG of a tick (an episode's or a control session's log episode)."""
        response = self.http.get(f"/v1/episodes/{episode_id}/frames/{tick}.png")
        if response.status_code >= 400:
            raise _refused(self.service, response)
        return response.content

    def events(self, episode_id: int, last_event_id: int | None = None,
               timeout_s: float | None = None) -> Iterator[tuple[str, TickEvent | EndEvent]]:
        """The episode's server-sent events as (`tick`, TickEvent) ... (`end`, EndEvent); with
        `last_event_id`, only the ticks after it. Ends after the end event."""
        headers = {"Last-Event-ID": str(last_event_id)} if last_event_id is not None else {}
        timeout = httpx.Timeout(self.timeout_s, read=timeout_s)  # None: wait as long as the episode runs
        try:
            with self.http.stream("GET", f"/v1/episodes/{episode_id}/events", headers=headers, timeout=timeout) as response:
                if response.status_code >= 400:
                    response.read()
                    raise _refused(self.service, response)
                yield from _parse_events(response.iter_lines())
        except httpx.TransportError as exc:
            raise ServiceUnavailable(self.service, 0, f"event stream of episode {episode_id} broke: {exc}") from None

    # -- control sessions -----------------------------------------------------------------------
    def create_control_session(self, task: str, method: str = "motion", **options) -> ControlSessionResponse:
        """`options`: camera, workspace {min, max}, max_delta, position_scale_m, seed."""
        return ControlSessionResponse(**self.call("POST", "/v1/control/sessions", json={"task": task, "method": method, **options}))

    def control_step(self, session_id: str, observations: Sequence[Observation]) -> ControlStepResponse:
        body = {"observations": [o.model_dump(mode="json") for o in observations]}
        return ControlStepResponse(**self.call("POST", f"/v1/control/sessions/{session_id}/step", json=body))

    def stop_control_session(self, session_id: str) -> None:
        self.call("POST", f"/v1/control/sessions/{session_id}/stop", idempotent=True)

    def delete_control_session(self, session_id: str) -> None:
        self.call("DELETE", f"/v1/control/sessions/{session_id}")


def _parse_events(lines: Iterator[str]) -> Iterator[tuple[str, TickEvent | EndEvent]]:
    """The text/event-stream format: fields until a blank line; comments (`:`) skipped."""
    event, data = "message", []
    for line in lines:
        if line == "":
            if data:
                payload = json.loads("\n".join(data))
                if event == "end":
                    yield event, EndEvent(**payload)
                    return
                yield event, TickEvent(**payload)
            event, data = "message", []
        elif not line.startswith(":"):
            name, _, value = line.partition(":")
            value = value[1:] if value.startswith(" ") else value
            if name == "event":
                event = value
            elif name == "data":
                data.append(value)
