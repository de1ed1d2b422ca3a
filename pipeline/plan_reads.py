"""What a command read from disk while planning, so a rerun can tell by ``stat`` alone that none of it changed.

Planning a run hashes recordings, globs patterns, reads the config and
looks up store entries. Each of those places reports what it looked at
here (:func:`saw_file`, :func:`saw_glob`, :func:`saw_listing`) while a
:func:`recording` block is open; outside one the calls cost a list check.
A :class:`PlanReads` is then the complete list of the plan's inputs on
disk, the way ninja's deps log or Bazel's action cache list an action's
inputs: :func:`unchanged` re-stats every file (device, inode, size,
mtime_ns, ctime_ns: the identity the file-digest table already trusts),
re-runs every glob and re-lists every directory, and answers True only when
all of it is exactly as recorded. A file that was absent must still be absent.

A stat cannot see a change made within the clock tick of the stat itself
(Git's "racily clean" files): a same-size rewrite in that tick keeps every
time. A tick is a second on ext3, HFS+, FAT and many NFS servers. The
record keeps a file whose ctime was that close to the command's start (or
later) as never matching (:meth:`PlanReads.mark_racy`), so the next call
plans in full and records it settled.

Recording more than the output depends on only costs a replay; recording
less would replay a stale answer, so a new place that reads a file while
planning must report it. Standard library only: the rerun check
(:mod:`pipeline.rerun_memo`) imports this before anything heavy.
"""

from __future__ import annotations

import glob
import os
import stat
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

#: how close to its stat a change can fall and leave no trace: two ticks of a kernel clock (HZ >= 100) ...
_FINE_TICK_NS = 20_000_000
#: ... or, where the filesystem keeps whole seconds (ns part 0), FAT's two
_COARSE_TICK_NS = 2_000_000_000
#: the last element of a recorded identity that no stat returns: it was looked at within its tick
RACY = "racy"


def racy(ctime_ns: int, at_ns: int) -> bool:
    """True when a change made after ``at_ns`` could show ``ctime_ns`` (its tick had not ended, or the file
    is newer: changed later, or stamped by a clock ahead of ours, as an NFS server's may be)."""
    tick = _COARSE_TICK_NS if ctime_ns % 1_000_000_000 == 0 else _FINE_TICK_NS
    return at_ns - ctime_ns < tick


def file_identity(path: str | os.PathLike[str]) -> list[int] | None:
    """(st_dev, st_ino, st_size, st_mtime_ns, st_ctime_ns), or None for a path that does not exist."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):  # missing, or not to be looked up (a loop of links, a name too long, a NUL)
        return None
    ident: list[int | str] = [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]
    if stat.S_ISFIFO(st.st_mode):  # a pipe's stat says nothing of what the next writer sends
        ident.append(RACY)
    return ident  # type: ignore[return-value]


def _listing(directory: str | os.PathLike[str]) -> list[str] | None:
    try:
        return sorted(os.listdir(directory))
    except (FileNotFoundError, NotADirectoryError):
        return None


@dataclass
class PlanReads:
    """Files (with their identity), glob patterns (with their matches) and directories (with their names) read."""

    files: dict[str, list[int | str] | None] = field(default_factory=dict)
    globs: dict[str, list[str]] = field(default_factory=dict)
    listings: dict[str, list[str] | None] = field(default_factory=dict)

    def add_files(self, paths: Iterable[str | os.PathLike[str]]) -> None:
        for p in paths:
            self.files[os.path.abspath(p)] = file_identity(p)  # type: ignore[assignment]

    def mark_racy(self, since_ns: int) -> None:
        """Make every file that changed after ``since_ns`` (or within a clock tick before it) never match a
        stat again: it was looked at after ``since_ns``, maybe in the tick of a change a stat cannot tell
        from the next one."""
        for path, ident in self.files.items():
            if ident is not None and ident[-1] != RACY and racy(int(ident[4]), since_ns):
                self.files[path] = [*ident, RACY]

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
    """``glob.glob(pattern)`` gave ``matches``: a new or removed match changes the answer.

    The file the pattern names literally is looked at too: a reader that takes an existing file named
    with brackets as that file (``run [1].mcap``, :meth:`pipeline.config.LoadedConfig.recordings`)
    answers differently once one appears, and ``glob`` never matches it.
    """
    if _open:
        found = sorted(str(m) for m in matches)
        for reads in _open:
            reads.globs[pattern] = found
            reads.add_files([pattern])


def saw_listing(directory: str | os.PathLike[str]) -> None:
    """The names in ``directory`` (or its absence) entered the answer.

    The folder's identity is kept too: a caller may list after it walked (:func:`saw_tree`), and a name
    that arrived in between is in the listing but not in the answer; its arrival moved the folder's
    ctime past the command's start, which :meth:`PlanReads.mark_racy` never vouches for.
    """
    if _open:
        key, names = os.path.abspath(directory), _listing(directory)
        for reads in _open:
            reads.add_files([directory])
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
        if (ident is not None and ident[-1] == RACY) or file_identity(path) != ident:
            return False
    for pattern, found in reads.globs.items():
        if sorted(glob.glob(pattern)) != found:
            return False
    for directory, names in reads.listings.items():
        if _listing(directory) != names:
            return False
    return True
