"""The one check of a string option with a fixed set of values (``--format``)."""

from __future__ import annotations

from collections.abc import Sequence

import typer


def one_of(value: str, choices: Sequence[str], option: str = "--format") -> str:
    """``value`` when it is one of ``choices``, else a usage error (exit 2).

    Why every command checks: a typo such as ``--format yaml`` would otherwise get the
    default's output with exit 0, and a script expecting JSON would parse a table.
    """
    if value not in choices:
        raise typer.BadParameter(f"'{value}' is not one of {', '.join(choices)}", param_hint=option)
    return value
