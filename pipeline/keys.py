"""Content keys: sha256 over canonical JSON.

A key depends only on values (stage name, code version, resolved config,
output schema version, the keys of the inputs or the digest of the source
file), never on paths, mtimes, object identity or the Python hash seed, so
two processes on two machines compute the same key for the same work.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import PurePath
from typing import Any

KEY_FORMAT = 1  # bump if the recipe below changes: every key changes with it


def _normalise(value: Any, where: str) -> Any:
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{where}: {value!r} cannot be part of a key (not finite)")
        # Integral floats hash like ints so `2` and `2.0` in a TOML file agree.
        return int(value) if value.is_integer() else value
    if isinstance(value, PurePath):
        return value.as_posix()
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{where}: mapping key {k!r} is not a string")
            out[k] = _normalise(v, f"{where}.{k}")
        return out
    if isinstance(value, (Sequence, set, frozenset)) and not isinstance(value, (bytes, bytearray)):
        items = sorted(value) if isinstance(value, (set, frozenset)) else value
        return [_normalise(v, f"{where}[{i}]") for i, v in enumerate(items)]
    if hasattr(value, "model_dump"):  # pydantic model
        return _normalise(value.model_dump(mode="json"), where)
    raise ValueError(f"{where}: value of type {type(value).__name__} cannot be part of a key")


def canonical_json(value: Any) -> str:
    """Sorted keys, no whitespace, UTF-8 kept, floats by repr."""
    return json.dumps(_normalise(value, "$"), sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def content_key(payload: Mapping[str, Any]) -> str:
    body = canonical_json({"key_format": KEY_FORMAT, **payload})
    return hashlib.sha256(body.encode("utf-8")).hexdigest()


def entry_key(
    *,
    stage: str,
    code_version: str,
    config: Mapping[str, Any],
    schema_version: int,
    input_keys: Mapping[str, str],
    source_digest: str | None = None,
    extras: Mapping[str, Any] | None = None,
) -> str:
    """The key of one stage output. The arguments are everything it depends on."""
    return content_key(
        {
            "stage": stage,
            "code_version": code_version,
            "config": config,
            "schema_version": schema_version,
            "inputs": dict(input_keys),
            "source": source_digest,
            "extras": dict(extras or {}),
        }
    )
