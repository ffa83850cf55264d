"""The OpenAI-compatible routes every Phoenix MLLM server mounts (MPM, MCM):
`POST /v1/chat/completions` and `GET /v1/models`, over any `ChatBackend`.

A conversation may span several turns (the MCM's second question follows its first exchange):
the one image may sit in any user message (normally the first), the last message must be a user
message with text, and the earlier text turns are passed to the backend as `history`. Errors
carry OpenAI's `error` object besides our `detail` (see `phoenix.serving`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from fastapi import FastAPI

from phoenix.imaging import ImageDecodeError, decode_image
from phoenix.schemas.openai_chat import (
    AssistantMessage,
    ChatChoice,
    ChatCompletion,
    ChatCompletionRequest,
    ImagePart,
    ModelCard,
    ModelList,
    OpenAIErrorResponse,
    TextPart,
    Usage,
)
from phoenix.serving import ServiceError
from phoenix.timing import elapsed_ms

DEFAULT_CHAT_TOKENS = 48


@dataclass(frozen=True)
class ChatResult:
    text: str
    finish_reason: str  # stop | length
    prompt_tokens: int
    completion_tokens: int


class ChatBackend(Protocol):
    model: str

    def chat(self, image: np.ndarray, text: str, max_tokens: int, temperature: float, seed: int | None,
             choices: list[str] | None, history: tuple[tuple[str, str], ...] = ()) -> ChatResult: ...


@dataclass(frozen=True)
class ChatInputs:
    image_data: str
    image_field: str
    text: str  # the last user message's text
    history: tuple[tuple[str, str], ...]  # earlier (role, text) turns, oldest first


def _text_of(content) -> str:
    if content is None:
        return ""
    if isinstance(content, str):
        return content.strip()
    return "\n".join(p.text for p in content if isinstance(p, TextPart) and p.text.strip()).strip()


def chat_inputs(req: ChatCompletionRequest) -> ChatInputs:
    """The image, the question and the turns before it; errors name the message field."""
    images = [
        (i, j, part)
        for i, m in enumerate(req.messages) if m.role == "user" and isinstance(m.content, list)
        for j, part in enumerate(m.content) if isinstance(part, ImagePart)
    ]
    last = len(req.messages) - 1
    if req.messages[last].role != "user":
        raise ServiceError(422, f"body.messages.{last}.role", "the last message must be the user's question")
    if len(images) != 1:
        raise ServiceError(422, "body.messages", f"the MLLM needs exactly one image_url part (a data: URI) in the user messages, got {len(images)}")
    i, j, part = images[0]
    field = f"body.messages.{i}.content.{j}.image_url.url"
    if not part.image_url.url.startswith("data:"):
        raise ServiceError(422, field, "only data: URIs are accepted (this server fetches nothing)")
    text = _text_of(req.messages[last].content)
    if not text:
        raise ServiceError(422, f"body.messages.{last}.content", "no text part")
    history = tuple((m.role, _text_of(m.content)) for m in req.messages[:last] if m.role in ("user", "assistant"))
    return ChatInputs(part.image_url.url, field, text, history)


def decode_field(field: str, data: str) -> np.ndarray:
    """An image from the wire, or a 422 naming the field."""
    try:
        return decode_image(data)
    except ImageDecodeError as exc:
        raise ServiceError(422, field, str(exc)) from None


def attach_openai_routes(app: FastAPI, backend: ChatBackend, served_name: str, errors: dict | None = None) -> None:
    started = int(time.time())

    @app.get("/v1/models", response_model=ModelList)
    def models() -> ModelList:
        return ModelList(data=[ModelCard(id=served_name, created=started)])

    @app.post(
        "/v1/chat/completions",
        response_model=ChatCompletion,
        responses={400: {"model": OpenAIErrorResponse}, 404: {"model": OpenAIErrorResponse}, **(errors or {})},
    )
    def chat(req: ChatCompletionRequest) -> ChatCompletion:
        start = time.perf_counter()
        if req.model != served_name:
            raise ServiceError(404, "body.model", f"model {req.model!r} is not served here; GET /v1/models lists {served_name!r}")
        if req.stream:
            raise ServiceError(400, "body.stream", "streaming is not supported; send stream=false")
        inputs = chat_inputs(req)
        image = decode_field(inputs.image_field, inputs.image_data)
        result = backend.chat(image, inputs.text, req.token_limit or DEFAULT_CHAT_TOKENS, req.temperature or 0.0,
                              req.seed, req.choices, inputs.history)
        return ChatCompletion(
            model=served_name,
            choices=[ChatChoice(message=AssistantMessage(content=result.text), finish_reason=result.finish_reason)],
            usage=Usage(
                prompt_tokens=result.prompt_tokens,
                completion_tokens=result.completion_tokens,
                total_tokens=result.prompt_tokens + result.completion_tokens,
            ),
            server_ms=elapsed_ms(start),
        )
