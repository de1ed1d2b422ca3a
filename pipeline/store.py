"""The content-addressed artifact store.

``ArtifactStore`` is the only interface the rest of the code uses; where
entries lie is known only here and by the backends in :mod:`pipeline.storage`:

* a directory (local disk, or NFS and the like with ``lock = "soft"``):
  :mod:`pipeline.storage.local` -- its layout, commits by ``rename``;
* ``s3://bucket/prefix`` (or another ``pyarrow.fs`` URI):
  :mod:`pipeline.storage.object_backend` -- create-only manifest commits.

Either way a reader sees a whole entry or none, two writers of one key
publish one entry, and ``cache gc`` keeps what a live lease names
(:meth:`ArtifactStore.lease`). Work that is not an entry (training runs)
lives in a named local work area, :meth:`ArtifactStore.workdir`, so callers
never build a path from the store's root.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any

from pipeline.errors import CorruptEntryError, KeyArgumentError, StoreError
from pipeline.home import expand_home
from pipeline.locks import KeyLock, LockMode
from pipeline.shards import ShardJournal
from pipeline.storage import open_backend, uri_scheme
from pipeline.storage.entry import (
    LAYOUT_VERSION,
    MANIFEST,
    DamagedEntry,
    Entry,
    EntryWriter,
    package_versions,
)
from pipeline.storage.leases import DEFAULT_TTL_S, Lease, LeaseKind, LeaseRecord, live_leases, prune_dead_leases
from schemas.table import TableSchema

if TYPE_CHECKING:
    from pipeline.config import StoreSettings

__all__ = [
    "LAYOUT_VERSION",
    "MANIFEST",
    "ArtifactStore",
    "DamagedEntry",
    "Entry",
    "EntryWriter",
    "Lease",
    "RebuildMark",
    "open_store",
    "package_versions",
    "store_holding",
]


@dataclass(frozen=True)
class RebuildMark:
    """An entry with sound bytes that was built from the damaged entry ``source``; ``run`` rebuilds it."""

    key: str
    stage: str
    source: str


class ArtifactStore:
    """Committed entries by (stage, key); see the module docstring.

    ``root`` is a directory (``Path``) or a URI string (``s3://bucket/prefix``,
    ``file:///dir``). For S3, ``s3_endpoint`` / ``s3_region`` name the server
    (see :mod:`pipeline.storage.s3` for the environment variables that
    override them). ``lease_ttl_s`` is how long a lease outlives its holder's
    last heartbeat.
    """

    def __init__(
        self,
        root: Path | str,
        lock_mode: LockMode = "flock",
        lock_timeout_s: float = 6 * 3600.0,
        stale_after_s: float = 60.0,
        *,
        s3_endpoint: str | None = None,
        s3_region: str | None = None,
        lease_ttl_s: float = DEFAULT_TTL_S,
        backend: Any = None,
    ) -> None:
        self.backend = backend or open_backend(root, lock_mode, lock_timeout_s, stale_after_s, s3_endpoint, s3_region)
        self.lock_mode: LockMode = lock_mode
        self.lock_timeout_s = lock_timeout_s
        self.stale_after_s = stale_after_s
        self.lease_ttl_s = lease_ttl_s

    @property
    def remote(self) -> bool:
        """True for an object store (no local directory behind ``root``)."""
        return bool(self.backend.remote)

    @property
    def location(self) -> str:
        # no str() around it: that once hid a backend whose location was a bound method
        loc = self.backend.location
        if not isinstance(loc, str):
            raise TypeError(f"{type(self.backend).__name__}.location is {type(loc).__name__}, not str")
        return loc

    def __repr__(self) -> str:
        return f"ArtifactStore({self.location!r})"

    # ---- layout -------------------------------------------------------
    def _ensure(self) -> None:
        self.backend.ensure()

    def exists(self) -> bool:
        """True once the store has been created (something was written to it); reading never creates it."""
        return bool(self.backend.exists())

    def workdir(self, name: str) -> Path:
        """The local directory of the work area ``name`` (e.g. ``"runs"``), moved and shared with the store.

        Not created here. An object store has no local directories: StoreError, saying to use a directory store.
        """
        if not name or name.startswith(".") or any(sep in name for sep in "/\\"):
            raise StoreError(f"work area {name!r}: give a plain folder name (no '/', not starting with '.')")
        return Path(self.backend.workdir(name))

    def entry_dir(self, stage: str, key: str) -> Path | PurePosixPath:
        return self.backend.entry_dir(stage, key)

    def journal(self, key: str) -> ShardJournal:
        return self.backend.journal(key)

    def lock(self, key: str) -> KeyLock:
        return self.backend.lock(key)

    # ---- reading ------------------------------------------------------
    def get(self, stage: str, key: str, quick_check: bool = True) -> Entry | None:
        """The committed entry, None when absent; CorruptEntryError when damaged.

        The quick check (manifest parses, part files present with their
        recorded sizes) costs a few stat calls (one listing on S3); ``verify``
        re-hashes.
        """
        return self.backend.get(stage, key, quick_check)

    def iter_entries(self, stage: str | None = None) -> Iterator[Entry | DamagedEntry]:
        """Every committed entry (unreadable ones as DamagedEntry), in a stable order."""
        return self.backend.iter_entries(stage)

    def find(self, key_prefix: str) -> Entry:
        """The entry whose key starts with ``key_prefix`` (at least 4 hex digits)."""
        if len(key_prefix) < 4:
            raise KeyArgumentError(f"key prefix {key_prefix!r} is too short; give at least 4 hex digits")
        hits: list[Entry] = []
        damaged: list[CorruptEntryError] = []
        for stage, key in self.backend.list_keys():
            if not key.startswith(key_prefix):
                continue
            try:
                entry = self.get(stage, key, quick_check=False)
            except CorruptEntryError as exc:
                damaged.append(exc)
                continue
            if entry is not None:
                hits.append(entry)
        if not hits and damaged:  # there, but unreadable: "no entry" would send the user looking elsewhere
            raise CorruptEntryError(f"{damaged[0]}; run `hyperdcm-pipe cache verify` to move it out, then rerun to rebuild it")
        if not hits:
            raise KeyArgumentError(f"no committed entry with key {key_prefix}... in {self.location}; see `hyperdcm-pipe cache ls`")
        if len(hits) > 1:
            names = ", ".join(f"{e.stage}/{e.key[:12]}" for e in hits[:5])
            raise KeyArgumentError(f"key prefix {key_prefix} is ambiguous ({names}); give more digits")
        return hits[0]

    # ---- writing ------------------------------------------------------
    def clean_staging(self, key: str) -> int:
        """Remove staging leftovers of ``key``; call only while holding its lock."""
        return self.backend.clean_staging(key)

    def new_staging(self, key: str) -> Path:
        """A fresh local directory to write ``key``'s parts into (on the store for a directory store)."""
        return self.backend.new_staging(key)

    def open_writer(self, staging: Path, schema: TableSchema, provenance: Mapping[str, Any]) -> EntryWriter:
        return self.backend.open_writer(staging, schema, provenance)

    def commit(
        self,
        staging: Path,
        writer: EntryWriter,
        manifest: dict[str, Any],
        replace: bool = False,
        packages: Iterable[str] = (),
    ) -> Entry:
        """Finish ``writer``, write the manifest last, and publish (rename, or create-only put).

        When another writer published ``key`` first (and ``replace`` is
        false), theirs stands and is returned; ``staging`` is gone either way.
        """
        return self.backend.commit(staging, writer, manifest, replace=replace, packages=packages)

    # ---- removal ------------------------------------------------------
    def remove(self, stage: str, key: str, why: str = "gc") -> None:
        self.backend.remove(stage, key, why)

    def remove_unless_leased(self, stage: str, key: str) -> bool:
        """gc's removal: take the entry out, look at the leases once more, put it back if one names it.

        Returns True when the entry is gone.
        """
        return bool(self.backend.remove_unless_leased(stage, key, self.leased_keys))

    def quarantine(self, stage: str, key: str) -> Path | PurePosixPath | None:
        """Take a damaged entry out of the index but keep its files for inspection."""
        return self.backend.quarantine(stage, key)

    def empty_trash(self, older_than_s: float = 0.0) -> int:
        return self.backend.empty_trash(older_than_s)

    def stale_staging(self, grace_s: float) -> list[Path]:
        """Leftovers whose writer is gone: lock free, not leased, older than ``grace_s``.

        Staging and partial dirs; on an object store also parts no manifest
        names (relative ``PurePosixPath``s). Remove each with ``remove_leftover``.
        """
        return self.backend.stale_staging(grace_s, self.leased_keys())

    def remove_leftover(self, path: Path | PurePosixPath) -> None:
        self.backend.remove_leftover(path)

    # ---- verification -------------------------------------------------
    def verify(self, entry: Entry) -> list[str]:
        """Re-hash every part file, then check the manifest's row count; return the problems found (empty = sound)."""
        problems = self.backend.verify(entry)
        if not problems:  # the digests cover the footers but not the manifest's count
            problem = entry.row_count_problem()
            problems = [problem] if problem else []
        return problems

    def built_from(self, damaged: Iterable[str]) -> list[tuple[Entry, str]]:
        """Every entry built, directly or through others, from one of the ``damaged`` keys, with that key.

        Its own bytes may be sound, but it may have been computed from the damage, so
        ``cache verify`` marks it (:meth:`mark_for_rebuild`) and the next ``run`` rebuilds it
        from sound inputs; it stays readable until then.
        """
        bad = set(damaged)
        entries = [e for e in self.iter_entries() if isinstance(e, Entry)]
        out: list[tuple[Entry, str]] = []
        grew = True
        while grew:  # inputs may be listed after their users: repeat until nothing new is reached
            grew = False
            for e in entries:
                if e.key in bad:
                    continue
                hit = next((k for k in (e.manifest.get("inputs") or {}).values() if k in bad), None)
                if hit is not None:
                    bad.add(e.key)
                    out.append((e, hit))
                    grew = True
        return out

    def mark_for_rebuild(self, built_from: Iterable[tuple[Entry, str]]) -> None:
        """Mark each (entry, damaged key it was built from) so the next ``run`` rebuilds the entry in place."""
        for entry, source in built_from:
            self.backend.mark_rebuild(entry.key, json.dumps({"stage": entry.stage, "source": source}).encode())

    def rebuild_marks(self) -> dict[str, RebuildMark]:
        """Key -> its mark, for every entry ``cache verify`` marked and no ``run`` has rebuilt yet."""
        out: dict[str, RebuildMark] = {}
        for key, raw in self.backend.read_rebuild_marks().items():
            try:
                data = json.loads(raw)
                out[key] = RebuildMark(key, str(data["stage"]), str(data["source"]))
            except (ValueError, KeyError, TypeError):  # a torn mark still says "rebuild": never dropped
                out[key] = RebuildMark(key, "?", "?")
        return out

    def clear_rebuild_mark(self, key: str) -> None:
        """Called once ``key`` is rebuilt from sound inputs."""
        self.backend.clear_rebuild(key)

    # ---- pins ---------------------------------------------------------
    def pin(self, name: str, keys: Iterable[str]) -> None:
        self.backend.pin(name, keys)

    def pinned_keys(self, exclude_prefix: str = "") -> set[str]:
        """The keys every pin names, leaving out the pins whose name starts with ``exclude_prefix`` (if any)."""
        return self.backend.pinned_keys(exclude_prefix)

    # ---- leases -------------------------------------------------------
    def lease(
        self, keys: Iterable[str], holder: str, ttl_s: float | None = None, kind: LeaseKind = "read"
    ) -> Lease:
        """A lease on ``keys`` while the ``with`` block runs: gc keeps those entries.

        ::

            with store.lease(keys, holder=f"train {run_id}") as lease:
                entries = [store.get(stage, k) for stage, k in ...]  # look up *after* taking it
                ...
                lease.add(more_keys)

        A heartbeat thread renews it every ``ttl_s / 3``; it lapses ``ttl_s``
        after the holder stops (killed, hung, lost the mount), at once for a
        dead process on the gc's own host.
        """
        return Lease(self.backend, keys, holder, ttl_s if ttl_s is not None else self.lease_ttl_s, kind)

    def leases(self) -> list[LeaseRecord]:
        """The live leases."""
        return live_leases(self.backend)

    def leased_keys(self) -> set[str]:
        return {k for rec in self.leases() for k in rec.keys}

    def prune_leases(self, min_age_s: float = 0.0) -> int:
        """Delete the records of expired or dead holders; returns how many."""
        return prune_dead_leases(self.backend, min_age_s)


def store_holding(path: Path, area: str) -> ArtifactStore | None:
    """The directory store whose work area ``area`` is ``path`` or holds it directly; None when there is none.

    ``store_holding(run_dir, "runs")`` finds the store a training run directory was written into.
    """
    from pipeline.storage.local import root_holding

    root = root_holding(Path(path).resolve(), area)
    return ArtifactStore(root) if root is not None else None


def open_store(settings: StoreSettings, base_dir: Path, override: Path | str | None = None) -> ArtifactStore:
    """The store a project config names (``[store]`` settings), or ``override`` (``--artifacts``).

    A relative directory is relative to ``base_dir``, ``~`` is the home directory; a URI (``s3://...``)
    is taken as it is.
    """
    root: Path | str
    # "~/store" as the shell would read it: a literal "~" folder in the project would be a second, empty
    # store (every entry rebuilt), and a folder named "~" invites a fatal `rm -rf ~`
    if override is not None:
        root = override if uri_scheme(str(override)) else expand_home(override, "--artifacts (or HYPERDCM_ARTIFACTS)")
    elif uri_scheme(settings.path):
        root = settings.path
    else:
        root = base_dir / expand_home(settings.path, "store.path")
    return ArtifactStore(
        root,
        lock_mode=settings.lock,
        lock_timeout_s=settings.lock_timeout_s,
        stale_after_s=settings.soft_lock_stale_after_s,
        s3_endpoint=settings.s3_endpoint,
        s3_region=settings.s3_region,
        lease_ttl_s=settings.lease_ttl_s,
    )
