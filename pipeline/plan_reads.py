"""What a command read from disk while planning, so a rerun can tell by ``stat`` alone that none of it changed.

Planning a run hashes recordings, globs patterns, reads the config and
looks up store entries. Each of those places reports what it looked at
here (:func:`saw_file`, :func:`saw_glob`, :func:`saw_listing`) while a
:func:`recording` block is open; outside one the calls cost a list check.
A :class:`PlanReads` is then the complete list of the plan's inputs on
disk, the way ninja's deps log or Bazel's action cache list an action's
inputs: :func:`unchanged` re-stats every file (device, inode, size,
mtime_ns: the identity the file-digest table already trusts), re-runs
every glob and re-lists every directory, and answers True only when all
of it is exactly as recorded. A file that was absent must still be absent.

Recording more than the output depends on only costs a replay; recording
less would replay a stale answer, so a new place that reads a file while
planning must report it. Standard library only: the rerun check
(:mod:`pipeline.rerun_memo`) imports this before anything heavy.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

def file_identity(path: str | os.PathLike[str]) -> list[int] | None:
    """(st_dev, st_ino, st_size, st_mtime_ns, st_ctime_ns), or None for a path that does not exist."""
    try:
        st = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return None
    return [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]


def _listing(directory: str | os.PathLike[str]) -> list[str] | None:
    try:
        return sorted(os.listdir(directory))
    except (FileNotFoundError, NotADirectoryError):
        return None


@dataclass
class PlanReads:
    """Files (with their identity), glob patterns (with their matches) and directories (with their names) read."""

    files: dict[str, list[int] | None] = field(default_factory=dict)
    globs: dict[str, list[str]] = field(default_factory=dict)
    listings: dict[str, list[str] | None] = field(default_factory=dict)

    def add_files(self, paths: Iterable[str | os.PathLike[str]]) -> None:
        for p in paths:
            self.files[os.path.abspath(p)] = file_identity(p)

    def to_dict(self) -> dict[str, object]:
        return {"files": self.files, "globs": self.globs, "listings": self.listings}

    @classmethod
    def from_dict(cls, data: dict) -> PlanReads:
        return cls(dict(data["files"]), dict(data["globs"]), dict(data["listings"]))


_open: list[PlanReads] = []


@contextmanager
def recording() -> Iterator[PlanReads]:
    """Collect every read reported inside the block (nested blocks each get all of them)."""
    reads = PlanReads()
    _open.append(reads)
    try:
        yield reads
    finally:
        _open.remove(reads)


def saw_file(path: str | os.PathLike[str]) -> None:
    """``path`` was read, stat-ed or found missing; its identity now is what the answer depends on."""
    for reads in _open:
        reads.add_files([path])


def saw_glob(pattern: str, matches: Iterable[str]) -> None:
    """``glob.glob(pattern)`` gave ``matches``: a new or removed match changes the answer."""
    if _open:
        found = sorted(str(m) for m in matches)
        for reads in _open:
            reads.globs[pattern] = found


def saw_listing(directory: str | os.PathLike[str]) -> None:
    """The names in ``directory`` (or its absence) entered the answer."""
    if _open:
        key, names = os.path.abspath(directory), _listing(directory)
        for reads in _open:
            reads.listings[key] = names


def saw_tree(root: Path, folders: Iterable[Path] | None = None) -> None:
    """Every directory under ``root`` was walked (a file added anywhere below changes the answer).

    ``folders``: the ones walked, when the walk followed links (:func:`pipeline.filehash.tree_files`);
    default every real sub-folder.
    """
    if _open:
        saw_listing(root)
        for d in folders if folders is not None else (p for p in root.rglob("*") if p.is_dir()):
            saw_listing(d)


def unchanged(reads: PlanReads) -> bool:
    """True when every recorded file, glob and directory is exactly as it was."""
    for path, ident in reads.files.items():
        if file_identity(path) != ident:
            return False
    for pattern, found in reads.globs.items():
        if sorted(glob.glob(pattern)) != found:
            return False
    for directory, names in reads.listings.items():
        if _listing(directory) != names:
            return False
    return True
