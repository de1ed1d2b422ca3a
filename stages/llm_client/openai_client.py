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
* 400/422 naming the answer-schema fields the client was given
  (``schema_fields``: ``response_format``, vLLM's ``structured_outputs``...):
  with ``schema_fallback`` the fields are dropped for the rest of the run and
  the request is sent again at once without them (counted in
  ``schema_dropped``, the server's words in ``schema_error``); without it
  :class:`ConfigError` naming ``schema_setting``, the setting to change;
* timeouts, dropped connections, 408/409/429 and 5xx: retried up to
  ``max_retries`` times with exponential backoff (``Retry-After`` honoured,
  capped), then the request fails;
* connection refused / unknown host on every attempt: the server is not
  there -> :class:`ConfigError` naming ``base_url``;
* a redirect (3xx) -> :class:`ConfigError` naming where it points: redirects
  are never followed, so the API key never reaches another origin and a POST
  never turns into a body-less GET;
* a 200 without usable content (not a JSON object, no choices, empty or
  non-text content, more than ``max_answer_bytes``): a failed attempt,
  retried like a 5xx, never an empty "good" answer;
* ``timeout_s`` bounds the whole attempt (connect, headers and body), so a
  server that trickles bytes cannot hang the stage.

A failed request comes back as ``None`` from :meth:`OpenAIChatClient.complete_many`,
so one bad frame does not sink a batch; the stage decides what a failure
means (see :mod:`stages.llm_client.resumable`).
"""

from __future__ import annotations

import functools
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

from pipeline.errors import ConfigError
from stages.llm_client.answer_length import too_long
from stages.llm_client.openai_settings import OpenAIEndpointConfig

Message = dict[str, Any]
_RETRYABLE_STATUS = {408, 409, 425, 429, 500, 502, 503, 504}
_MAX_RETRY_AFTER_S = 60.0


class RequestFailed(Exception):
    """One request gave no usable answer after its retries."""


class _Deadline:
    """Shuts down the sockets of one attempt when its time is up, wherever the read is blocked."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.expired = False
        self._socks: list[socket.socket] = []
        self._lock = threading.Lock()
        self._timer = threading.Timer(seconds, self._cut)
        self._timer.daemon = True

    def watch(self, sock: socket.socket) -> None:
        with self._lock:
            self._socks.append(sock)
            if self.expired:
                self._shutdown(sock)

    @staticmethod
    def _shutdown(sock: socket.socket) -> None:
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def _cut(self) -> None:
        with self._lock:
            self.expired = True
            for sock in self._socks:
                self._shutdown(sock)

    def __enter__(self) -> _Deadline:
        self._timer.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._timer.cancel()


class _Watched:
    """Mixed into an ``http.client`` connection: its socket is handed to the attempt's deadline."""

    sock: socket.socket

    def __init__(self, *args: Any, deadline: _Deadline, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[call-arg]
        self._deadline = deadline

    def connect(self) -> None:
        super().connect()  # type: ignore[misc]
        self._deadline.watch(self.sock)


class _WatchedHTTPConnection(_Watched, http.client.HTTPConnection):
    pass


class _WatchedHTTPSConnection(_Watched, http.client.HTTPSConnection):
    pass


class _WatchedHTTPHandler(urllib.request.HTTPHandler):
    def __init__(self, deadline: _Deadline) -> None:
        super().__init__()
        self._deadline = deadline

    def http_open(self, req: urllib.request.Request) -> http.client.HTTPResponse:
        return self.do_open(functools.partial(_WatchedHTTPConnection, deadline=self._deadline), req)  # type: ignore[arg-type]


class _WatchedHTTPSHandler(urllib.request.HTTPSHandler):
    def __init__(self, deadline: _Deadline) -> None:
        super().__init__()
        self._deadline = deadline

    def https_open(self, req: urllib.request.Request) -> http.client.HTTPResponse:
        return self.do_open(functools.partial(_WatchedHTTPSConnection, deadline=self._deadline), req, context=self._context)  # type: ignore[arg-type, attr-defined]


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    """A 3xx comes back as an HTTPError: following it could send the API key to another origin."""

    def redirect_request(self, *args: Any, **kwargs: Any) -> None:
        return None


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
    """The answer's text; :class:`RequestFailed` when there is none to use."""
    content = message.get("content") if isinstance(message, dict) else None
    if isinstance(content, list):  # some servers return content parts
        content = "".join(p["text"] for p in content if isinstance(p, dict) and isinstance(p.get("text"), str))
    if not isinstance(content, str):
        raise RequestFailed(f"the answer's message has no text content (content is {type(content).__name__})")
    if not content.strip():
        raise RequestFailed("the answer's message content is empty")
    return content


class OpenAIChatClient:
    """Thread-safe; one instance per stage run. ``field`` is the config table
    the settings came from (``stages.caption.openai``), used in error messages."""

    def __init__(
        self,
        config: OpenAIEndpointConfig,
        field: str,
        schema_fields: dict[str, Any] | None = None,
        schema_fallback: bool = False,
        schema_setting: str = "",
    ) -> None:
        self.cfg = config
        self.field = field
        #: request fields that constrain the answer to a JSON schema; {} once a server refused them (fallback)
        self.schema_fields: dict[str, Any] = dict(schema_fields or {})
        self.schema_fallback = schema_fallback
        self.schema_setting = schema_setting
        #: requests sent again without the schema fields, and what the server said about them
        self.schema_dropped = 0
        self.schema_error = ""
        self.url = config.base_url + "/chat/completions"
        self._key = os.environ.get(config.api_key_env) or None
        if self._key is not None and not (self._key.isascii() and self._key.isprintable()):
            # an HTTP header cannot carry it, and the library's error would print the key itself
            raise ConfigError(
                f"environment variable {config.api_key_env} ({self.field}.api_key_env) holds a line break, a control or a "
                "non-ASCII character; an API key is one line of ASCII: export it again"
            )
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
        #: answers that named another model than the first answer did, and the last such name: a server
        #: swapped mid-run would mix two models' answers under one entry key
        self.served_changes = 0
        self.served_other = ""

    # -- one request -------------------------------------------------------
    def _post(self, body: bytes) -> dict[str, Any]:
        req = urllib.request.Request(self.url, data=body, headers=self._headers, method="POST")
        with self._lock:
            self.attempts += 1
        limit = self.cfg.max_answer_bytes
        with _Deadline(self.cfg.timeout_s) as deadline:
            opener = urllib.request.build_opener(_NoRedirect, _WatchedHTTPHandler(deadline), _WatchedHTTPSHandler(deadline))
            try:
                with opener.open(req, timeout=self.cfg.timeout_s) as resp:
                    raw = resp.read(limit + 1)
            except urllib.error.HTTPError as exc:
                if deadline.expired:
                    raise TimeoutError from None
                exc.detail = _error_detail(exc)  # type: ignore[attr-defined]  # read while the deadline still holds
                raise
            except (OSError, http.client.HTTPException):
                if deadline.expired:
                    raise TimeoutError from None
                raise
            if deadline.expired:  # a shut-down socket reads as a short answer, not an error
                raise TimeoutError
        if len(raw) > limit:
            raise RequestFailed(f"the answer is longer than {self.field}.max_answer_bytes = {limit}")
        try:
            data = json.loads(raw)
        except ValueError:
            raise RequestFailed(f"the server answered with something that is not JSON: {raw[:120]!r}") from None
        except RecursionError:  # json's own error for "[[[[..." a thousand deep: a broken answer, not a crash
            raise RequestFailed(f"the server answered JSON nested too deep to read: {raw[:60]!r}") from None
        if not isinstance(data, dict):
            raise RequestFailed(f"the server answered JSON that is not an object: {raw[:120]!r}")
        return data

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

    def _body(self, messages: Sequence[Message], schema: dict[str, Any]) -> bytes:
        payload: dict[str, Any] = {
            "model": self.cfg.model,
            "messages": list(messages),
            "max_tokens": self.cfg.max_tokens,
            "temperature": self.cfg.temperature,
        }
        payload.update(schema)
        payload.update(self.cfg.extra_body)  # the user's own fields win
        return json.dumps(payload).encode()

    def _refuses_schema(self, code: int, detail: str, schema: dict[str, Any]) -> bool:
        if not schema or code not in (400, 422):
            return False
        low = detail.lower()
        return any(w in low for w in (*schema, "json_schema", "structured output", "guided"))

    def _schema_refused(self, detail: str) -> None:
        """The server said no to the schema fields: drop them (fallback) or stop with the setting to change."""
        if not self.schema_fallback:
            raise ConfigError(
                f"{self.field}: {self.url} refused the answer schema ({detail}); this server does not take "
                f"{'/'.join(self.schema_fields) or 'the schema fields'}: set {self.schema_setting} = \"auto\" (send it, "
                "drop it when refused), \"guided\" (vLLM's structured_outputs) or \"off\""
            )
        with self._lock:
            if self.schema_fields:
                self.schema_fields = {}
                self.schema_error = detail
            self.schema_dropped += 1

    def complete(self, messages: Sequence[Message]) -> str:
        """The assistant text for ``messages``; raises :class:`RequestFailed` or :class:`ConfigError`."""
        schema = self.schema_fields
        body = self._body(messages, schema)
        unreachable = 0
        last = ""
        attempts = self.cfg.max_retries + 1
        made = attempt = 0
        while attempt < attempts:
            made += 1
            delay = self.cfg.backoff_s * (2**attempt)
            try:
                data = self._post(body)
                choices = data.get("choices")
                choice = choices[0] if isinstance(choices, list) and choices else None
                if not isinstance(choice, dict):
                    raise RequestFailed(f"no choices in the answer: {str(data)[:160]}")
                text = _message_text(choice.get("message"))
                overlong = too_long(text, self.cfg.max_tokens, f"{self.field}.max_tokens")
                if overlong:
                    raise RequestFailed(overlong)
                with self._lock:
                    if not self.served:
                        self.served = {
                            k: str(data[k]) for k in ("model", "system_fingerprint") if data.get(k) is not None
                        }
                    elif data.get("model") is not None and str(data["model"]) != self.served.get("model", str(data["model"])):
                        self.served_changes += 1
                        self.served_other = str(data["model"])
                return text
            except urllib.error.HTTPError as exc:
                if 300 <= exc.code < 400:
                    where = exc.headers.get("Location", "?") if exc.headers else "?"
                    raise ConfigError(
                        f"{self.field}.base_url: {self.url} answered HTTP {exc.code}, a redirect to {where}; "
                        "redirects are not followed for API calls (they would carry the API key and lose the request body): "
                        "set base_url to the address the server really answers at"
                    ) from None
                detail = getattr(exc, "detail", None) or _error_detail(exc)
                fatal = self._fatal_http(exc.code, detail)
                if fatal is not None:
                    raise fatal from None
                if self._refuses_schema(exc.code, detail, schema):
                    self._schema_refused(detail)
                    schema = {}
                    body = self._body(messages, schema)
                    continue  # at once, and not one of the retries: the plain request has not been tried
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
            attempt += 1
        if unreachable == made:
            raise ConfigError(
                f"{self.field}.base_url: cannot reach {self.cfg.base_url} ({last}); start the model server "
                f"(e.g. `vllm serve {self.cfg.model}`) or point base_url at it"
            )
        raise RequestFailed(f"{last} (after {made} attempt{'s' if made > 1 else ''})")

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
        raw = exc.read(2000)
    except Exception:  # noqa: BLE001 - the body is only decoration for the message
        raw = b""
    text = raw.decode("utf-8", "replace").strip()
    try:
        data = json.loads(text)
        err = data.get("error", data.get("detail", data)) if isinstance(data, dict) else data
        if isinstance(err, dict):
            text = str(err.get("message") or err.get("detail") or json.dumps(err))
        elif isinstance(err, list):  # FastAPI's validation errors: [{"loc": [...], "msg": "..."}]
            text = "; ".join(str(e.get("msg", e)) if isinstance(e, dict) else str(e) for e in err)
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
