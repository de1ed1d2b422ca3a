"""What the store hands out and takes in: committed entries and the writer of new ones.

These types are re-exported by :mod:`pipeline.store`, which is where the rest
of the code imports them from. An :class:`Entry` of a local store reads its
part files from disk; one of an object store carries the ``pyarrow``
filesystem its parts live on (``Entry.fs``), so the same ``read`` and
``iter_batches`` work on both.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any

from pipeline.errors import CorruptEntryError, StageError, StoreError
from pipeline.filehash import sha256_file
from pipeline.plain import plain
from schemas.table import TableSchema

if TYPE_CHECKING:
    import pyarrow as pa
    import pyarrow.parquet as pq

# 2: an entry's part files live in its data/ folder, so that folder reads as one dataset in
# pandas, polars, duckdb and HF datasets; layout-1 entries (parts beside the manifest) still read,
# because a manifest names each part by its path inside the entry
LAYOUT_VERSION = 2
READABLE_LAYOUTS = (1, 2)
MANIFEST = "manifest.json"
PARTS_DIR = "data"
_BASE_PACKAGES = ("hyperdcm-pipe", "pyarrow", "numpy", "pydantic")
# Part files this process has hashed and found sound, by (path, device, inode, size, mtime_ns,
# ctime_ns): an entry read several times (training's epochs, a stage reading its input twice)
# is hashed once. Committed parts are immutable, so any change is damage and must miss the memo:
# ctime, which no user call can set, catches a rewrite whose mtime was put back (cp -p, rsync,
# touch -r); the device, the same path and inode on another filesystem.
_VERIFIED_PARTS: set[tuple[str, int, int, int, int, int]] = set()
# A rewrite within one timestamp tick of the last change leaves every stamp as it was, so a part
# changed less than this long ago (coarser than any filesystem's tick) is hashed on every read and
# only memoised once older (git's "racily clean" rule).
_RACY_NS = 2_000_000_000


def arrow_can_name(path: Path | PurePosixPath) -> bool:
    """Whether pyarrow can open ``path`` by its name: it takes names as UTF-8, so a store below a folder
    whose name is other bytes (a Latin-1 name on an old share, kept by Python as surrogates) is read
    and written through Python file objects instead."""
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def new_staging_dir(root: Path, key: str) -> Path:
    """A fresh directory under ``root`` for one writer of ``key``; the name says which host and process own it."""
    import socket
    import uuid

    root.mkdir(parents=True, exist_ok=True)
    path = root / f"{key}.{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    path.mkdir()
    return path


def package_versions(extra: Iterable[str] = ()) -> dict[str, str]:
    """The installed versions of the packages every entry records, and of ``extra``."""
    return installed_versions((*_BASE_PACKAGES, *extra))


def installed_versions(names: Iterable[str]) -> dict[str, str]:
    """Each distribution's installed version, or "not installed"."""
    out: dict[str, str] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


_SHA256_HEX = frozenset("0123456789abcdef")
# fields the runner, `cache ls/gc` and the stages' scene summaries read as tables
_TABLE_FIELDS = ("config", "inputs", "extras", "unit", "report", "schema", "settings", "packages")


def _count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _part_problem(spec: Any, i: int) -> str | None:
    if not isinstance(spec, dict):
        return f"files[{i}] is not a JSON object"
    name = spec.get("name")
    if not isinstance(name, str) or not name:
        return f"files[{i}] has no part name"
    # a part lies inside its entry: a name that climbs out (or is absolute) would read another entry's file
    if PurePosixPath(name).is_absolute() or ".." in PurePosixPath(name).parts or "\\" in name:
        return f"part {name!r} names a file outside the entry"
    if not _count(spec.get("size")):
        return f"part {name} has no byte size"
    digest = spec.get("sha256")
    if not isinstance(digest, str) or len(digest) != 64 or not set(digest) <= _SHA256_HEX:
        return f"part {name} has no sha256"
    if "rows" in spec and not _count(spec["rows"]):
        return f"part {name} has no row count"
    return None


