"""A small client for OpenAI-compatible ``POST {base_url}/chat/completions``.

vLLM, SGLang, llama.cpp's server, Ollama and LM Studio all serve this API,
so one client covers local and remote model servers. Standard library only
(``urllib`` + a thread pool): no extra dependency for an optional backend.

Failure policy, per request:

* HTTP 401/403: the API key is wrong or missing -> :class:`ConfigError`
  naming the environment variable (retrying cannot help);
* HTTP 404: wrong ``base_url`` or a model the server does not serve ->
  :class:`ConfigError`;
* other 4xx (e.g. 400 for a request the model cannot take): the request
  fails without retries;
* timeouts, dropped connections, 408/409/429 and 5xx: retried up to
  ``max_retries`` times with exponential backoff (``Retry-After`` honoured,
  capped), then the request fails;
* connection refused / unknown host on every attempt: the server is not
  there -> :class:`ConfigError` naming ``base_url``.

A failed request comes back as ``None`` from :meth:`OpenAIChatClient.complete_many`,
so one bad frame does not sink a batch; the stage decides what a failure
means (see :mod:`stages.llm_client.resumable`).
"""

from __future__ import annotations

import http.client
import json
import os
import random
import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from pydantic import Field, field_validator

from pipeline.errors import ConfigError
from pipeline.stage import StageConfig, unkeyed

Message = dict[str, Any]
_RETRYABLE_STATUS = {408, 409, 425, 429, 500, 502, 503, 504}
_MAX_RETRY_AFTER_S = 60.0


class OpenAIEndpointConfig(StageConfig):
    """Where the server is and how to talk to it (shared by caption and triples)."""

    base_url: str = unkeyed(
        "http://localhost:8000/v1",
        description="Server root including the API version, e.g. http://localhost:8000/v1 (vLLM), "
        "http://localhost:11434/v1 (Ollama). Not in the key: where a model is served does not change it.",
    )
    model: str = Field(description="Model name as the server knows it.")
    api_key_env: str = unkeyed(
        "OPENAI_API_KEY",
        description="Environment variable holding the API key; unset = send no Authorization header.",
    )
    max_tokens: int = Field(256, ge=1, le=32768)
    temperature: float = Field(0.0, ge=0.0, le=2.0)
    extra_body: dict[str, Any] = Field(
        default_factory=dict,
        description="Extra request fields, e.g. {chat_template_kwargs = {enable_thinking = false}} for vLLM.",
    )
    concurrency: int = unkeyed(8, ge=1, le=256, description="Requests in flight at once.")
    timeout_s: float = unkeyed(120.0, gt=0, description="Per-request timeout (connect and each read).")
    max_retries: int = unkeyed(3, ge=0, le=20, description="Retries of a timed-out or 5xx request.")
    backoff_s: float = unkeyed(1.0, ge=0, le=600, description="First retry delay; doubles per retry.")

    @field_validator("base_url")
    @classmethod
    def _http_url(cls, value: str) -> str:
        v = value.strip().rstrip("/")
        if not (v.startswith("http://") or v.startswith("https://")):
            raise ValueError("must start with http:// or https://, e.g. http://localhost:8000/v1")
        return v


class RequestFailed(Exception):
    """One request gave no usable answer after its retries."""


def image_data_url(data: bytes) -> str:
    """``data:`` URL of encoded image bytes (JPEG unless the magic says PNG/WebP/GIF)."""
    import base64

    mime = "image/jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        mime = "image/png"
    elif data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        mime = "image/webp"
    elif data[:6] in (b"GIF87a", b"GIF89a"):
        mime = "image/gif"
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _message_text(message: Any) -> str:
    content = message.get("content") if isinstance(message, dict) else None
    if isinstance(content, str):
        return content
    if isinstance(content, list):  # some servers return content parts
        return "".join(p.get("text", "") for p in content if isinstance(p, dict))
    if content is None:
        return ""
    raise RequestFailed(f"unexpected message content {type(content).__name__}")


