"""Triple backends; :func:`make_backend` builds the one a config selects (imported only when selected)."""

from __future__ import annotations

from stages.triples.backends.base import TripleBackend
from stages.triples.config import TriplesConfig


def make_backend(config: TriplesConfig) -> TripleBackend:
    if config.backend == "rules":
        from stages.triples.backends.base import RulesBackend

        return RulesBackend(config.rules, config.max_triples)
    if config.backend == "transformers":
        from stages.triples.backends.hf import HFTripleBackend

        return HFTripleBackend(config.transformers, config.max_triples)
    if config.backend == "vllm":
        from stages.triples.backends.vllm import VLLMTripleBackend

        return VLLMTripleBackend(config.vllm, config.max_triples)
    from stages.triples.backends.openai_compat import OpenAITripleBackend

    return OpenAITripleBackend(config.openai, config.max_triples)
