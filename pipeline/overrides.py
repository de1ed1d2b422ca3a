"""Applying ``--set section.field=value`` overrides to the frozen dataclass configs of training.

Values arrive as TOML literals, so ``--set method.si_lambda=1`` is the int 1
where the field is a float. Every field enters a run id, and an int 1 hashes
unlike the default 1.0, so the same setting would name a second run; values
are therefore converted to the field's declared type here, and a value of
the wrong kind is refused with the field named.

Why these configs are dataclasses while the stage configs and the tables of
``hyperdcm.toml`` are pydantic models (:mod:`pipeline.strict`): they belong
to the policy and method code, which imports neither pydantic nor the
pipeline's config, so a trained policy is rebuilt from its run directory
(:func:`evaluation.learned_policy.load_run_model`) with NumPy and torch
alone; this module gives their ``--set`` values the conversions pydantic
gives the others.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, TypeVar

from pipeline.errors import ConfigError

T = TypeVar("T")


def _convert(section: str, name: str, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    where = f"{section}.{name}={value!r}"
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"--set {where}: expected a number")
        if not math.isfinite(value):  # every comparison with nan is False: no range check would catch it
            raise ConfigError(f"--set {where}: expected a finite number")
        return float(value)
    if hint is int:
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"--set {where}: expected a whole number")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"--set {where}: expected true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"--set {where}: expected a string (quote it: {name}='...')")
        return value
    args = typing.get_args(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"--set {where}: expected a list, e.g. {name}=[1, 2]")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(section, name, v, args[0]) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"--set {where}: expected a list of {len(args)} values")
        return tuple(_convert(section, name, v, h) for v, h in zip(value, args))
    if origin is dict and len(args) == 2:
        if not isinstance(value, dict):
            raise ConfigError(f"--set {where}: expected a table, e.g. {name}={{A = 0.125}}")
        return {_convert(section, name, k, args[0]): _convert(section, name, v, args[1]) for k, v in value.items()}
    if origin in (typing.Union, types.UnionType) and type(None) in args and len(args) == 2:
        inner = next(a for a in args if a is not type(None))
        return None if value is None else _convert(section, name, value, inner)
    return value  # Literal and the like: checked by the config's own validation


def replace_fields(config: T, section: str, changes: dict[str, Any]) -> T:
    """A copy of the dataclass ``config`` with ``changes``; unknown names and wrong kinds are ConfigErrors."""
    hints = typing.get_type_hints(type(config))
    known = {f.name for f in dataclasses.fields(config)}  # type: ignore[arg-type]
    unknown = sorted(set(changes) - known)
    if unknown:
        raise ConfigError(f"unknown {section} setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    fixed = {k: _convert(section, k, v, hints[k]) for k, v in changes.items()}
    return dataclasses.replace(config, **fixed)  # type: ignore[type-var]
