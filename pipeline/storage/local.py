"""A store on a local or shared (NFS) filesystem: commits by ``rename``.

Layout (only this module and :mod:`pipeline.store` know it)::

    <root>/STORE.json                         layout version
    <root>/<stage>/<key[:2]>/<key>/           one committed entry, immutable
        data/part-00000.parquet ...           zstd, provenance in key-value metadata; data/ holds
                                              nothing else, so it reads as one dataset anywhere
        manifest.json                         written last; its presence = committed
    <root>/.staging/<key>.<token>/            an entry being written
    <root>/.partial/<key>/                    finished shards of an interrupted entry
    <root>/.locks/<key>.lock                  per-key writer lock (flock, or .softlock dir)
    <root>/.leases/<id>.json                  readers' and writers' leases (gc keeps their keys)
    <root>/.trash/                            entries on their way out (gc, quarantine)
    <root>/.pins/<name>.json                  key sets that gc must keep (e.g. training runs)
    <root>/.rebuild/<key>.json                sound entries built from a damaged one: `run` rebuilds them
    <root>/<area>/                            a named work area (``ArtifactStore.workdir``), e.g. runs/
                                              for training runs; never a stage's name

A layout-1 store (its STORE.json says ``"layout": 1``) has its parts beside the
manifest; it is read and written as it is: each manifest names its parts by
their path inside the entry, old entries keep theirs and new ones go to data/.

An entry becomes visible by one ``rename`` of its finished staging directory,
so a reader sees a whole entry or none, and a writer killed at any point
leaves only a staging directory that the next writer of that key removes.

On NFS: ``rename`` and ``mkdir`` are atomic on the server, so commits and
soft locks hold across clients; ``flock`` may not (use ``lock = "soft"``).

No operation follows a symbolic link out of the store: every folder below the
root is checked with ``lstat`` before it is read, renamed or emptied, and a
link is a :class:`StoreError` (``cache gc`` would otherwise empty whatever
folder a ``.trash`` link points at). The root itself may be a link.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from pipeline.errors import CorruptEntryError, StoreError
from pipeline.filehash import sha256_file
from pipeline.locks import KeyLock, LockMode, make_lock
from pipeline.shards import ShardJournal
from pipeline.storage.entry import (
    LAYOUT_VERSION,
    MANIFEST,
    PARTS_DIR,
    DamagedEntry,
    Entry,
    EntryWriter,
    _fsync_dir,
    check_store_marker,
    complete_manifest,
    manifest_problem,
    new_staging_dir,
    read_pin,
)
from pipeline.plan_reads import saw_file, saw_listing
from schemas.table import TableSchema


INTERNAL_DIRS = (".staging", ".partial", ".locks", ".leases", ".trash", ".pins", ".rebuild")
MARKER = "STORE.json"


def is_store_root(path: Path) -> bool:
    """True when ``path`` is the root of a created directory store (its layout marker is there)."""
    return (path / MARKER).is_file()


def root_holding(path: Path, area: str) -> Path | None:
    """The store root whose work area ``area`` is ``path`` or holds it directly (``<root>/<area>/<name>``)."""
    for candidate, name in ((path.parent, path.name), (path.parent.parent, path.parent.name)):
        if name == area and is_store_root(candidate):
            return candidate
    return None


def dangling_link(path: Path) -> Path | None:
    """The symbolic link on the way to ``path`` (``path`` itself or a folder above it) whose target is
    missing; None when there is none.

    A store reached through such a link (its disk not mounted, a relative link that a move or copy
    of the project broke) would otherwise read as an empty store: every entry "not built yet".
    """
    for p in (path, *path.parents):
        if p.is_symlink() and not p.exists():
            return p
        if p.exists():
            return None
    return None


def _remove_tree(path: Path) -> None:
    """Delete ``path``; a link is unlinked, never followed."""
    if path.is_symlink() or not path.is_dir():
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path, ignore_errors=True)  # rmtree itself unlinks links below, never descends them


class LocalBackend:
    remote = False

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
        self._check_layout()

    def _check_layout(self) -> None:
        """Refuse a store this version cannot read, or whose own folders are links or files, before any
        command reads or removes anything in it (`status` and `cache gc` as well as `run`)."""
        link = dangling_link(self.root)
        if link is not None:
            raise StoreError(
                f"{link}: is a symbolic link to {os.readlink(link)}, which does not exist, so the store "
                f"{self.root} cannot be read; mount the disk it points at, or point the link (or --artifacts) "
                "at the store (or create its target, for a new store), then rerun"
            )
        if self.root.exists() and not self.root.is_dir():
            raise StoreError(
                f"{self.root}: is a file, not an artifact store directory; move it away or point --artifacts at a directory"
            )
        self._check_marker()
        for name in INTERNAL_DIRS:
            folder = self.inside(self.root / name)
            if folder.exists() and not folder.is_dir():
                raise StoreError(f"{folder}: is a file where the store keeps a folder; move it away and rerun")

    def _check_marker(self) -> None:
        """The layout STORE.json declares must be one this version reads: a newer version's store is never
        read (its entries would be misjudged as damaged) nor cleaned by gc."""
        marker = self.root / MARKER
        saw_file(marker)
        if not marker.exists():
            return
        elsewhere = "point --artifacts at another directory"
        try:
            raw = marker.read_bytes()
        except IsADirectoryError:
            raise StoreError(f"{marker}: unreadable; restore it or {elsewhere}") from None
        check_store_marker(raw, str(marker), str(self.root), elsewhere, "a new --artifacts directory")

    @property
    def location(self) -> str:
        return str(self.root)

    # ---- layout -------------------------------------------------------
    def ensure(self) -> None:
        marker = self.root / MARKER
        if marker.exists() or marker.is_symlink() or dangling_link(self.root) is not None:
            self._check_layout()  # refuses a dangling link rather than mkdir failing on it as on a file
            return
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise StoreError(
                f"{self.root}: is a file, not an artifact store directory; move it away or point --artifacts at a directory"
            ) from None
        except NotADirectoryError:
            raise StoreError(
                f"{self.root}: a parent of it is a file, so the store cannot be created there; point --artifacts at a directory"
            ) from None
        except OSError as exc:
            raise StoreError(f"{self.root}: cannot create the artifact store ({exc.strerror})") from None
        tmp = marker.with_name(f".STORE.{uuid.uuid4().hex}")
        tmp.write_text(json.dumps({"layout": LAYOUT_VERSION, "created_by": "hyperdcm-pipe"}) + "\n")
        os.replace(tmp, marker)

    def inside(self, path: Path) -> Path:
        """``path`` (below the root), after checking that no folder on the way is a symbolic link."""
        rel = path.relative_to(self.root)
        if any(name in ("..", ".") for name in rel.parts):
            raise StoreError(f"{path}: names a place outside the store's layout; stage names and keys have no '..'")
        here = self.root
        for i, name in enumerate(rel.parts):
            here = here / name
            if here.is_symlink():
                raise StoreError(
                    f"{here}: is a symbolic link (to {os.readlink(here)}); the store never follows links out of itself. "
                    "Replace it with a real directory (or remove it) and rerun"
                )
            if i < len(rel.parts) - 1 and here.exists() and not here.is_dir():  # else a deep NotADirectoryError
                raise StoreError(f"{here}: is a file where the store keeps a folder; move it away and rerun")
        return path

    def exists(self) -> bool:
        return is_store_root(self.root)

    def workdir(self, name: str) -> Path:
        return self.inside(self.root / name)

    def entry_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key[:2] / key

    def _staging_root(self) -> Path:
        return self.inside(self.root / ".staging")

    def journal(self, key: str) -> ShardJournal:
        return ShardJournal(self.inside(self.root / ".partial" / key))

    def lock(self, key: str) -> KeyLock:
        return make_lock(self.lock_mode, self.inside(self.root / ".locks") / f"{key}.lock", self.lock_timeout_s, self.stale_after_s)

    # ---- reading ------------------------------------------------------
    def get(self, stage: str, key: str, quick_check: bool = True) -> Entry | None:
        path = self.inside(self.entry_dir(stage, key))
        mpath = path / MANIFEST
        saw_file(mpath)
        if path.exists() and not path.is_dir():  # quarantined like any damage, so `run` can rebuild the key
            raise CorruptEntryError(f"{path}: is a file, not an entry folder")
        if not mpath.exists():
            return None
        try:
            manifest = json.loads(mpath.read_text())
        except (IsADirectoryError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CorruptEntryError(f"{path}: manifest.json is unreadable ({exc})") from None
        problem = manifest_problem(manifest, stage, key)
        if problem:
            raise CorruptEntryError(f"{path}: manifest.json is unreadable ({problem})")
        files = manifest["files"]
        if quick_check:
            for f in files:
                p = path / f["name"]
                saw_file(p)
                try:
                    size = p.stat().st_size
                except FileNotFoundError:
                    raise CorruptEntryError(f"{path}: part file {f['name']} is missing") from None
                if size != f["size"]:
                    raise CorruptEntryError(f"{path}: {f['name']} is {size} bytes, manifest says {f['size']}")
        return Entry(path, manifest)

    def _entry_dirs(self, stage: str | None) -> Iterator[tuple[str, Path]]:
        if not self.root.exists():
            return
        stages = [stage] if stage else sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))
        for s in stages:
            sdir = self.inside(self.root / s)
            if not sdir.is_dir():
                continue
            for fan in sorted(sdir.iterdir()):
                if not fan.is_dir() or len(fan.name) != 2:
                    continue
                for edir in sorted(self.inside(fan).iterdir()):
                    if edir.name.startswith(".") or not (edir / MANIFEST).exists():
                        continue
                    yield s, self.inside(edir)

    def iter_entries(self, stage: str | None = None) -> Iterator[Entry | DamagedEntry]:
        for s, edir in self._entry_dirs(stage):
            try:
                entry = self.get(s, edir.name, quick_check=False)
            except CorruptEntryError as exc:
                yield DamagedEntry(s, edir.name, edir, str(exc).split(": ", 1)[-1])
                continue
            if entry is not None:
                yield entry

    def list_keys(self) -> Iterator[tuple[str, str]]:
        """(stage, key) of every directory with a manifest, without reading one."""
        for s, edir in self._entry_dirs(None):
            yield s, edir.name

    # ---- writing ------------------------------------------------------
    def clean_staging(self, key: str) -> int:
        n = 0
        root = self._staging_root()
        if root.exists():
            for p in root.glob(f"{key}.*"):
                _remove_tree(p)
                n += 1
        return n

    def new_staging(self, key: str) -> Path:
        self.ensure()
        return new_staging_dir(self._staging_root(), key)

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
        files = writer.finish()
        key, stage = manifest["key"], manifest["stage"]
        full = complete_manifest(manifest, writer, files, packages)
        mpath = staging / MANIFEST
        with open(mpath, "w") as f:
            json.dump(full, f, indent=2, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        if (staging / PARTS_DIR).is_dir():
            _fsync_dir(staging / PARTS_DIR)
        _fsync_dir(staging)
        final = self.inside(self.entry_dir(stage, key))
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists() and not (final / MANIFEST).exists():
            # no manifest, so never committed (the manifest is the commit point): a copy of the store from
            # another machine caught halfway, or a manifest deleted by hand. Readers already treat the key
            # as absent; left in place it would block every commit of the key.
            self._to_trash(final, "incomplete")
        if final.exists():
            if not replace:  # committed by someone who did not honour the lock: theirs stands
                shutil.rmtree(staging, ignore_errors=True)
                entry = self.get(stage, key)
                assert entry is not None
                return entry
            self._to_trash(final, "replaced")
        try:
            os.rename(staging, final)
        except OSError:  # ENOTEMPTY/EEXIST: a writer whose lock went stale under it published first
            if replace or not (final / MANIFEST).exists():
                raise
            shutil.rmtree(staging, ignore_errors=True)
            entry = self.get(stage, key)
            assert entry is not None
            return entry
        _fsync_dir(final.parent)
        return Entry(final, full)

    # ---- removal ------------------------------------------------------
    def _to_trash(self, path: Path, why: str) -> Path:
        self.inside(path)
        trash = self.inside(self.root / ".trash")
        trash.mkdir(parents=True, exist_ok=True)
        dest = trash / f"{path.name}.{why}.{int(time.time())}.{uuid.uuid4().hex[:6]}"
        os.rename(path, dest)  # the entry leaves the index in one step, data and manifest together
        return dest

    def remove(self, stage: str, key: str, why: str = "gc") -> None:
        path = self.entry_dir(stage, key)
        if path.exists():
            _remove_tree(self._to_trash(path, why))

    def remove_unless_leased(self, stage: str, key: str, leased: Callable[[], set[str]]) -> bool:
        """gc's removal: take the entry out of the index, then look at the leases again.

        A reader takes its lease *before* it reads a manifest, so one whose
        lease gc did not see yet either finds the entry gone (and rebuilds it)
        or has a lease that this second look sees, and the entry goes back.
        """
        path = self.entry_dir(stage, key)
        if not path.exists():
            return False
        trashed = self._to_trash(path, "gc")
        if key in leased():
            try:
                os.rename(trashed, path)
            except OSError:  # someone committed the key again meanwhile: theirs stands
                _remove_tree(trashed)
            return False
        _remove_tree(trashed)
        return True

    def quarantine(self, stage: str, key: str) -> Path | None:
        path = self.entry_dir(stage, key)
        return self._to_trash(path, "corrupt") if path.exists() else None

    def empty_trash(self, older_than_s: float = 0.0) -> int:
        trash = self.inside(self.root / ".trash")
        n = 0
        if trash.exists():
            now = time.time()
            for p in trash.iterdir():
                if now - p.lstat().st_mtime >= older_than_s:
                    _remove_tree(p)
                    n += 1
        return n

    def stale_staging(self, grace_s: float, leased: set[str] | None = None) -> list[Path]:
        now = time.time()
        out = []
        dirs = [d for d in (self._staging_root(), self.inside(self.root / ".partial")) if d.exists()]
        for p in sorted(p for d in dirs for p in d.iterdir()):
            key = p.name.split(".", 1)[0]
            if now - p.lstat().st_mtime < grace_s or (leased and key in leased) or self.lock(key).held_by_other():
                continue
            out.append(p)
        return out

    def remove_leftover(self, path: Path) -> None:
        _remove_tree(self.inside(path.parent) / path.name)

    # ---- verification -------------------------------------------------
    def verify(self, entry: Entry) -> list[str]:
        problems = []
        for f in entry.manifest["files"]:
            p = Path(entry.path) / f["name"]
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
        pins = self.inside(self.root / ".pins")
        wanted = sorted(set(keys))
        path = pins / f"{name}.json"
        try:
            if read_pin(path.name, path.read_bytes(), str(path)) == wanted:
                saw_file(path)  # a replayed `run` vouches for the pin as it is: removed or rewritten, it pins again
                return  # pinned already (a finished run asked again): a reader without write access can ask
        except (OSError, StoreError):
            pass
        pins.mkdir(parents=True, exist_ok=True)
        tmp = pins / f".{name}.{uuid.uuid4().hex}"
        tmp.write_text(json.dumps(wanted))
        os.replace(tmp, path)
        saw_file(path)

    def pinned_keys(self, exclude_prefix: str = "") -> set[str]:
        pins = self.inside(self.root / ".pins")
        out: set[str] = set()
        if pins.exists():
            for p in pins.glob("*.json"):
                if exclude_prefix and p.name.startswith(exclude_prefix):
                    continue
                out.update(read_pin(p.name, p.read_bytes(), str(p)))
        return out

    # ---- rebuild marks ------------------------------------------------
    def _marks_dir(self) -> Path:
        return self.inside(self.root / ".rebuild")

    def mark_rebuild(self, key: str, data: bytes) -> None:
        d = self._marks_dir()
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / f".{key}.{uuid.uuid4().hex}"
        tmp.write_bytes(data)
        os.replace(tmp, d / f"{key}.json")  # readers see a whole mark or none

    def read_rebuild_marks(self) -> dict[str, bytes]:
        d = self._marks_dir()
        out: dict[str, bytes] = {}
        saw_listing(d)
        for p in sorted(d.glob("*.json")) if d.exists() else []:
            saw_file(p)
            try:
                out[p.stem] = p.read_bytes()
            except FileNotFoundError:  # cleared while we looked
                continue
        return out

    def clear_rebuild(self, key: str) -> None:
        (self._marks_dir() / f"{key}.json").unlink(missing_ok=True)

    # ---- leases (pipeline.storage.leases.LeaseBackend) ----------------
    def _lease_dir(self) -> Path:
        return self.inside(self.root / ".leases")

    def write_lease(self, lease_id: str, data: bytes) -> None:
        self.ensure()  # a run's lease can be the first thing written to a new store
        d = self._lease_dir()
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / f".{lease_id}.{uuid.uuid4().hex[:8]}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, d / f"{lease_id}.json")  # atomic on the NFS server too: readers never see half a record

    def delete_lease(self, lease_id: str) -> None:
        (self._lease_dir() / f"{lease_id}.json").unlink(missing_ok=True)

    def read_leases(self) -> list[tuple[str, dict[str, Any] | None, float]]:
        d = self._lease_dir()
        out: list[tuple[str, dict[str, Any] | None, float]] = []
        if not d.exists():
            return out
        now = time.time()
        for p in sorted(d.glob("*.json")):
            try:
                raw = p.read_bytes()
                age = now - p.stat().st_mtime
            except FileNotFoundError:  # released while we looked
                continue
            try:
                data = json.loads(raw)
            except json.JSONDecodeError:
                data = None
            out.append((p.stem, data if isinstance(data, dict) else None, age))
        return out