class OpenAIChatClient:
    """Thread-safe; one instance per stage run. ``field`` is the config table
    the settings came from (``stages.caption.openai``), used in error messages."""

    def __init__(self, config: OpenAIEndpointConfig, field: str) -> None:
        self.cfg = config
        self.field = field
        self.url = config.base_url + "/chat/completions"
        self._key = os.environ.get(config.api_key_env) or None
        self._headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._key:
            self._headers["Authorization"] = f"Bearer {self._key}"
        self._lock = threading.Lock()
        #: HTTP attempts made (retries included), for reports and tests
        self.attempts = 0
        self.failed = 0
        self.last_error = ""
        #: what the server said it ran (``model``, ``system_fingerprint``) on its first answer
        self.served: dict[str, str] = {}

    # -- one request -------------------------------------------------------
    def _post(self, body: bytes) -> dict[str, Any]:
        req = urllib.request.Request(self.url, data=body, headers=self._headers, method="POST")
        with self._lock:
            self.attempts += 1
        with urllib.request.urlopen(req, timeout=self.cfg.timeout_s) as resp:  # noqa: S310 (http/https checked)
            raw = resp.read()
        try:
            return json.loads(raw)
        except ValueError:
            raise RequestFailed(f"the server answered with something that is not JSON: {raw[:120]!r}") from None

    def _fatal_http(self, code: int, detail: str) -> ConfigError | None:
        where = f"{self.field}: {self.url}"
        if code in (401, 403):
            key = (
                f"${self.cfg.api_key_env} is not set"
                if not self._key
                else f"the key in ${self.cfg.api_key_env} was refused"
            )
            return ConfigError(
                f"{where} answered HTTP {code} ({detail}): {key}; export a valid key in "
                f"{self.cfg.api_key_env} or set {self.field}.api_key_env to the variable that holds it"
            )
        if code == 404:
            return ConfigError(
                f"{where} answered HTTP 404 ({detail}); check that {self.field}.base_url ends with the API "
                f"version (e.g. http://localhost:8000/v1) and that the server serves model '{self.cfg.model}'"
            )
        return None

    def complete(self, messages: Sequence[Message]) -> str:
        """The assistant text for ``messages``; raises :class:`RequestFailed` or :class:`ConfigError`."""
        payload: dict[str, Any] = {
            "model": self.cfg.model,
            "messages": list(messages),
            "max_tokens": self.cfg.max_tokens,
            "temperature": self.cfg.temperature,
        }
        payload.update(self.cfg.extra_body)
        body = json.dumps(payload).encode()
        unreachable = 0
        last = ""
        attempts = self.cfg.max_retries + 1
        for attempt in range(attempts):
            delay = self.cfg.backoff_s * (2**attempt)
            try:
                data = self._post(body)
                choice = (data.get("choices") or [None])[0]
                if not isinstance(choice, dict):
                    raise RequestFailed(f"no choices in the answer: {str(data)[:160]}")
                text = _message_text(choice.get("message"))
                with self._lock:
                    if not self.served:
                        self.served = {
                            k: str(data[k]) for k in ("model", "system_fingerprint") if data.get(k) is not None
                        }
                return text
            except urllib.error.HTTPError as exc:
                detail = _error_detail(exc)
                fatal = self._fatal_http(exc.code, detail)
                if fatal is not None:
                    raise fatal from None
                last = f"HTTP {exc.code} ({detail})"
                if exc.code not in _RETRYABLE_STATUS:
                    break
                retry_after = _retry_after(exc)
                if retry_after is not None:
                    delay = min(max(delay, retry_after), _MAX_RETRY_AFTER_S)
            except urllib.error.URLError as exc:
                reason = exc.reason
                if isinstance(reason, (TimeoutError, socket.timeout)):
                    last = f"timed out after {self.cfg.timeout_s:g} s"
                elif isinstance(reason, (ConnectionRefusedError, socket.gaierror, OSError)):
                    unreachable += 1
                    last = f"cannot connect ({reason})"
                else:
                    last = f"connection error ({reason})"
            except (TimeoutError, socket.timeout):
                last = f"timed out after {self.cfg.timeout_s:g} s"
            except (ConnectionError, OSError, http.client.HTTPException) as exc:  # reset / closed mid-answer
                last = f"connection dropped ({exc.__class__.__name__}: {exc})"
            except RequestFailed as exc:
                last = str(exc)
            if attempt + 1 < attempts:
                time.sleep(delay * (1.0 + 0.1 * random.random()))
        if unreachable == attempts:
            raise ConfigError(
                f"{self.field}.base_url: cannot reach {self.cfg.base_url} ({last}); start the model server "
                f"(e.g. `vllm serve {self.cfg.model}`) or point base_url at it"
            )
        raise RequestFailed(f"{last} (after {attempts} attempt{'s' if attempts > 1 else ''})")

    # -- many requests -----------------------------------------------------
    def complete_many(self, conversations: Sequence[Sequence[Message]]) -> list[str | None]:
        """Answers in input order, ``None`` where a request failed; at most
        ``concurrency`` requests in flight. A :class:`ConfigError` from any
        request stops the rest and is raised."""
        if not conversations:
            return []

        def one(messages: Sequence[Message]) -> str | None:
            try:
                return self.complete(messages)
            except RequestFailed as exc:
                with self._lock:
                    self.failed += 1
                    self.last_error = str(exc)
                return None

        workers = min(self.cfg.concurrency, len(conversations))
        if workers == 1:
            return [one(m) for m in conversations]
        pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="openai")
        try:
            futures = [pool.submit(one, m) for m in conversations]
            return [f.result() for f in futures]
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _error_detail(exc: urllib.error.HTTPError) -> str:
    try:
        raw = exc.read()[:2000]
    except Exception:  # noqa: BLE001 - the body is only decoration for the message
        raw = b""
    text = raw.decode("utf-8", "replace").strip()
    try:
        data = json.loads(text)
        err = data.get("error", data) if isinstance(data, dict) else data
        if isinstance(err, dict):
            text = str(err.get("message") or err)
        else:
            text = str(err)
    except ValueError:
        pass
    text = " ".join(text.split())
    return (text[:160] + "...") if len(text) > 160 else (text or exc.reason or "no detail")


def _retry_after(exc: urllib.error.HTTPError) -> float | None:
    value = exc.headers.get("Retry-After") if exc.headers else None
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        return None
