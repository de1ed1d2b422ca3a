"""The ``vllm`` triples backend: an LLM on vLLM through Ray Data (``ray.data.llm``).

The prompt, the tolerant parser and the one retry are those of the other LLM
backends (:class:`~stages.triples.backends.base.LLMExtractor`); the answers
come from vLLM engines that Ray Data runs on the cluster's GPUs (a retry
round is a second job). See :mod:`stages.llm_client.ray_vllm`.
"""

from __future__ import annotations

from typing import Any

from stages.llm_client.ray_vllm import RayVLLMClient
from stages.triples.backends.base import LLMExtractor, TripleResult
from stages.triples.config import VLLMTriplesConfig


class VLLMTripleBackend:
    name = "vllm"

    def __init__(self, config: VLLMTriplesConfig, max_triples: int) -> None:
        self.cfg = config
        self.client = RayVLLMClient(
            config, "stages.triples", config.max_tokens, chat_template_kwargs=config.chat_template_kwargs
        )
        self.extractor = LLMExtractor(config, self.client.complete_many, max_triples)

    def triples_batch(self, captions: list[str]) -> list[TripleResult]:
        return self.extractor.triples_batch(captions)

    def describe_info(self) -> dict[str, Any]:
        return {"backend": self.name, **self.client.info(), "prompt": self.cfg.prompt, **self.extractor.info()}

    def close(self) -> None:
        pass
