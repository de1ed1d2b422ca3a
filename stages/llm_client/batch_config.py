"""The settings every LLM-batch stage (caption, triples) shares, over its table of backends."""

from __future__ import annotations

from pipeline.stage import unkeyed
from stages.llm_client.selection import BackendChoice


class LLMBatchConfig(BackendChoice):
    """Journal shards, the failure limit and the quality warning of an LLM-batch stage
    (:class:`stages.llm_client.batch_stage.LLMBatchStage`); none of them changes a row, so none is keyed."""

    shard_size: int = unkeyed(
        256, ge=1, le=1_000_000, description="Distinct inputs per journal shard: work lost at most on a crash."
    )
    max_failed_fraction: float = unkeyed(
        0.01,
        ge=0.0,
        le=1.0,
        description="Commit only when at most this fraction of distinct inputs failed (no usable answer from the "
        "backend, or answers that only repeated the prompt); otherwise stop with an error, keeping finished shards, "
        "so a rerun retries just the failures.",
    )
    quality_warn_above: float = unkeyed(
        0.5,
        ge=0.0,
        le=1.0,
        description="Warn (in the manifest and on the run's summary line) when a quality share of the entry "
        "(empty answers, answers that only repeat the prompt, ...) is above this.",
    )
