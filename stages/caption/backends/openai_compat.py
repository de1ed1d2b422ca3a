"""Captions from an OpenAI-compatible chat-completions server (vLLM, SGLang,
Ollama, LM Studio, ...): one request per frame, the frame as a base64
``data:`` URL, at most ``concurrency`` requests in flight."""

from __future__ import annotations

from typing import Any

from stages.caption.config import OpenAICaptionConfig
from stages.llm_client.openai_client import OpenAIChatClient, image_data_url

WHERE = "stages.caption.openai"


class OpenAICaptioner:
    name = "openai"

    def __init__(self, config: OpenAICaptionConfig) -> None:
        self.cfg = config
        self.client = OpenAIChatClient(config, WHERE)

    def describe_info(self) -> dict[str, Any]:
        info: dict[str, Any] = {
            "backend": self.name,
            "model": self.cfg.model,
            "base_url": self.cfg.base_url,
            "prompt": self.cfg.prompt,
        }
        if self.client.served:
            info["served"] = dict(self.client.served)
        info["served_model_changes"] = self.client.served_changes
        if self.client.served_other:
            info["served_other_model"] = self.client.served_other
        info["http_attempts"] = self.client.attempts
        if self.client.last_error:
            info["last_error"] = self.client.last_error
        return info

    def _messages(self, image: bytes) -> list[dict[str, Any]]:
        return [
            {
                "role": "user",
                "content": [
                    {"type": "text", "text": self.cfg.prompt},
                    {"type": "image_url", "image_url": {"url": image_data_url(image)}},
                ],
            }
        ]

    def caption_batch(self, images: list[bytes]) -> list[str | None]:
        answers = self.client.complete_many([self._messages(b) for b in images])
        return [None if a is None else a.strip() for a in answers]

    def close(self) -> None:
        pass
