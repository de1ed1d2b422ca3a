"""Plain Python values for everything that is written as JSON.

Stages compute with numpy, and a numpy integer or float that reaches
``json.dumps`` is a crash at commit time (after all the work is done), or,
with ``default=str``, a string where a number was meant. Manifests, reports,
result files and stage counters pass through :func:`plain` instead, so the
type of a value never depends on which code path produced it.
"""

from __future__ import annotations

import operator
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any


def plain(value: Any) -> Any:
    """``value`` with numpy scalars/arrays, tuples and paths turned into JSON's own types (recursively)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)  # also turns bool-like int subclasses into int
    if isinstance(value, float):
        return float(value)
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        items = sorted(value, key=repr) if isinstance(value, (set, frozenset)) else value
        return [plain(v) for v in items]
    if isinstance(value, PurePath):
        return str(value)
    tolist = getattr(value, "tolist", None)  # numpy scalars and arrays, without importing numpy here
    if callable(tolist):
        return plain(tolist())
    raise TypeError(f"{type(value).__name__} value {value!r} cannot be written as JSON")


def count_value(n: Any) -> int:
    """A counter increment as a Python int (numpy integers accepted; a float is refused: a count is whole)."""
    return operator.index(n)
