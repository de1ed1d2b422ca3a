"""A loopback server that speaks enough of the OpenAI chat-completions API for tests.

``POST /v1/chat/completions`` answers in the OpenAI response shape. What it
answers comes from ``responder(body) -> str | int | (int, str)`` (an int is
an HTTP error status; a pair is a status with the error message to send); by default an image request is answered "caption <first 12 hex of
the sha256 of the decoded image bytes>" and a text request "[]". Tests can
also queue per-request behaviour in arrival order (``stub.queue("delay",
1.0)``, ``stub.queue("status", 500)``) and require an API key.

It binds 127.0.0.1 on a free port, serves from a daemon thread, records
every request (body and headers), and stops when the ``with`` block ends.
"""

from __future__ import annotations

import base64
import hashlib
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, TypeVar

Responder = Callable[[dict[str, Any]], "str | int | tuple[int, str]"]
ServerT = TypeVar("ServerT", bound="_LoopbackServer")


def image_bytes(body: dict[str, Any]) -> list[bytes]:
    """The images sent in a chat request (decoded from their data URLs)."""
    out = []
    for m in body.get("messages", []):
        content = m.get("content")
        if isinstance(content, list):
            for part in content:
                if part.get("type") == "image_url":
                    url = part["image_url"]["url"]
                    out.append(base64.b64decode(url.split(",", 1)[1]))
    return out


def user_text(body: dict[str, Any]) -> str:
    """Text of the first user message."""
    for m in body.get("messages", []):
        if m.get("role") == "user":
            c = m.get("content")
            if isinstance(c, str):
                return c
            return "".join(p.get("text", "") for p in c if p.get("type") == "text")
    return ""


def default_responder(body: dict[str, Any]) -> str:
    imgs = image_bytes(body)
    if imgs:
        return "caption " + hashlib.sha256(imgs[0]).hexdigest()[:12]
    return "[]"


class _QuietHandler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - quiet
        pass

    def send_json(self, status: int, body: bytes) -> None:
        try:
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the client gave up (a timeout test), as it should


class _LoopbackServer:
    """Serves :meth:`handler` on 127.0.0.1 at a free port from a daemon thread inside a ``with`` block."""

    _server: ThreadingHTTPServer | None = None
    _thread: threading.Thread | None = None

    def handler(self) -> type[BaseHTTPRequestHandler]:
        raise NotImplementedError

    @property
    def base_url(self) -> str:
        assert self._server is not None
        return f"http://127.0.0.1:{self._server.server_address[1]}/v1"

    def __enter__(self: ServerT) -> ServerT:
        self._server = ThreadingHTTPServer(("127.0.0.1", 0), self.handler())
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._server is not None and self._thread is not None
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)


class OpenAIStub(_LoopbackServer):
    def __init__(self, responder: Responder | None = None, api_key: str | None = None) -> None:
        self.responder: Responder = responder or default_responder
        self.api_key = api_key
        self.requests: list[dict[str, Any]] = []
        self.headers: list[dict[str, str]] = []
        self._script: deque[tuple[str, float]] = deque()
        self._lock = threading.Lock()

    # -- control -----------------------------------------------------------
    def queue(self, action: str, value: float) -> None:
        """Behaviour of the next unscripted request: ("delay", seconds) then answer normally,
        or ("status", code) to answer that HTTP error."""
        assert action in ("delay", "status")
        with self._lock:
            self._script.append((action, value))

    def handler(self) -> type[BaseHTTPRequestHandler]:
        stub = self

        class Handler(_QuietHandler):
            def _send(self, status: int, payload: dict[str, Any]) -> None:
                self.send_json(status, json.dumps(payload).encode())

            def do_POST(self) -> None:  # noqa: N802 - http.server naming
                length = int(self.headers.get("Content-Length", "0"))
                raw = self.rfile.read(length)
                if self.path.rstrip("/") != "/v1/chat/completions":
                    self._send(404, {"error": {"message": f"no route {self.path}"}})
                    return
                if stub.api_key is not None and self.headers.get("Authorization") != f"Bearer {stub.api_key}":
                    self._send(401, {"error": {"message": "invalid api key", "type": "invalid_request_error"}})
                    return
                body = json.loads(raw)
                with stub._lock:
                    stub.requests.append(body)
                    stub.headers.append(dict(self.headers))
                    action = stub._script.popleft() if stub._script else None
                if action is not None and action[0] == "delay":
                    time.sleep(action[1])
                if action is not None and action[0] == "status":
                    self._send(int(action[1]), {"error": {"message": f"scripted {int(action[1])}"}})
                    return
                answer = stub.responder(body)
                if isinstance(answer, tuple):
                    self._send(answer[0], {"error": {"message": answer[1], "type": "BadRequestError"}})
                    return
                if isinstance(answer, int):
                    self._send(answer, {"error": {"message": f"responder said {answer}"}})
                    return
                self._send(
                    200,
                    {
                        "id": f"chatcmpl-{len(stub.requests)}",
                        "object": "chat.completion",
                        "created": 0,
                        "model": body.get("model", ""),
                        "system_fingerprint": "stub-1",
                        "choices": [
                            {"index": 0, "message": {"role": "assistant", "content": answer}, "finish_reason": "stop"}
                        ],
                        "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
                    },
                )

        return Handler


class HostileServer(_LoopbackServer):
    """A loopback HTTP server that misbehaves in one ``mode`` per request, for the client's failure policy.

    Modes: ``("raw", bytes)`` answers 200 with exactly that body (non-object JSON, empty content, ...);
    ``("redirect", url)`` answers 302 to ``url``; ``("trickle", seconds)`` sends headers, then one body
    byte every 0.1 s for ``seconds`` (never longer: the server thread ends); ``("status", (code, bytes))``
    answers that error with that body. Every request's headers and method are recorded.
    """

    def __init__(self, mode: tuple[str, Any]) -> None:
        self.mode = mode
        self.seen: list[tuple[str, str, dict[str, str]]] = []
        #: a trickle ran its whole length (the client waited for all of it)
        self.trickled_to_end = False

    def handler(self) -> type[BaseHTTPRequestHandler]:
        srv = self

        class Handler(_QuietHandler):
            def _any(self) -> None:
                length = int(self.headers.get("Content-Length", "0"))
                if length:
                    self.rfile.read(length)
                srv.seen.append((self.command, self.path, dict(self.headers)))
                kind, value = srv.mode
                try:
                    if kind == "redirect":
                        self.send_response(302)
                        self.send_header("Location", value)
                        self.send_header("Content-Length", "0")
                        self.end_headers()
                    elif kind == "trickle":
                        self.send_response(200)
                        self.send_header("Content-Type", "application/json")
                        self.send_header("Content-Length", "100000")
                        self.end_headers()
                        end = time.monotonic() + value
                        while time.monotonic() < end:
                            self.wfile.write(b" ")
                            self.wfile.flush()
                            time.sleep(0.1)
                        srv.trickled_to_end = True
                        self.close_connection = True
                    else:
                        code, body = (200, value) if kind == "raw" else value
                        self.send_json(code, body)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up, as it should

            do_POST = _any  # noqa: N815
            do_GET = _any  # noqa: N815

        return Handler


def chat_answer(content: Any) -> bytes:
    """A 200 body in the OpenAI shape with ``content`` as the message content."""
    return json.dumps({"choices": [{"index": 0, "message": {"role": "assistant", "content": content}}]}).encode()
