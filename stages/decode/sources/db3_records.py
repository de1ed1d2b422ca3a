"""Reading a damaged ROS 2 ``.db3`` (SQLite) bag.

A ``.db3`` cut short (copy interrupted, disk full) cannot be opened: its
header still declares the full page count, so SQLite reports "database disk
image is malformed" before reading anything. Recovery copies the readable
bytes into a temporary file (whole pages only), marks the header's page
count as stale (SQLite then takes the size from the file), and reads the
``topics`` and ``messages`` tables with plain SQL, row by row where a page
is missing, until the rows run out. The temporary copy is removed on close;
it costs disk space the size of the damaged file, once, in the temporary
folder (``TMPDIR``): a bag of tens of GB does not fit everywhere, so the free
space is checked before the copy starts, and a full disk is said to be one.
"""

from __future__ import annotations

import errno
import shutil
import sqlite3
import struct
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import SourceError, StoreError

_BATCH = 512
#: free space the copy leaves in the temporary folder, so that it never fills the disk other writers share
SPARE_BYTES = 64 << 20
_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


@dataclass
class Db3Stats:
    messages: int = 0
    messages_lost: int = 0
    stopped_at_id: int | None = None
    last_time: int | None = None
    problems: list[str] = field(default_factory=list)


class Db3Recovery:
    """Rows of a damaged rosbag2 sqlite3 file, through a patched temporary copy."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._dir = tempfile.mkdtemp(prefix="hyperdcm-db3-")
        self.copy = Path(self._dir) / "recovered.db3"
        try:
            self._make_copy()
            self.db = sqlite3.connect(f"file:{self.copy}?mode=ro", uri=True)
            self.topics: dict[int, tuple[str, str]] = {
                int(i): (str(name), str(typ)) for i, name, typ in self.db.execute("SELECT id, name, type FROM topics")
            }
        except StoreError:
            self.close()
            raise
        except (sqlite3.DatabaseError, OSError, struct.error) as err:
            self.close()
            raise SourceError(
                f"{path}: the ROS 2 bag is damaged beyond recovery ({err}): even its topic table is unreadable"
            ) from None
        self.stats = Db3Stats()

    def _make_copy(self) -> None:
        with open(self.path, "rb") as src:
            head = bytearray(src.read(100))
            if len(head) < 100 or not head.startswith(b"SQLite format 3\x00"):
                raise OSError("not an SQLite file")
            (page,) = struct.unpack(">H", head[16:18])
            page = 65536 if page == 1 else page
            size = src.seek(0, 2)
            whole = (size // page) * page
            free = shutil.disk_usage(self._dir).free
            if whole + SPARE_BYTES > free:
                raise self._no_room(whole, f"{free / 2**20:.0f} MiB are free there")
            src.seek(0)
            try:
                with open(self.copy, "wb") as dst:
                    remaining = whole
                    while remaining > 0:
                        buf = src.read(min(remaining, 8 << 20))
                        if not buf:
                            break
                        dst.write(buf)
                        remaining -= len(buf)
                    # "version-valid-for" != change counter: the header page count is not trusted
                    (counter,) = struct.unpack(">I", head[24:28])
                    dst.seek(92)
                    dst.write(struct.pack(">I", (counter + 1) & 0xFFFFFFFF))
            except OSError as err:
                if err.errno in _FULL:  # another writer took the space meanwhile
                    raise self._no_room(whole, err.strerror or "the disk is full") from None
                raise

    def _no_room(self, need: int, why: str) -> StoreError:
        return StoreError(
            f"{self.path}: reading this damaged ROS 2 bag needs a temporary copy of its readable "
            f"{need / 2**20:.0f} MiB (plus {SPARE_BYTES >> 20} MiB to spare) in {Path(self._dir).parent}, and {why}; "
            f"free space there or set TMPDIR to a folder on a disk with room, then rerun"
        )

    def close(self) -> None:
        db = getattr(self, "db", None)
        if db is not None:
            db.close()
            self.db = None  # type: ignore[assignment]
        shutil.rmtree(self._dir, ignore_errors=True)

    def rows(self, with_data: set[int], data_all: bool = False) -> Iterator[tuple[int, int, int, bytes | None]]:
        """(id, topic_id, timestamp, data or None) in id order; data only for topics in ``with_data``."""
        last = -(2**63)
        while True:
            try:
                batch = self.db.execute(
                    "SELECT id, topic_id, timestamp FROM messages WHERE id > ? ORDER BY id LIMIT ?", (last, _BATCH)
                ).fetchall()
            except sqlite3.DatabaseError:
                batch = self._one_by_one(last)
            if not batch:
                return
            if not all(isinstance(r[0], int) and r[0] > last for r in batch):
                # a damaged index hands back rows it already gave (or no ids): stop rather than loop
                self.stats.stopped_at_id = last
                return
            for rid, tid, ts in batch:
                last = rid
                if not (isinstance(tid, int) and isinstance(ts, int)):  # a damaged row (NULL or text in an integer column)
                    self.stats.messages_lost += 1
                    continue
                data = None
                if data_all or tid in with_data:
                    try:
                        row = self.db.execute("SELECT data FROM messages WHERE id = ?", (rid,)).fetchone()
                        data = bytes(row[0]) if row is not None else None
                    except sqlite3.DatabaseError:
                        data = None
                    if data is None:
                        self.stats.messages_lost += 1
                        continue
                self.stats.messages += 1
                if self.stats.last_time is None or ts > self.stats.last_time:
                    self.stats.last_time = ts
                yield int(rid), int(tid), int(ts), data

    def _one_by_one(self, last: int) -> list[tuple[int, int, int]]:
        """The next readable row after ``last``, jumping over ids on unreadable pages (counted lost)."""
        for jump in (0, 1, 16, 256, 4096, 65536, 1 << 20):
            try:
                row = self.db.execute(
                    "SELECT id, topic_id, timestamp FROM messages WHERE id > ? ORDER BY id LIMIT 1", (last + jump,)
                ).fetchone()
            except sqlite3.DatabaseError:
                continue
            if row is None:
                if jump:
                    self.stats.stopped_at_id = last
                return []
            if jump:  # rowids of a rosbag2 messages table are consecutive
                self.stats.messages_lost += int(row[0]) - last - 1
            return [row]
        self.stats.stopped_at_id = last
        return []

    def declared_messages(self) -> int | None:
        """Message count from the bag's own metadata (the ``metadata`` table of v9 files, or
        ``metadata.yaml`` next to the file), if it survived."""
        texts: list[str] = []
        try:
            texts += [str(r[0]) for r in self.db.execute("SELECT metadata FROM metadata")]
        except sqlite3.DatabaseError:
            pass
        yaml = self.path.parent / "metadata.yaml"
        if yaml.is_file():
            try:
                texts.append(yaml.read_text())
            except OSError:
                pass
        for text in texts:
            for line in text.splitlines():
                if line.startswith("message_count:"):
                    try:
                        return int(line.split(":", 1)[1])
                    except ValueError:
                        break
        return None

    def data(self, rid: int) -> bytes | None:
        try:
            row = self.db.execute("SELECT data FROM messages WHERE id = ?", (rid,)).fetchone()
        except sqlite3.DatabaseError:
            return None
        return bytes(row[0]) if row is not None else None
