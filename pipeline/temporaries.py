"""Writer-unique temporary files (beside a run's checkpoints, a simulator recording), and the removal of a dead writer's.

A file is written to a temporary name and renamed into place, so a
reader never sees a torn file. A writer killed with SIGKILL cannot remove
its temporary; the name carries the host and pid so that the next run on
that host can tell a dead writer's leftover from a live writer's file.
"""

from __future__ import annotations

import os
import socket
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from pipeline.locks import pid_alive


def temporary_beside(path: Path) -> Path:
    return path.with_name(f".{path.name}.{socket.gethostname()}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")


def write_atomic(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """``write`` the file into a temporary of this writer's own beside ``path``, fsync it, rename it into place.

    Readers see the old file or the whole new one; a failed write leaves neither a half file nor its temporary.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_beside(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def remove_dead_writers_temporaries(directory: Path) -> int:
    """Remove the temporaries that writers on this host no longer running left in ``directory``; how many."""
    host = socket.gethostname()
    removed = 0
    for tmp in directory.glob(".*.tmp"):
        parts = tmp.name.rsplit(".", 3)  # [".<name>.<host>", pid, hex, "tmp"]
        if len(parts) != 4 or not (parts[0].endswith(f".{host}") and parts[1].isdigit()) or pid_alive(int(parts[1])):
            continue  # another host's, an unknown name, or a live writer's
        tmp.unlink(missing_ok=True)
        removed += 1
    return removed
