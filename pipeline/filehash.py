"""Content digests of source files, with a state table to skip re-hashing.

Recordings are often many GB. Like DVC's state table, we remember
(device, inode, size, mtime_ns, ctime_ns) -> sha256 per machine, so an
unchanged file is hashed once. The ctime is there because a tool can write a
file in place and set its mtime back (``touch -r``, rsync's ``--times``), but
nothing can set the ctime back: every write or ``utime`` moves it. The table lives on local disk (``HYPERDCM_STATE_DIR`` or the
user cache dir), not in the shared store: device and inode numbers mean
nothing on another machine, and SQLite locking is unreliable over NFS.
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
import time
import warnings
from pathlib import Path

from pipeline.errors import SourceError
from pipeline.plan_reads import saw_file, saw_tree

_CHUNK = 8 << 20  # 8 MiB reads keep hashlib (which releases the GIL) near disk speed
_SETUP_WAIT_S = 30.0


def default_state_dir() -> Path:
    env = os.environ.get("HYPERDCM_STATE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hyperdcm-pipe"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    buf = bytearray(_CHUNK)
    view = memoryview(buf)
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(buf):
            h.update(view[:n])
    return h.hexdigest()


def tree_files(root: Path) -> tuple[list[Path], list[Path]]:
    """The files under ``root`` (as ``root / relative path``) and the folders walked, symbolic links to
    folders followed.

    A recording folder is often assembled from links (``ln -s /data/run7 scene/run7``), and the
    readers follow them (``Path.is_dir`` does), so a digest that stopped at a link would miss frames
    decode reads: a changed linked trajectory kept its key, and two folders differing only there
    shared one entry. ``Path.rglob`` before Python 3.13 does not descend into links, hence this walk.
    A link back up the tree (a loop) is not followed; unreadable folders are skipped, as ``rglob``
    skips them (the readers cannot see into them either). Without links to folders the result is
    exactly ``rglob``'s (links to files were always followed), so such folders keep their digests.
    """
    files: list[Path] = []
    folders: list[Path] = []
    try:
        st = root.stat()
    except OSError:
        return files, folders
    # (folder, identities of it and its ancestors): only a link back up the tree is a loop; two links
    # to one folder are two trajectories to the readers, so both are walked
    pending: list[tuple[Path, frozenset[tuple[int, int]]]] = [(root, frozenset({(st.st_dev, st.st_ino)}))]
    while pending:
        folder, above = pending.pop()
        try:
            entries = list(os.scandir(folder))
        except OSError:
            continue
        for entry in entries:
            path = folder / entry.name
            try:
                if entry.is_dir():  # follows a link, as the readers do
                    st = entry.stat()
                    ident = (st.st_dev, st.st_ino)
                    if ident in above:
                        continue
                    folders.append(path)
                    pending.append((path, above | {ident}))
                elif entry.is_file():
                    files.append(path)
            except OSError:
                continue
    return files, folders


class FileDigests:
    """sha256 of files, memoised by (st_dev, st_ino, st_size, st_mtime_ns, st_ctime_ns).

    The table is only a memo: when it cannot be used (a damaged file, a disk
    that refuses locks) files are hashed every time, with one warning, and the
    run goes on.
    """

    def __init__(self, state_dir: Path | None = None) -> None:
        self._dir = state_dir or default_state_dir()
        self._db: sqlite3.Connection | None = None
        self._unusable = False

    def _open(self) -> sqlite3.Connection:
        self._dir.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(self._dir / "filehash.sqlite", timeout=_SETUP_WAIT_S, isolation_level=None)
        # Processes that start together race to switch a new file to WAL; SQLite answers the losers
        # "database is locked" at once, without waiting out the busy timeout, so wait here.
        deadline = time.monotonic() + _SETUP_WAIT_S
        pause = 0.01
        while True:
            try:
                db.execute("PRAGMA journal_mode=WAL")
                # digests2: the identity gained the ctime; rows of the old table (without it) are never read
                db.execute(
                    "CREATE TABLE IF NOT EXISTS digests2 (dev INTEGER, ino INTEGER, size INTEGER, mtime_ns INTEGER,"
                    " ctime_ns INTEGER, sha256 TEXT NOT NULL, PRIMARY KEY (dev, ino, size, mtime_ns, ctime_ns))"
                )
                return db
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc) or time.monotonic() > deadline:
                    db.close()
                    raise
                time.sleep(pause)
                pause = min(pause * 2, 0.5)

    def _table(self) -> sqlite3.Connection | None:
        if self._db is None and not self._unusable:
            try:
                self._db = self._open()
            except (sqlite3.Error, OSError) as exc:
                self._give_up(exc)
        return self._db

    def _give_up(self, exc: Exception) -> None:
        self._unusable = True
        self.close()
        in_the_way = next((p for p in (self._dir, *self._dir.parents) if p.exists() and not p.is_dir()), None)
        fix = (
            f"{in_the_way} is a file, not a folder: point HYPERDCM_STATE_DIR at a directory to get the memo back"
            if in_the_way is not None
            else "Delete that file (or set HYPERDCM_STATE_DIR to a local directory) to get the memo back"
        )
        warnings.warn(
            f"{self._dir / 'filehash.sqlite'}: file digest memo unusable ({exc}); hashing recordings every run. {fix}",
            RuntimeWarning,
            stacklevel=3,
        )

    def _recall(self, ident: tuple[int, int, int, int, int]) -> str | None:
        db = self._table()
        if db is None:
            return None
        try:
            row = db.execute(
                "SELECT sha256 FROM digests2 WHERE dev=? AND ino=? AND size=? AND mtime_ns=? AND ctime_ns=?", ident
            ).fetchone()
        except sqlite3.Error as exc:
            self._give_up(exc)
            return None
        return row[0] if row else None

    def _remember(self, ident: tuple[int, int, int, int, int], digest: str) -> None:
        db = self._table()
        if db is None:
            return
        try:
            db.execute("INSERT OR REPLACE INTO digests2 VALUES (?,?,?,?,?,?)", (*ident, digest))
        except sqlite3.Error as exc:
            self._give_up(exc)

    def digest(self, path: Path) -> tuple[str, int]:
        """Return (sha256 hex, size) of ``path``."""
        saw_file(path)
        try:
            st = path.stat()
        except FileNotFoundError:
            raise SourceError(f"{path}: recording not found; fix its path in hyperdcm.toml") from None
        if not path.is_file():
            raise SourceError(f"{path}: is not a file; recordings are files (a NoMaD processed folder is keyed by its files)")
        ident = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
        known = self._recall(ident)
        if known is not None:
            return known, st.st_size
        digest = sha256_file(path)
        # A file modified while we hashed it would be recorded under a stale identity.
        after = path.stat()
        if (after.st_mtime_ns, after.st_ctime_ns) == (st.st_mtime_ns, st.st_ctime_ns):
            self._remember(ident, digest)
        return digest, st.st_size

    def tree_digest(self, root: Path) -> tuple[str, int]:
        """Digest of a directory: sha256 over sorted (relative path, file digest) pairs.

        Linked sub-folders are followed (see :func:`tree_files`): the readers follow them.
        """
        if not root.is_dir():
            raise SourceError(f"{root}: is not a directory")
        h = hashlib.sha256()
        total = 0
        found, folders = tree_files(root)
        saw_tree(root, folders)
        files = sorted(found)
        if not files:
            raise SourceError(f"{root}: directory is empty; point the scene at a folder with recordings")
        for p in files:
            d, size = self.digest(p)
            total += size
            h.update(p.relative_to(root).as_posix().encode() + b"\0" + d.encode() + b"\n")
        return h.hexdigest(), total

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
