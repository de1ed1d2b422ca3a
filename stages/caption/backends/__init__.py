"""Caption backends; :func:`make_backend` builds the one a config selects.

Backend modules are imported only when selected, so the heuristic default
never imports torch or opens a socket.
"""

from __future__ import annotations

from stages.caption.backends.base import CaptionBackend
from stages.caption.config import CaptionConfig


def make_backend(config: CaptionConfig) -> CaptionBackend:
    if config.backend == "heuristic":
        from stages.caption.backends.heuristic import HeuristicCaptioner

        return HeuristicCaptioner(config.heuristic)
    if config.backend == "transformers":
        from stages.caption.backends.hf import HFCaptioner

        return HFCaptioner(config.transformers)
    if config.backend == "vllm":
        from stages.caption.backends.vllm import VLLMCaptioner

        return VLLMCaptioner(config.vllm)
    from stages.caption.backends.openai_compat import OpenAICaptioner

    return OpenAICaptioner(config.openai)
