"""Content digests of source files, with a state table to skip re-hashing.

Recordings are often many GB. Like DVC's state table, we remember
(device, inode, size, mtime_ns) -> sha256 per machine, so an unchanged file
is hashed once. The table lives on local disk (``HYPERDCM_STATE_DIR`` or the
user cache dir), not in the shared store: device and inode numbers mean
nothing on another machine, and SQLite locking is unreliable over NFS.
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
from pathlib import Path

from pipeline.errors import SourceError

_CHUNK = 8 << 20  # 8 MiB reads keep hashlib (which releases the GIL) near disk speed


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


class FileDigests:
    """sha256 of files, memoised by (st_dev, st_ino, st_size, st_mtime_ns)."""

    def __init__(self, state_dir: Path | None = None) -> None:
        self._dir = state_dir or default_state_dir()
        self._db: sqlite3.Connection | None = None

    def _conn(self) -> sqlite3.Connection:
        if self._db is None:
            self._dir.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self._dir / "filehash.sqlite", timeout=30, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS digests (dev INTEGER, ino INTEGER, size INTEGER,"
                " mtime_ns INTEGER, sha256 TEXT NOT NULL, PRIMARY KEY (dev, ino, size, mtime_ns))"
            )
        return self._db

    def digest(self, path: Path) -> tuple[str, int]:
        """Return (sha256 hex, size) of ``path``."""
        try:
            st = path.stat()
        except FileNotFoundError:
            raise SourceError(f"{path}: recording not found; fix its path in hyperdcm.toml") from None
        if not path.is_file():
            raise SourceError(f"{path}: is not a file; recordings are files (a NoMaD processed folder is keyed by its files)")
        ident = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        db = self._conn()
        row = db.execute(
            "SELECT sha256 FROM digests WHERE dev=? AND ino=? AND size=? AND mtime_ns=?", ident
        ).fetchone()
        if row:
            return row[0], st.st_size
        digest = sha256_file(path)
        # A file modified while we hashed it would be recorded under a stale identity.
        if path.stat().st_mtime_ns == st.st_mtime_ns:
            db.execute("INSERT OR REPLACE INTO digests VALUES (?,?,?,?,?)", (*ident, digest))
        return digest, st.st_size

    def tree_digest(self, root: Path) -> tuple[str, int]:
        """Digest of a directory: sha256 over sorted (relative path, file digest) pairs."""
        if not root.is_dir():
            raise SourceError(f"{root}: is not a directory")
        h = hashlib.sha256()
        total = 0
        files = sorted(p for p in root.rglob("*") if p.is_file())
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
