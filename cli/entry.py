"""The console script: a repeated ``run`` or ``status`` is answered from its record before typer loads.

See :mod:`pipeline.rerun_memo`. Everything else, and every invocation the
record cannot vouch for, goes to :func:`cli.app.main`.
"""

from __future__ import annotations

import sys


def _reader_went_away() -> None:
    """stdout's reader closed it (``| head``): stop quietly with exit 1, as click and rich do for the full command.

    stdout is pointed at /dev/null first, or the interpreter's own flush at exit
    would hit the closed pipe again and print "Exception ignored ... BrokenPipeError".
    """
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # no stdout file descriptor to point anywhere: nothing left to flush either
        pass
    sys.exit(1)


def main() -> None:
    from pipeline.rerun_memo import replay

    try:
        answered = replay(sys.argv[1:])
    except BrokenPipeError:
        _reader_went_away()  # exits
        return
    if answered:
        return
    from cli.app import main as full_command

    full_command()
