"""Config of the ``triples`` stage: ``[stages.triples]`` plus one sub-table per backend.

.. code-block:: toml

    [stages.triples]
    backend = "rules"                 # or "transformers", "openai", "vllm" (ray.data.llm)

    [stages.triples.openai]
    base_url = "http://localhost:8000/v1"
    model = "Qwen/Qwen3-8B"
    extra_body = { chat_template_kwargs = { enable_thinking = false } }

As for caption, only the selected backend's table is part of the resolved
config (and so of the key).
"""

from __future__ import annotations

from typing import Any

from pydantic import Field, field_validator

from pipeline.stage import StageConfig, unkeyed
from stages.llm_client.batch_config import LLMBatchConfig
from stages.llm_client.hf import HFModelConfig
from stages.llm_client.openai_settings import OpenAIEndpointConfig
from stages.llm_client.ray_vllm import VLLMEngineConfig
from stages.llm_client.selection import BackendSpec
from stages.triples.answer_schema import PromptStructured, Structured
from stages.triples.vocab import PREDICATES

DEFAULT_LLM = "Qwen/Qwen3-8B"
CAPTION_SLOT = "{caption}"

_EXAMPLE_ANSWER = (
    '{"triples": [{"subject": "chair", "predicate": "left of", "object": "table"}, '
    '{"subject": "plant", "predicate": "on", "object": "table"}, '
    '{"subject": "table", "predicate": "in", "object": "kitchen"}]}'
)
# the answer's shape and predicates as answer_schema() states them, so a backend that sends no schema
# (structured = "off", vLLM offline) asks for what a schema-constrained one gets, containment included
DEFAULT_PROMPT = (
    "Extract the spatial relations stated in this image caption as subject, predicate, object triples. "
    "Subjects and objects are short object, room or area names (one noun, e.g. chair, table, floor, kitchen). "
    f"The predicate is one of: {', '.join(PREDICATES)} ('in': the subject is inside the object, a room, area "
    "or piece of furniture; 'part of': the subject is a part of the object). Answer with one JSON object only, "
    "for example "
    + _EXAMPLE_ANSWER
    + ', or {"triples": []} when the caption states no relation.\n\nCaption: '
    + CAPTION_SLOT
)
DEFAULT_RETRY_PROMPT = (
    'That answer could not be read. Reply with only a JSON object {"triples": [...]} of '
    '{"subject", "predicate", "object"} objects, or {"triples": []} if the caption states no relation.'
)

class RulesConfig(StageConfig):
    keep_modifiers: bool = Field(
        False, description="Keep colour/size words in entities ('red chair'); default keeps the head noun ('chair')."
    )


class TriplePrompts(StageConfig):
    """The two messages an LLM backend sends."""

    prompt: str = Field(DEFAULT_PROMPT, description="User message; {caption} is replaced by the caption.")
    retry_prompt: str = Field(
        DEFAULT_RETRY_PROMPT, min_length=1, description="Follow-up message after an unreadable answer."
    )

    @field_validator("prompt")
    @classmethod
    def _caption_slot(cls, value: str) -> str:
        if CAPTION_SLOT not in value:
            raise ValueError(f"must contain {CAPTION_SLOT} where the caption goes")
        return value


class HFTriplesConfig(HFModelConfig, TriplePrompts):
    model: str = Field(DEFAULT_LLM, description="Causal LM: hub id or local folder.")
    max_new_tokens: int = Field(256, ge=1, le=32768)
    structured: PromptStructured = Field(
        "auto",
        description="generate() cannot enforce a schema, so: auto appends the answer's JSON schema to the prompt "
        "and reads answers tolerantly; prompt appends it and accepts JSON answers only; off sends the prompt as written.",
    )
    chat_template_kwargs: dict[str, Any] = Field(
        default_factory=lambda: {"enable_thinking": False},
        description="Extra variables for the chat template (Qwen3: enable_thinking).",
    )


class OpenAITriplesConfig(OpenAIEndpointConfig, TriplePrompts):
    model: str = Field(DEFAULT_LLM, description="Model name as the server knows it.")
    max_tokens: int = Field(512, ge=1, le=32768)
    structured: Structured = Field(
        "auto",
        description="Answer schema in the request: json_schema (response_format; a refusal is a config error), "
        "guided (vLLM >= 0.12 structured_outputs), guided_json (older vLLM), auto (response_format, dropped with a "
        "warning when the server refuses it), off (none).",
    )


class VLLMTriplesConfig(VLLMEngineConfig, TriplePrompts):
    """vLLM engines inside Ray Data (``ray.data.llm``); needs ``ray[data,llm]`` and GPUs."""

    model: str = Field(DEFAULT_LLM, description="Causal LM: hub id or local folder.")
    max_tokens: int = Field(512, ge=1, le=32768)
    chat_template_kwargs: dict[str, Any] = Field(
        default_factory=lambda: {"enable_thinking": False},
        description="Extra variables for the chat template (Qwen3: enable_thinking).",
    )


class TriplesSettings(LLMBatchConfig):
    """``[stages.triples]`` less its backends. Unparsable answers are results (``parsed = false``), not failures:
    only no answer, or answers that only echo the prompt or its placeholders, count against max_failed_fraction."""

    max_triples: int = Field(64, ge=1, le=10_000, description="Triples kept per frame (first ones win).")
    # captions are short and repeat: larger shards than caption's
    shard_size: int = unkeyed(
        1024, ge=1, le=1_000_000, description="Distinct captions per journal shard: work lost at most on a crash."
    )


#: How LLM answers are read (stages/triples/llm_output.py, answer_checks.py); the rules backend does not read them.
#: 2: a relation word named as a thing ("on" on "near") is a placeholder, a prompt under eight words is
#: echo-tested (both were stored as readings), and an instance label is its category ("chair 2" is "chair",
#: where the whole triple was dropped)
LLM_ANSWERS_VERSION = 2

#: the triple backends, one row each; a new backend is its module (settings class, backend class) plus a row here
TRIPLE_BACKENDS: tuple[BackendSpec, ...] = (
    BackendSpec("rules", RulesConfig, "stages.triples.backends.base:RulesBackend", note="offline default"),
    BackendSpec("transformers", HFTriplesConfig, "stages.triples.backends.hf:HFTripleBackend", keyed_model=True, version=LLM_ANSWERS_VERSION),
    BackendSpec("openai", OpenAITriplesConfig, "stages.triples.backends.openai_compat:OpenAITripleBackend", version=LLM_ANSWERS_VERSION),
    BackendSpec(
        "vllm", VLLMTriplesConfig, "stages.triples.backends.vllm:VLLMTripleBackend", keyed_model=True, distributed=False,
        note="vLLM via ray.data.llm", version=LLM_ANSWERS_VERSION,
    ),
)  # fmt: skip

#: ``[stages.triples]``: TriplesSettings, ``backend`` and one table per row of TRIPLE_BACKENDS
TriplesConfig = TriplesSettings.with_backends("TriplesConfig", __name__, TRIPLE_BACKENDS, "rules")
