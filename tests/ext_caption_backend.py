"""A caption backend brought by one module (tests/test_extension_points.py registers it):
every image gets the configured sentence."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from pipeline.stage import StageConfig
from stages.llm_client.selection import BackendSpec


class ConstantCaptionConfig(StageConfig):
    sentence: str = Field("a red chair is left of an orange table.", min_length=1)


class ConstantCaptioner:
    name = "constant"

    def __init__(self, config: ConstantCaptionConfig) -> None:
        self.sentence = config.sentence

    def caption_batch(self, images: list[bytes]) -> list[str | None]:
        return [self.sentence for _ in images]

    def describe_info(self) -> dict[str, Any]:
        return {"backend": self.name, "model": "constant", "prompt": self.sentence}

    def close(self) -> None:
        pass


BACKEND = BackendSpec("constant", ConstantCaptionConfig, "tests.ext_caption_backend:ConstantCaptioner")
