"""The settings of an OpenAI-compatible endpoint, apart from its client so that planning imports no HTTP stack.

The client is :mod:`stages.llm_client.openai_client`; a config names the
server and the request fields here, and only a stage that runs the backend
imports the client.
"""

from __future__ import annotations

import math
from typing import Any

from pydantic import Field, field_validator

from pipeline.stage import StageConfig, unkeyed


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
    timeout_s: float = unkeyed(120.0, gt=0, description="Deadline of one attempt: connect, headers and the whole answer.")
    max_answer_bytes: int = unkeyed(
        2 << 20, ge=1024, le=1 << 30, description="Longest HTTP answer accepted; a longer one is a failed attempt."
    )
    max_retries: int = unkeyed(3, ge=0, le=20, description="Retries of a timed-out or 5xx request.")
    backoff_s: float = unkeyed(1.0, ge=0, le=600, description="First retry delay; doubles per retry.")

    @field_validator("base_url")
    @classmethod
    def _http_url(cls, value: str) -> str:
        v = value.strip().rstrip("/")
        if not (v.startswith("http://") or v.startswith("https://")):
            raise ValueError("must start with http:// or https://, e.g. http://localhost:8000/v1")
        from urllib.parse import urlsplit

        try:  # checked here, not by the first request: a port that is no number failed every frame as "unreachable"
            parts = urlsplit(v)
            parts.port  # noqa: B018 -- reading it validates it
        except ValueError as exc:
            raise ValueError(f"not a valid URL ({exc}), e.g. http://localhost:8000/v1") from None
        if not parts.hostname or any(c.isspace() or not c.isprintable() for c in v):
            raise ValueError("not a valid URL (no host, or a space or control character in it), e.g. http://localhost:8000/v1")
        return v

    @field_validator("extra_body")
    @classmethod
    def _json_fields(cls, value: dict[str, Any]) -> dict[str, Any]:
        # the fields go into the request's JSON body as written: a TOML date or time, which JSON has no
        # type for, failed every request deep in the client instead of at config load
        def check(v: Any, where: str) -> None:
            if isinstance(v, dict):
                for k, item in v.items():
                    check(item, f"{where}.{k}")
            elif isinstance(v, list):
                for i, item in enumerate(v):
                    check(item, f"{where}[{i}]")
            elif isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{where} is {v}, which JSON has no number for; leave the field out or write a finite number")
            elif not (v is None or isinstance(v, (str, bool, int, float))):
                raise ValueError(
                    f"{where} is a {type(v).__name__}, which a JSON request body cannot carry; write it as a string, e.g. \"1979-05-27\""
                )

        for key, item in value.items():
            check(item, key)
        return value
