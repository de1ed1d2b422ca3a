"""The ``vllm`` caption backend: a VLM on vLLM through Ray Data (``ray.data.llm``).

Same request as the ``openai`` backend (the prompt and the frame as a JPEG
data URL, OpenAI chat format), answered by vLLM engines that Ray Data runs
on the cluster's GPUs. See :mod:`stages.llm_client.ray_vllm`.
"""

from __future__ import annotations

from typing import Any

from stages.caption.config import VLLMCaptionConfig
from stages.llm_client.openai_client import image_data_url
from stages.llm_client.ray_vllm import RayVLLMClient


class VLLMCaptioner:
    name = "vllm"

    def __init__(self, config: VLLMCaptionConfig) -> None:
        self.cfg = config
        self.client = RayVLLMClient(config, "stages.caption", config.max_tokens, has_image=True)

    def caption_batch(self, images: list[bytes]) -> list[str | None]:
        convs = [
            [
                {
                    "role": "user",
                    "content": [
                        {"type": "text", "text": self.cfg.prompt},
                        {"type": "image_url", "image_url": {"url": image_data_url(b)}},
                    ],
                }
            ]
            for b in images
        ]
        return [None if a is None else a.strip() for a in self.client.complete_many(convs)]

    def describe_info(self) -> dict[str, Any]:
        return {"backend": self.name, **self.client.info(), "prompt": self.cfg.prompt}

    def close(self) -> None:
        pass
