"""vLLM batch inference through Ray Data (``ray.data.llm``): the ``vllm`` backend.

``backend = "vllm"`` (caption and triples) sends every conversation of a job
through a ``ray.data.llm`` processor built on :class:`vLLMEngineProcessorConfig`:
Ray Data starts ``concurrency`` vLLM engine replicas on the cluster's GPUs,
streams the rows through chat templating, tokenisation, the engine and
detokenisation, and the answers come back here in row order. Decoding is
greedy (temperature 0, seeded).

The engine is a different implementation from ``transformers``' generate(),
so its answers can differ: it is a backend of its own, and its model,
revision, dtype, prompt and token budget are part of the entry key; engine
sizing (``engine_kwargs``, ``concurrency``, ``batch_size``,
``accelerator_type``) is not.

Each job loads the model once; a stage sends ``job_size`` distinct items per
job, and each finished job is one journal shard. The stage runs in the
driver (``BatchStage.distributed`` is False): Ray Data distributes the work.

Needs ``pip install 'ray[data,llm]'`` (which brings vLLM) and GPUs; both are
detected when the backend is built, with a one-line error saying what is
missing. Nothing here is imported unless ``backend = "vllm"`` is selected.
"""

from __future__ import annotations

import importlib.util
import json
from typing import Any

from pydantic import Field, field_validator

from pipeline.errors import ConfigError
from pipeline.stage import StageConfig, unkeyed

Message = dict[str, Any]
INSTALL_HINT = "pip install 'ray[data,llm]>=2.44,<3' (it installs vLLM; vLLM needs a GPU)"


class VLLMEngineConfig(StageConfig):
    """One model on vLLM inside Ray Data; shared by the caption and triples ``vllm`` tables."""

    model: str = Field(description="Hub id or local folder (vLLM's model_source).")
    revision: str | None = Field(None, description="Hub branch, tag or commit.")
    dtype: str = Field("auto", description="vLLM dtype (auto, bfloat16, float16, float32): changes the answers.")
    seed: int = Field(0, description="Sampling seed (decoding is greedy).")
    engine_kwargs: dict[str, Any] = unkeyed(
        default_factory=dict,
        description="More vLLM engine arguments: tensor_parallel_size, max_model_len, gpu_memory_utilization, "
        "enable_prefix_caching... (not in the key: keep settings that change answers, such as quantization, "
        "in a keyed field or a new model id).",
    )
    concurrency: int = unkeyed(1, ge=1, le=1024, description="vLLM engine replicas (data parallel).")
    batch_size: int = unkeyed(32, ge=1, le=1 << 16, description="Rows per engine batch.")
    accelerator_type: str | None = unkeyed(None, description="GPU type the engines need, e.g. 'H100'.")
    job_size: int = unkeyed(
        100_000, ge=1, le=1 << 30, description="Distinct items per Ray Data job: one model load, one journal shard."
    )

    @field_validator("engine_kwargs")
    @classmethod
    def _no_keyed_settings(cls, v: dict[str, Any]) -> dict[str, Any]:
        # engine_kwargs is not keyed but is passed last to the engine: a dtype (seed, revision,
        # model) there would change the answers of an entry whose key records the field's value
        shadowed = sorted(set(v) & _KEYED_ENGINE_FIELDS)
        if shadowed:
            raise ValueError(
                f"{', '.join(shadowed)} must not be set in engine_kwargs (which is not part of the entry key): set the "
                f"keyed field{'s' if len(shadowed) > 1 else ''} {', '.join(shadowed)} of this table instead"
            )
        return v


#: engine arguments the keyed fields above set
_KEYED_ENGINE_FIELDS = frozenset({"model", "dtype", "seed", "revision"})


def vllm_available() -> bool:
    try:
        return all(importlib.util.find_spec(m) is not None for m in ("ray", "vllm"))
    except (ImportError, ValueError):
        return False


def _version(dist: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def _engine_kwargs(cfg: VLLMEngineConfig) -> dict[str, Any]:
    kw: dict[str, Any] = {"dtype": cfg.dtype, "seed": cfg.seed}
    if cfg.revision:
        kw["revision"] = cfg.revision
    return {**kw, **cfg.engine_kwargs}


class RayVLLMClient:
    """``complete_many(conversations) -> answers`` as one ``ray.data.llm`` job."""

    def __init__(
        self,
        cfg: VLLMEngineConfig,
        where: str,
        max_tokens: int,
        has_image: bool = False,
        chat_template_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not vllm_available():
            raise ConfigError(f"{where}.backend = 'vllm' runs vLLM through ray.data.llm, which is not installed here: {INSTALL_HINT}")
        self.cfg = cfg
        self.where = where
        self.max_tokens = max_tokens
        self.has_image = has_image
        self.chat_template_kwargs = dict(chat_template_kwargs or {})
        self.jobs = 0
        self.failed = 0
        self.last_error = ""

    def _processor(self) -> Any:
        from ray.data.llm import build_processor, vLLMEngineProcessorConfig

        cfg = self.cfg
        kwargs: dict[str, Any] = {
            "model_source": cfg.model,
            "engine_kwargs": _engine_kwargs(cfg),
            "concurrency": cfg.concurrency,
            "batch_size": cfg.batch_size,
            "should_continue_on_error": True,  # a failed row comes back with __inference_error__
        }
        if cfg.accelerator_type:
            kwargs["accelerator_type"] = cfg.accelerator_type
        if self.has_image:
            kwargs["prepare_multimodal_stage"] = {"enabled": True, "chat_template_content_format": "openai"}
        config = vLLMEngineProcessorConfig(**kwargs)
        sampling = {"temperature": 0.0, "max_tokens": self.max_tokens, "seed": cfg.seed}

        def preprocess(row: dict[str, Any]) -> dict[str, Any]:
            return {"idx": row["idx"], "messages": json.loads(row["conversation"]), "sampling_params": sampling}

        builder: dict[str, Any] = {}
        if self.chat_template_kwargs:
            builder["chat_template_kwargs"] = self.chat_template_kwargs
        return build_processor(config, preprocess=preprocess, builder_kwargs=builder or None)

    def complete_many(self, conversations: list[list[Message]]) -> list[str | None]:
        """One answer per conversation, in order; None where the engine failed on it."""
        if not conversations:
            return []
        import ray.data

        ds = ray.data.from_items([{"idx": i, "conversation": json.dumps(c)} for i, c in enumerate(conversations)])
        out: list[str | None] = [None] * len(conversations)
        seen = [False] * len(conversations)
        for row in self._processor()(ds).iter_rows():
            i = int(row["idx"])
            if seen[i]:  # a retried block's copy
                continue
            seen[i] = True
            err = row.get("__inference_error__")
            if err:
                self.failed += 1
                self.last_error = str(err)
                continue
            out[i] = str(row.get("generated_text") or "")
        lost = seen.count(False)
        if lost:  # None as for a failed row; counted, or vllm_failed would understate the failures
            self.failed += lost
            self.last_error = f"{lost} of {len(conversations)} rows came back from ray.data.llm without an answer"
        self.jobs += 1
        return out

    def info(self) -> dict[str, Any]:
        info: dict[str, Any] = {
            "model": self.cfg.model,
            "revision": self.cfg.revision,
            "dtype": self.cfg.dtype,
            "engine": "vllm via ray.data.llm",
            "vllm": _version("vllm"),
            "ray": _version("ray"),
            "vllm_jobs": self.jobs,
            "vllm_failed": self.failed,
        }
        if self.last_error:
            info["last_error"] = self.last_error
        return info
