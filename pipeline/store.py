"""The content-addressed artifact store.

Layout (nothing outside this module knows it)::

    <root>/STORE.json                         layout version
    <root>/<stage>/<key[:2]>/<key>/           one committed entry, immutable
        part-00000.parquet ...                zstd, provenance in key-value metadata
        manifest.json                         written last; its presence = committed
    <root>/.staging/<key>.<token>/            an entry being written
    <root>/.partial/<key>/                    finished shards of an interrupted entry
    <root>/.locks/<key>.lock                  per-key writer lock
    <root>/.trash/                            entries on their way out (gc, quarantine)
    <root>/.pins/<name>.json                  key sets that gc must keep (e.g. training runs)

An entry becomes visible by one ``rename`` of its finished staging directory,
so a reader sees a whole entry or none, and a writer killed at any point
leaves only a staging directory that the next writer of that key removes.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
import uuid
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import CorruptEntryError, StageError, StoreError
from pipeline.filehash import sha256_file
from pipeline.locks import KeyLock, LockMode, make_lock
from pipeline.shards import ShardJournal
from schemas.table import TableSchema

LAYOUT_VERSION = 1
MANIFEST = "manifest.json"
_BASE_PACKAGES = ("hyperdcm-pipe", "pyarrow", "numpy", "pydantic")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def package_versions(extra: Iterable[str] = ()) -> dict[str, str]:
    out: dict[str, str] = {}
    for name in (*_BASE_PACKAGES, *extra):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


@dataclass(frozen=True)
class Entry:
    """A committed entry: its manifest and read access to its rows."""

    path: Path
    manifest: dict[str, Any]

    @property
    def key(self) -> str:
        return self.manifest["key"]

    @property
    def stage(self) -> str:
        return self.manifest["stage"]

    @property
    def num_rows(self) -> int:
        return int(self.manifest["rows"])

    @property
    def stats(self) -> Mapping[str, Any]:
        return self.manifest.get("report", {})

    @property
    def size_bytes(self) -> int:
        return sum(int(f["size"]) for f in self.manifest["files"])

    @property
    def part_paths(self) -> list[Path]:
        return [self.path / f["name"] for f in self.manifest["files"]]

    def iter_batches(self, columns: list[str] | None = None, batch_size: int = 1024) -> Iterator[pa.RecordBatch]:
        for part in self.part_paths:
            pf = pq.ParquetFile(part)
            yield from pf.iter_batches(batch_size=batch_size, columns=columns)

    def read(self, columns: list[str] | None = None) -> pa.Table:
        tables = [pq.read_table(p, columns=columns) for p in self.part_paths]
        if not tables:
            raise CorruptEntryError(f"{self.path}: entry lists no part files")
        return pa.concat_tables(tables)


@dataclass(frozen=True)
class DamagedEntry:
    """A committed entry whose manifest cannot be read."""

    stage: str
    key: str
    path: Path
    problem: str

    def __str__(self) -> str:
        return f"{self.stage}/{self.key}: {self.problem}"


class EntryWriter:
    """Streams record batches into part files of a staging directory.

    Batches are buffered into row groups of about ``row_group_bytes`` (or
    ``row_group_rows``) and a new part file starts after ``part_bytes``, so an
    output of any length is written with bounded memory.
    """

    def __init__(
        self,
        staging: Path,
        schema: TableSchema,
        provenance: Mapping[str, Any],
        row_group_rows: int = 4096,
        row_group_bytes: int = 64 << 20,
        part_bytes: int = 512 << 20,
    ) -> None:
        self.staging = staging
        self.schema = schema
        meta = {b"hyperdcm": json.dumps(provenance, sort_keys=True).encode()}
        self._arrow = schema.arrow.with_metadata(meta)
        self._row_group_rows = row_group_rows
        self._row_group_bytes = row_group_bytes
        self._part_bytes = part_bytes
        self._buffer: list[pa.RecordBatch] = []
        self._buffer_rows = 0
        self._buffer_bytes = 0
        self._writer: pq.ParquetWriter | None = None
        self._part_index = 0
        self._part_written = 0
        self.rows = 0
        self._parts: list[dict[str, Any]] = []
        self._part_rows = 0

    def _conform(self, batch: pa.RecordBatch | pa.Table, stage: str) -> pa.Table:
        table = pa.Table.from_batches([batch]) if isinstance(batch, pa.RecordBatch) else batch
        want = self.schema.arrow
        missing = [n for n in want.names if n not in table.column_names]
        extra = [n for n in table.column_names if n not in want.names]
        if missing or extra:
            raise StageError(
                f"stage {stage!r} yielded columns that do not match schema {self.schema.name} "
                f"v{self.schema.version}: missing {missing}, unexpected {extra}"
            )
        table = table.select(want.names)
        try:
            return table.cast(want)
        except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError) as exc:
            raise StageError(f"stage {stage!r}: output does not fit schema {self.schema.name}: {exc}") from None

    def write(self, batch: pa.RecordBatch | pa.Table, stage: str) -> None:
        table = self._conform(batch, stage)
        if table.num_rows == 0:
            return
        for b in table.to_batches():
            self._buffer.append(b)
            self._buffer_rows += b.num_rows
            self._buffer_bytes += b.nbytes
        if self._buffer_rows >= self._row_group_rows or self._buffer_bytes >= self._row_group_bytes:
            self._flush()

    def _flush(self) -> None:
        if not self._buffer:
            return
        if self._writer is None:
            self._open_part()
        table = pa.Table.from_batches(self._buffer, schema=self._arrow)
        assert self._writer is not None
        self._writer.write_table(table, row_group_size=max(table.num_rows, 1))
        self._part_written += self._buffer_bytes
        self._part_rows += table.num_rows
        self.rows += table.num_rows
        self._buffer, self._buffer_rows, self._buffer_bytes = [], 0, 0
        if self._part_written >= self._part_bytes:
            self._close_part()

    def _part_name(self) -> str:
        return f"part-{self._part_index:05d}.parquet"

    def _open_part(self) -> None:
        self._writer = pq.ParquetWriter(self.staging / self._part_name(), self._arrow, compression="zstd")

    def _close_part(self) -> None:
        if self._writer is None:
            return
        self._writer.close()
        path = self.staging / self._part_name()
        with open(path, "rb+") as f:
            os.fsync(f.fileno())
        self._parts.append(
            {"name": path.name, "size": path.stat().st_size, "sha256": sha256_file(path), "rows": self._part_rows}
        )
        self._writer = None
        self._part_index += 1
        self._part_written = 0
        self._part_rows = 0

    def finish(self) -> list[dict[str, Any]]:
        self._flush()
        if self._writer is None and not self._parts:
            self._open_part()  # an empty output is still a valid (zero-row) entry
        self._close_part()
        return self._parts


class ArtifactStore:
    def __init__(
        self,
        root: Path,
        lock_mode: LockMode = "flock",
        lock_timeout_s: float = 6 * 3600.0,
        stale_after_s: float = 60.0,
    ) -> None:
        self.root = Path(root)
        self.lock_mode: LockMode = lock_mode
        self.lock_timeout_s = lock_timeout_s
        self.stale_after_s = stale_after_s

    # ---- layout -------------------------------------------------------
    def _ensure(self) -> None:
        marker = self.root / "STORE.json"
        if marker.exists():
            try:
                layout = json.loads(marker.read_text()).get("layout")
            except json.JSONDecodeError:
                raise StoreError(f"{marker}: unreadable; restore it or point --artifacts at another directory") from None
            if layout != LAYOUT_VERSION:
                raise StoreError(
                    f"{self.root}: store layout {layout}, this hyperdcm-pipe writes layout {LAYOUT_VERSION}; "
                    "use a new --artifacts directory or a matching hyperdcm-pipe version"
                )
            return
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"{self.root}: cannot create the artifact store ({exc.strerror})") from None
        tmp = marker.with_name(f".STORE.{uuid.uuid4().hex}")
        tmp.write_text(json.dumps({"layout": LAYOUT_VERSION, "created_by": "hyperdcm-pipe"}) + "\n")
        os.replace(tmp, marker)

    def entry_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key[:2] / key

    def _staging_root(self) -> Path:
        return self.root / ".staging"

    def journal(self, key: str) -> ShardJournal:
        return ShardJournal(self.root / ".partial" / key)

    def lock(self, key: str) -> KeyLock:
        return make_lock(self.lock_mode, self.root / ".locks" / f"{key}.lock", self.lock_timeout_s, self.stale_after_s)

    # ---- reading ------------------------------------------------------
    def get(self, stage: str, key: str, quick_check: bool = True) -> Entry | None:
        """The committed entry, None when absent; CorruptEntryError when damaged.

        The quick check (manifest parses, part files present with their
        recorded sizes) costs a few stat calls; ``verify`` re-hashes.
        """
        path = self.entry_dir(stage, key)
        mpath = path / MANIFEST
        if not mpath.exists():
            return None
        try:
            manifest = json.loads(mpath.read_text())
            files = manifest["files"]
            if manifest.get("key") != key:
                raise ValueError("manifest names another key")
        except (json.JSONDecodeError, KeyError, ValueError, TypeError) as exc:
            raise CorruptEntryError(f"{path}: manifest.json is unreadable ({exc})") from None
        if quick_check:
            for f in files:
                p = path / f["name"]
                try:
                    size = p.stat().st_size
                except FileNotFoundError:
                    raise CorruptEntryError(f"{path}: part file {f['name']} is missing") from None
                if size != f["size"]:
                    raise CorruptEntryError(f"{path}: {f['name']} is {size} bytes, manifest says {f['size']}")
        return Entry(path, manifest)

    def iter_entries(self, stage: str | None = None) -> Iterator[Entry | DamagedEntry]:
        """Every committed entry (unreadable ones as DamagedEntry), in a stable order."""
        if not self.root.exists():
            return
        stages = [stage] if stage else sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))
        for s in stages:
            sdir = self.root / s
            if not sdir.is_dir():
                continue
            for fan in sorted(sdir.iterdir()):
                if not fan.is_dir() or len(fan.name) != 2:
                    continue
                for edir in sorted(fan.iterdir()):
                    if edir.name.startswith(".") or not (edir / MANIFEST).exists():
                        continue
                    try:
                        entry = self.get(s, edir.name, quick_check=False)
                    except CorruptEntryError as exc:
                        yield DamagedEntry(s, edir.name, edir, str(exc).split(": ", 1)[-1])
                        continue
                    if entry is not None:
                        yield entry

    def find(self, key_prefix: str) -> Entry:
        """The entry whose key starts with ``key_prefix`` (at least 4 hex digits)."""
        if len(key_prefix) < 4:
            raise StoreError(f"key prefix {key_prefix!r} is too short; give at least 4 hex digits")
        hits = [e for e in self.iter_entries() if isinstance(e, Entry) and e.key.startswith(key_prefix)]
        if not hits:
            raise StoreError(f"no committed entry with key {key_prefix}... in {self.root}; see `hyperdcm-pipe cache ls`")
        if len(hits) > 1:
            names = ", ".join(f"{e.stage}/{e.key[:12]}" for e in hits[:5])
            raise StoreError(f"key prefix {key_prefix} is ambiguous ({names}); give more digits")
        return hits[0]

    # ---- writing ------------------------------------------------------
    def clean_staging(self, key: str) -> int:
        """Remove staging leftovers of ``key``; call only while holding its lock."""
        n = 0
        root = self._staging_root()
        if root.exists():
            for p in root.glob(f"{key}.*"):
                shutil.rmtree(p, ignore_errors=True)
                n += 1
        return n

    def new_staging(self, key: str) -> Path:
        self._ensure()
        root = self._staging_root()
        root.mkdir(exist_ok=True)
        path = root / f"{key}.{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        path.mkdir()
        return path

    def open_writer(self, staging: Path, schema: TableSchema, provenance: Mapping[str, Any]) -> EntryWriter:
        return EntryWriter(staging, schema, provenance)

    def commit(
        self,
        staging: Path,
        writer: EntryWriter,
        manifest: dict[str, Any],
        replace: bool = False,
        packages: Iterable[str] = (),
    ) -> Entry:
        """Finish ``writer``, write the manifest last, and publish by rename."""
        files = writer.finish()
        key, stage = manifest["key"], manifest["stage"]
        full = {
            **manifest,
            "schema": writer.schema.describe(),
            "rows": writer.rows,
            "files": files,
            "created": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
            "host": socket.gethostname(),
            "packages": package_versions(packages),
            "layout": LAYOUT_VERSION,
        }
        mpath = staging / MANIFEST
        with open(mpath, "w") as f:
            json.dump(full, f, indent=2, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        _fsync_dir(staging)
        final = self.entry_dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            if not replace:  # committed by someone who did not honour the lock: theirs stands
                shutil.rmtree(staging, ignore_errors=True)
                entry = self.get(stage, key)
                assert entry is not None
                return entry
            self._to_trash(final, "replaced")
        os.rename(staging, final)
        _fsync_dir(final.parent)
        return Entry(final, full)

    # ---- removal ------------------------------------------------------
    def _to_trash(self, path: Path, why: str) -> Path:
        trash = self.root / ".trash"
        trash.mkdir(parents=True, exist_ok=True)
        dest = trash / f"{path.name}.{why}.{int(time.time())}.{uuid.uuid4().hex[:6]}"
        os.rename(path, dest)  # the entry leaves the index in one step, data and manifest together
        return dest

    def remove(self, stage: str, key: str, why: str = "gc") -> None:
        path = self.entry_dir(stage, key)
        if path.exists():
            shutil.rmtree(self._to_trash(path, why), ignore_errors=True)

    def quarantine(self, stage: str, key: str) -> Path | None:
        """Take a damaged entry out of the index but keep its files for inspection."""
        path = self.entry_dir(stage, key)
        return self._to_trash(path, "corrupt") if path.exists() else None

    def empty_trash(self, older_than_s: float = 0.0) -> int:
        trash = self.root / ".trash"
        n = 0
        if trash.exists():
            now = time.time()
            for p in trash.iterdir():
                if now - p.stat().st_mtime >= older_than_s:
                    shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                    n += 1
        return n

    def stale_staging(self, grace_s: float) -> list[Path]:
        """Staging and partial dirs whose writer is gone: lock free, older than ``grace_s``."""
        now = time.time()
        out = []
        dirs = [d for d in (self._staging_root(), self.root / ".partial") if d.exists()]
        for p in sorted(p for d in dirs for p in d.iterdir()):
            key = p.name.split(".", 1)[0]
            if now - p.stat().st_mtime < grace_s or self.lock(key).held_by_other():
                continue
            out.append(p)
        return out

    # ---- verification -------------------------------------------------
    def verify(self, entry: Entry) -> list[str]:
        """Re-hash every part file; return the problems found (empty = sound)."""
        problems = []
        for f in entry.manifest["files"]:
            p = entry.path / f["name"]
            if not p.exists():
                problems.append(f"{f['name']} is missing")
                continue
            if p.stat().st_size != f["size"]:
                problems.append(f"{f['name']} is {p.stat().st_size} bytes, manifest says {f['size']}")
                continue
            if sha256_file(p) != f["sha256"]:
                problems.append(f"{f['name']} does not match its sha256 (bytes changed on disk)")
        return problems

    # ---- pins ---------------------------------------------------------
    def pin(self, name: str, keys: Iterable[str]) -> None:
        pins = self.root / ".pins"
        pins.mkdir(parents=True, exist_ok=True)
        tmp = pins / f".{name}.{uuid.uuid4().hex}"
        tmp.write_text(json.dumps(sorted(set(keys))))
        os.replace(tmp, pins / f"{name}.json")

    def pinned_keys(self) -> set[str]:
        pins = self.root / ".pins"
        out: set[str] = set()
        if pins.exists():
            for p in pins.glob("*.json"):
                try:
                    out.update(json.loads(p.read_text()))
                except json.JSONDecodeError:
                    continue
        return out