def manifest_problem(manifest: Any, stage: str, key: str) -> str | None:
    """Why a parsed ``manifest.json`` cannot be the manifest of ``stage``/``key`` (None: its shape is sound).

    Every manifest is written by :func:`complete_manifest`, so any other shape is damage or a
    hand edit. Checked once, where an entry is read, so that no command meets a wrong-typed field
    later as a library traceback (``cache ls`` summing sizes, ``gc`` parsing the creation time,
    ``verify`` following inputs) and ``cache verify`` can move such an entry out like any other.
    """
    if not isinstance(manifest, dict):
        return "not a JSON object"
    if manifest.get("key") != key:
        return "manifest names another key"
    if manifest.get("stage") != stage:
        return f"manifest names stage {manifest.get('stage')!r}, but the entry lies under {stage!r}"
    if not _count(manifest.get("rows")):
        return "'rows' is not a row count"
    files = manifest.get("files")
    if not isinstance(files, list) or not files:  # even a zero-row entry has one part
        return "'files' lists no part files"
    for i, spec in enumerate(files):
        problem = _part_problem(spec, i)
        if problem:
            return problem
    # the writer records each part's rows: an edited total is caught here, before any part is opened
    if all("rows" in f for f in files) and sum(f["rows"] for f in files) != manifest["rows"]:
        return f"'rows' says {manifest['rows']}, its parts list {sum(f['rows'] for f in files)}"
    for name in _TABLE_FIELDS:
        if name in manifest and not isinstance(manifest[name], dict):
            return f"'{name}' is not a JSON object"
    if not all(isinstance(v, str) for v in manifest.get("inputs", {}).values()):
        return "'inputs' names an input by something other than its key"
    if not all(isinstance(v, str) for v in manifest.get("unit", {}).values()):
        return "'unit' has a scene or recording that is not a string"
    source = manifest.get("source")
    if source is not None and not isinstance(source, dict):
        return "'source' is not a JSON object"
    report = manifest.get("report", {})
    if not isinstance(report.get("counters", {}), dict) or not isinstance(report.get("info", {}), dict):
        return "'report' counters or info is not a JSON object"
    counters = report.get("counters", {}).values()
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in counters):
        return "'report.counters' holds a value that is not a number"
    warnings = report.get("warnings", [])
    if not isinstance(warnings, list) or not all(isinstance(w, str) for w in warnings):
        return "'report.warnings' is not a list of strings"
    if "layout" in manifest and not (isinstance(manifest["layout"], int) and not isinstance(manifest["layout"], bool)):
        return "'layout' is not a whole number"
    if "created" in manifest:
        created = manifest["created"]
        try:
            aware = isinstance(created, str) and datetime.fromisoformat(created).tzinfo is not None
        except ValueError:
            aware = False
        if not aware:
            return f"'created' is not a time with its zone ({created!r})"
    return None


def check_store_marker(raw: bytes, marker: str, root: str, elsewhere: str, fresh: str) -> None:
    """The layout ``STORE.json`` declares must be one this version reads: a newer version's store is never
    read (its entries would be misjudged as damaged) nor cleaned by gc. ``elsewhere`` / ``fresh``: how the
    backend's user points at another store ("point --artifacts at another directory", "a new prefix")."""
    try:
        layout = json.loads(raw).get("layout")
    except (UnicodeDecodeError, ValueError, AttributeError, RecursionError):  # binary, not JSON, not an object
        raise StoreError(f"{marker}: unreadable; restore it or {elsewhere}") from None
    if not isinstance(layout, int) or isinstance(layout, bool):  # "2", 2.0 and true are no layout this code wrote
        raise StoreError(f"{marker}: 'layout' is {layout!r}, not a whole number; restore it or {elsewhere}")
    if layout not in READABLE_LAYOUTS:
        raise StoreError(
            f"{root}: store layout {layout}, this hyperdcm-pipe reads layouts "
            f"{', '.join(map(str, READABLE_LAYOUTS))}; use {fresh} or a matching hyperdcm-pipe version"
        )


def read_pin(name: str, raw: bytes, where: str) -> list[str]:
    """The keys a pin file names (a JSON list of keys, as ``pin`` writes it, atomically).

    Anything else is a StoreError rather than an empty pin: `cache gc` would delete the entries
    the pin keeps (a training run's inputs) on the strength of a file it could not read.
    """
    try:
        keys = json.loads(raw)
    except (UnicodeDecodeError, ValueError):
        keys = None
    if not isinstance(keys, list) or not all(isinstance(k, str) for k in keys):
        raise StoreError(
            f"{where}: pin {name} is not a list of entry keys; restore it, or delete it to let "
            "`cache gc` remove the entries it kept"
        )
    return keys


def complete_manifest(manifest: Mapping[str, Any], writer: EntryWriter, files: list[dict[str, Any]], packages: Iterable[str] = ()) -> dict[str, Any]:
    """The manifest a backend publishes: the runner's part plus what the writer and this process know."""
    return plain({
        **manifest,
        "schema": writer.schema.describe(),
        "rows": writer.rows,
        "files": files,
        "created": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
        "host": socket.gethostname(),
        "packages": package_versions(packages),
        "layout": LAYOUT_VERSION,
    })


