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
    """True for ``int``, ``float`` and their optional/union forms that do not also admit ``bool``."""
    if annotation in (int, float):
        return True
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return bool(args) and all(a in (int, float) for a in args)
    if typing.get_origin(annotation) is typing.Annotated:
        return _takes_only_numbers(typing.get_args(annotation)[0])
    return False


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid")

    @field_validator("*", mode="before")
    @classmethod
    def _no_boolean_for_a_number(cls, value: Any, info: ValidationInfo) -> Any:
        if isinstance(value, bool) and info.field_name is not None:
            field = cls.model_fields.get(info.field_name)
            if field is not None and _takes_only_numbers(field.annotation):
                raise ValueError("expected a number, not a boolean")
        return value
