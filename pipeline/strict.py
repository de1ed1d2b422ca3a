"""The base of every settings model: unknown keys are errors, and so are booleans given for numbers.

pydantic takes ``true`` for ``1`` (and ``1.0``) because ``bool`` is an ``int``
in Python, so ``rate_hz = true`` would decode at 1 Hz without a word. Every
config table of the project (stage configs, ``[store]``, ``[executor]``, ...)
derives from :class:`StrictModel`, which refuses that at load.
"""

from __future__ import annotations

import types
import typing
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator


def _takes_only_numbers(annotation: Any) -> bool:
    """True for ``int``, ``float`` and their optional/union forms (also with string ``Literal`` choices,
    as ``int | Literal["auto"]``) that do not also admit ``bool``."""
    if annotation in (int, float):
        return True
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        numbers = [a for a in args if typing.get_origin(a) is not typing.Literal]
        choices = [v for a in args if typing.get_origin(a) is typing.Literal for v in typing.get_args(a)]
        return bool(numbers) and all(_takes_only_numbers(a) for a in numbers) and not any(isinstance(v, bool) for v in choices)
    if origin is typing.Annotated:
        return _takes_only_numbers(typing.get_args(annotation)[0])
    return False


def _booleans_for_numbers(annotation: Any, value: Any) -> bool:
    """Whether ``value`` puts a boolean where ``annotation`` wants a number, also inside lists and dicts."""
    if isinstance(value, bool):
        return _takes_only_numbers(annotation)
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        return _booleans_for_numbers(args[0], value)
    if origin in (typing.Union, types.UnionType):
        return all(_booleans_for_numbers(a, value) for a in args if a is not type(None))
    if origin in (list, tuple, set, frozenset) and isinstance(value, (list, tuple)) and args:
        items = args[:1] if origin is not tuple or args[-1] is Ellipsis or len(args) == 1 else args
        return any(_booleans_for_numbers(items[min(i, len(items) - 1)], v) for i, v in enumerate(value))
    if origin is dict and isinstance(value, dict) and len(args) == 2:
        return any(_booleans_for_numbers(args[1], v) for v in value.values())
    return False


class StrictModel(BaseModel):
    # allow_inf_nan: nan passes every range constraint (its comparisons are all False)
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_boolean_for_a_number(cls, value: Any, info: ValidationInfo) -> Any:
        if info.field_name is not None and isinstance(value, (bool, list, tuple, dict)):
            field = cls.model_fields.get(info.field_name)
            if field is not None and _booleans_for_numbers(field.annotation, value):
                raise ValueError("expected a number, not a boolean")
        return value