@dataclass(frozen=True)
class Entry:
    """A committed entry: its manifest and read access to its rows.

    ``path`` is a local directory, or for an object store the entry's prefix
    on ``fs`` (a ``pyarrow.fs.FileSystem``, or a picklable factory of one, so
    an Entry can be shipped to a worker process); ``location`` is what to show
    a person (the directory, or an ``s3://`` URI).
    """

    path: Path | PurePosixPath
    manifest: dict[str, Any]
    fs: Any = field(default=None, compare=False, repr=False)
    uri: str | None = field(default=None, compare=False)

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
    def location(self) -> str:
        return self.uri if self.uri is not None else str(self.path)

    def filesystem(self) -> Any:
        """The pyarrow filesystem of the parts (None: local files); a factory is called once."""
        return self.fs() if callable(self.fs) else self.fs

    @property
    def data_location(self) -> str:
        """The folder that holds the parts and nothing else (layout 2; the entry itself for layout 1),
        as a person or a dataset reader names it (a directory, or an ``s3://`` URI)."""
        if int(self.manifest.get("layout", 1)) < 2:
            return self.location
        return f"{self.location.rstrip('/')}/{PARTS_DIR}"

    @property
    def part_paths(self) -> list[Path]:
        return [self.path / f["name"] for f in self.manifest["files"]]  # type: ignore[misc]

    def _damaged(self, name: str, what: str) -> CorruptEntryError:
        return CorruptEntryError(
            f"{self.location}: part file {name} {what} (stage {self.stage}, key {self.key[:12]}); "
            "run `hyperdcm-pipe cache verify` to move it out and mark the entries built from it, then rerun to rebuild them"
        )

    def _sound_parts(self) -> Iterator[Any]:
        """Each part as something ``pyarrow.parquet`` reads, after checking its sha256 against the manifest.

        Local parts are hashed from disk (once per process, see ``_VERIFIED_PARTS``) and
        opened by path; an object store's part is fetched once, hashed, and parsed from memory.
        """
        import pyarrow as pa

        for spec in self.manifest["files"]:
            part = self.path / spec["name"]
            if self.fs is None:
                try:
                    st = os.stat(part)
                except FileNotFoundError:
                    raise self._damaged(spec["name"], "is missing") from None
                memo = (str(part), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
                if memo not in _VERIFIED_PARTS:
                    if st.st_size != spec["size"]:
                        raise self._damaged(spec["name"], f"is {st.st_size} bytes, the manifest says {spec['size']}")
                    if sha256_file(part) != spec["sha256"]:  # type: ignore[arg-type]
                        raise self._damaged(spec["name"], "does not match its sha256 in the manifest (bytes changed on disk)")
                    if time.time_ns() - max(st.st_mtime_ns, st.st_ctime_ns) > _RACY_NS:
                        _VERIFIED_PARTS.add(memo)
                yield part
            else:
                with self.filesystem().open_input_stream(str(part)) as f:
                    data = f.read()
                if hashlib.sha256(data).hexdigest() != spec["sha256"]:
                    raise self._damaged(spec["name"], "does not match its sha256 in the manifest (bytes changed in storage)")
                yield pa.BufferReader(data)

    def _parquet(self, source: Any) -> pq.ParquetFile:
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            return pq.ParquetFile(source)
        except (pa.ArrowException, OSError) as exc:  # sound digest but unreadable: written by a broken writer
            raise CorruptEntryError(f"{self.location}: a part file is not readable Parquet ({exc})") from None

    def _row_mismatch(self, rows: str) -> CorruptEntryError:
        return CorruptEntryError(
            f"{self.location}: the parts hold {rows} rows, the manifest says {self.num_rows} (stage {self.stage}, "
            f"key {self.key[:12]}): the manifest was edited or damaged; run `hyperdcm-pipe cache verify` to move "
            "it out and mark the entries built from it, then rerun to rebuild them"
        )

    def _sound_files(self) -> Iterator[pq.ParquetFile]:
        """Each part, hashed and opened, with the rows its footer holds counted against the manifest's.

        The footers are covered by the parts' digests but the manifest's row count is not, so
        the two are compared: a part that takes the count past the manifest's is refused before
        its rows are handed out, a count short of it after the last part, so a reader that goes
        through every batch never ends with other rows than the entry's without an error.
        """
        rows = 0
        for source in self._sound_parts():
            handle = open(source, "rb") if isinstance(source, Path) and not arrow_can_name(source) else None
            try:
                pf = self._parquet(handle or source)
                rows += pf.metadata.num_rows
                if rows > self.num_rows:
                    raise self._row_mismatch(f"at least {rows}")
                yield pf  # read by the caller before the loop resumes and the handle closes
            finally:
                if handle is not None:
                    handle.close()
        if rows != self.num_rows:
            raise self._row_mismatch(str(rows))

    def iter_batches(self, columns: list[str] | None = None, batch_size: int = 1024) -> Iterator[pa.RecordBatch]:
        for pf in self._sound_files():
            yield from pf.iter_batches(batch_size=batch_size, columns=columns)

    def read(self, columns: list[str] | None = None) -> pa.Table:
        import pyarrow as pa

        tables = [pf.read(columns=columns) for pf in self._sound_files()]
        if not tables:
            raise CorruptEntryError(f"{self.location}: entry lists no part files")
        return pa.concat_tables(tables)

    def row_count_problem(self) -> str | None:
        """What is wrong with the manifest's row count against the parts' footers (None: they agree).

        For ``cache verify``, after it has hashed the parts: only the footers are read.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        fs = self.filesystem()

        def part_rows(part: Path | PurePosixPath) -> int:
            if fs is None and not arrow_can_name(part):
                with open(part, "rb") as f:
                    return pq.read_metadata(f).num_rows
            return pq.read_metadata(str(part), filesystem=fs).num_rows

        try:
            rows = sum(part_rows(self.path / f["name"]) for f in self.manifest["files"])
        except (pa.ArrowException, OSError) as exc:  # sound digest but unreadable: written by a broken writer
            return f"a part file is not readable Parquet ({exc})"
        return None if rows == self.num_rows else f"the parts hold {rows} rows, the manifest says {self.num_rows}"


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
        self._meta = {b"hyperdcm": json.dumps(plain(provenance), sort_keys=True).encode()}
        # fixed at the first rows: vector columns' width D comes from them (TableSchema.resolved)
        self._want: pa.Schema | None = None
        self._row_group_rows = row_group_rows
        self._row_group_bytes = row_group_bytes
        self._part_bytes = part_bytes
        self._buffer: list[pa.RecordBatch] = []
        self._buffer_rows = 0
        self._buffer_bytes = 0
        self._writer: pq.ParquetWriter | None = None
        self._sink: Any = None  # the open part file, where pyarrow cannot open the path itself
        self._part_index = 0
        self._part_written = 0
        self.rows = 0
        self._parts: list[dict[str, Any]] = []
        self._part_rows = 0

    def _conform(self, batch: pa.RecordBatch | pa.Table, stage: str) -> pa.Table:
        import pyarrow as pa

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
        if self._want is None and table.num_rows:
            self._want = self.schema.resolved(table)
        if self._want is not None:
            want = self._want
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
        import pyarrow as pa

        if not self._buffer:
            return
        if self._writer is None:
            self._open_part()
        table = pa.Table.from_batches(self._buffer, schema=self._arrow())
        assert self._writer is not None
        self._writer.write_table(table, row_group_size=max(table.num_rows, 1))
        self._part_written += self._buffer_bytes
        self._part_rows += table.num_rows
        self.rows += table.num_rows
        self._buffer, self._buffer_rows, self._buffer_bytes = [], 0, 0
        if self._part_written >= self._part_bytes:
            self._close_part()

    def _part_name(self) -> str:
        return f"{PARTS_DIR}/part-{self._part_index:05d}.parquet"

    def _arrow(self) -> pa.Schema:
        return (self._want or self.schema.arrow).with_metadata(self._meta)

    def _open_part(self) -> None:
        import pyarrow.parquet as pq

        (self.staging / PARTS_DIR).mkdir(exist_ok=True)
        path = self.staging / self._part_name()
        if not arrow_can_name(path):
            self._sink = open(path, "wb")
        self._writer = pq.ParquetWriter(self._sink or path, self._arrow(), compression="zstd")

    def _close_part(self) -> None:
        if self._writer is None:
            return
        self._writer.close()
        if self._sink is not None:
            self._sink.close()
            self._sink = None
        name = self._part_name()
        path = self.staging / name
        with open(path, "rb+") as f:
            os.fsync(f.fileno())
        self._parts.append(
            {"name": name, "size": path.stat().st_size, "sha256": sha256_file(path), "rows": self._part_rows}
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
