"""A client for any OpenAI-compatible chat-completions server with image input (vLLM,
SGLang, Ollama, or another Phoenix MLLM server), used by the MPM and MCM `openai` backends.

It sends one user message (the image as a data URI, then the text), optionally asks for a
constrained choice the way vLLM accepts it, and turns every failure into an `UpstreamError`
with an HTTP status for our own reply (504 timeout, 502 anything else) and a message that says
what went wrong. Plain httpx: no SDK needed at run time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import httpx

from phoenix.serving import ServiceError
from phoenix.timing import elapsed_ms

ChoiceField = Literal["structured_outputs", "guided_choice", "none"]


class UpstreamError(ServiceError):
    """The upstream MLLM server failed us: 504 when it timed out, 502 for anything else."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(status, None, message, kind="upstream_error")


@dataclass(frozen=True)
class RemoteReply:
    text: str
    finish_reason: str | None
    constrained: bool  # the server was asked for (and accepted) a constrained choice
    ms: float
    prompt_tokens: int | None = None
    completion_tokens: int | None = None


def image_data_uri(png_b64: str, mime: str = "image/png") -> str:
    return png_b64 if png_b64.startswith("data:") else f"data:{mime};base64,{png_b64}"


class OpenAICompatibleClient:
    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str | None = None,
        timeout_s: float = 5.0,
        choice_field: ChoiceField = "structured_outputs",
    ) -> None:
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"base URL must start with http:// or https://, got {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.timeout_s = timeout_s
        self.choice_field = choice_field
        self.choice_supported = choice_field != "none"
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.Client(timeout=httpx.Timeout(timeout_s), headers=headers)

    @property
    def url(self) -> str:
        return f"{self.base_url}/chat/completions"

    def close(self) -> None:
        self._http.close()

    def _body(self, image_uri: str, text: str, max_tokens: int, temperature: float, choices: list[str] | None,
              history: tuple[tuple[str, str], ...] = ()) -> dict:
        """One user message with the image then the text; with `history` (earlier (role, text)
        turns) the image goes with the first user turn, as a conversation about one frame."""
        turns = [*history, ("user", text)]
        first_user = next(i for i, (role, _) in enumerate(turns) if role == "user")
        messages = []
        for i, (role, content) in enumerate(turns):
            if i == first_user:
                parts = [{"type": "image_url", "image_url": {"url": image_uri}}, {"type": "text", "text": content}]
                messages.append({"role": role, "content": parts})
            else:
                messages.append({"role": role, "content": content})
        body: dict = {"model": self.model, "messages": messages, "temperature": temperature, "max_tokens": max_tokens}
        if choices and self.choice_supported:
            if self.choice_field == "structured_outputs":
                body["structured_outputs"] = {"choice": list(choices)}
            elif self.choice_field == "guided_choice":
                body["guided_choice"] = list(choices)
        return body

    def _post(self, body: dict) -> httpx.Response:
        try:
            return self._http.post(self.url, json=body)
        except httpx.TimeoutException:
            raise UpstreamError(504, f"upstream {self.url} did not answer within {self.timeout_s:g} s") from None
        except httpx.HTTPError as exc:
            raise UpstreamError(502, f"cannot reach upstream {self.url}: {type(exc).__name__}: {exc}") from None

    def chat(
        self,
        image_uri: str,
        text: str,
        max_tokens: int = 48,
        temperature: float = 0.0,
        choices: list[str] | None = None,
        history: tuple[tuple[str, str], ...] = (),
    ) -> RemoteReply:
        start = time.perf_counter()
        body = self._body(image_uri, text, max_tokens, temperature, choices, history)
        constrained = "structured_outputs" in body or "guided_choice" in body
        response = self._post(body)
        if response.status_code in (400, 422) and constrained:
            # A server without constrained decoding may refuse the field (vLLM-less servers answer
            # 400; `transformers serve` answers 422 "Unexpected fields"): ask once more without
            # it and stop sending it; the reply is then snapped like free text.
            self.choice_supported = False
            constrained = False
            response = self._post(self._body(image_uri, text, max_tokens, temperature, None, history))
        if response.status_code != 200:
            raise UpstreamError(502, f"upstream {self.url} answered {response.status_code}: {_error_message(response)}")
        try:
            payload = response.json()
            choice = payload["choices"][0]
            content = choice["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError):
            raise UpstreamError(502, f"upstream {self.url} reply is not a chat completion: {response.text[:200]!r}") from None
        if not isinstance(content, str) or not content.strip():
            raise UpstreamError(502, f"upstream {self.url} replied with no text")
        usage = payload.get("usage") or {}
        return RemoteReply(
            text=content.strip(),
            finish_reason=choice.get("finish_reason"),
            constrained=constrained,
            ms=elapsed_ms(start),
            prompt_tokens=usage.get("prompt_tokens"),
            completion_tokens=usage.get("completion_tokens"),
        )


def _error_message(response: httpx.Response) -> str:
    try:
        body = response.json()
    except ValueError:
        return response.text[:200] or response.reason_phrase
    if isinstance(body, dict):
        error = body.get("error")
        if isinstance(error, dict) and error.get("message"):
            return str(error["message"])
        if body.get("detail"):
            return str(body["detail"])
    return str(body)[:200]
