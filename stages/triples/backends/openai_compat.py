"""Triples from an OpenAI-compatible chat-completions server."""

from __future__ import annotations

from typing import Any

from stages.llm_client.openai_client import OpenAIChatClient
from stages.triples.answer_schema import request_fields
from stages.triples.backends.base import LLMExtractor, TripleResult
from stages.triples.config import OpenAITriplesConfig

WHERE = "stages.triples.openai"


class OpenAITripleBackend:
    name = "openai"

    def __init__(self, config: OpenAITriplesConfig, max_triples: int) -> None:
        self.cfg = config
        self.client = OpenAIChatClient(
            config,
            WHERE,
            schema_fields=request_fields(config.structured),
            schema_fallback=config.structured == "auto",
            schema_setting=f"{WHERE}.structured",
        )
        # auto: the server may ignore the schema silently (transformers serve does), so answers are read tolerantly
        strict = config.structured not in ("auto", "off")
        self.extractor = LLMExtractor(config, self.client.complete_many, max_triples, strict=lambda: strict)

    def triples_batch(self, captions: list[str]) -> list[TripleResult]:
        return self.extractor.triples_batch(captions)

    def describe_info(self) -> dict[str, Any]:
        info: dict[str, Any] = {
            "backend": self.name,
            "model": self.cfg.model,
            "base_url": self.cfg.base_url,
            "prompt": self.cfg.prompt,
            "structured": self.cfg.structured,
            "schema_sent": bool(self.client.schema_fields),
            "schema_dropped": self.client.schema_dropped,
            "http_attempts": self.client.attempts,
            **self.extractor.info(),
        }
        if self.client.served:
            info["served"] = dict(self.client.served)
        info["served_model_changes"] = self.client.served_changes
        if self.client.served_other:
            info["served_other_model"] = self.client.served_other
        if self.client.last_error:
            info["last_error"] = self.client.last_error
        if self.client.schema_error:
            info["schema_error"] = self.client.schema_error
        return info

    def close(self) -> None:
        pass
