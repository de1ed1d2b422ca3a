"""The console script: a repeated ``run`` or ``status`` is answered from its record before typer loads.

See :mod:`pipeline.rerun_memo`. Everything else, and every invocation the
record cannot vouch for, goes to :func:`cli.app.main`.
"""

from __future__ import annotations

import sys


def main() -> None:
    from pipeline.rerun_memo import replay

    if replay(sys.argv[1:]):
        return
    from cli.app import main as full_command

    full_command()
