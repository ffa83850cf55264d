"""The one HTTP client base every service client subclasses (simulator, policy, MPM, ...).

One timeout name (`timeout_s`), one error type (`ServiceClientError`, carrying the server's
status, field and message) and one retry policy: a call is retried (`retries` times, with a
short backoff) only when repeating it is harmless -- health, info, reads and stateless
inference. A simulator step or a policy session's act is never retried: a repeat would run a
chunk twice or push a frame twice. Connection failures and timeouts raise `ServiceUnavailable`
(status 0 for no answer at all), so a caller can tell a down server from a refused request.

Only httpx and the shared schemas: no torch or robosuite on the client side.
"""

from __future__ import annotations

import time

import httpx


class ServiceClientError(RuntimeError):
    """The server refused a request (`status` >= 400) or could not be reached (`ServiceUnavailable`)."""

    def __init__(self, service: str, status: int, detail: str, field: str | None = None) -> None:
        super().__init__(f"{service} server answered {status}: {detail}" if status else f"{service} server: {detail}")
        self.service, self.status, self.detail, self.field = service, status, detail, field


class ServiceUnavailable(ServiceClientError):
    """No answer: connection refused, reset or timed out."""


class ServiceClient:
    service = "phoenix"  # names the server in error messages

    def __init__(self, base_url: str, timeout_s: float = 30.0, *, api_key: str | None = None, retries: int = 2) -> None:
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"{self.service} URL must start with http:// or https://, got {base_url!r}")
        self.base_url, self.timeout_s, self.retries = base_url.rstrip("/"), timeout_s, retries
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=self.base_url, timeout=httpx.Timeout(timeout_s), headers=headers)

    def __enter__(self):
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def call(self, method: str, path: str, *, idempotent: bool = False, **kwargs) -> dict | list:
        """One request; retried on no answer (and on 502/503/504) only when `idempotent`."""
        attempts = 1 + (self.retries if idempotent else 0)
        for attempt in range(attempts):
            last = attempt == attempts - 1
            try:
                response = self.http.request(method, path, **kwargs)
            except httpx.TimeoutException:
                if last:
                    raise ServiceUnavailable(self.service, 0, f"{method} {self.base_url}{path} timed out after {self.timeout_s:g} s") from None
            except httpx.TransportError as exc:
                if last:
                    raise ServiceUnavailable(self.service, 0, f"cannot reach {self.base_url}{path}: {type(exc).__name__}: {exc}") from None
            else:
                if response.status_code in (502, 503, 504) and not last:
                    pass
                elif response.status_code >= 400:
                    raise _refused(self.service, response)
                else:
                    return response.json()
            time.sleep(0.1 * 2**attempt)
        raise AssertionError("unreachable")

    def health(self) -> bool:
        return self.call("GET", "/healthz", idempotent=True).get("status") == "ok"

    def info(self) -> dict:
        return self.call("GET", "/v1/info", idempotent=True)

    def camera(self) -> str:
        """The camera a model server's model learned from, the one to send it (`/v1/info`
        details.camera, which the policy, MPM and MCM servers give; agentview for a server that
        does not say, such as an older one or an openai backend)."""
        return self.info().get("details", {}).get("camera") or "agentview"


def _refused(service: str, response: httpx.Response) -> ServiceClientError:
    try:
        body = response.json()
    except ValueError:
        return ServiceClientError(service, response.status_code, response.text[:500] or response.reason_phrase)
    detail = body.get("detail", body) if isinstance(body, dict) else body
    errors = body.get("errors") if isinstance(body, dict) else None
    field = errors[0].get("field") if isinstance(errors, list) and errors and isinstance(errors[0], dict) else None
    return ServiceClientError(service, response.status_code, str(detail), field or None)
