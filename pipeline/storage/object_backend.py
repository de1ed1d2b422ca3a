"""A store on object storage (S3 and the like): create-only commits, first manifest wins.

Layout (only this module and :mod:`pipeline.store` know it)::

    <root>/STORE.json                                      layout version
    <root>/<stage>/<key[:2]>/<key>/manifest.json           the commit point, created once
    <root>/<stage>/<key[:2]>/<key>/data/part-00000.<w>.parquet  parts, under the writer's unique token <w>
                                                           (layout 1: beside the manifest, no data/)
    <root>/.locks/<key>.json                               a writer's lock object (heartbeat inside)
    <root>/.leases/<id>.json                               readers' and writers' leases
    <root>/.partial/<key>/shard-000000.parquet             finished shards of an interrupted entry
    <root>/.trash/<key>.<why>.<time>.<rand>/               quarantined entries; gc's restore copies
    <root>/.pins/<name>.json                               key sets gc must keep
    <root>/.rebuild/<key>.json                             sound entries built from a damaged one: `run` rebuilds them
    <state dir>/object-staging/<store id>/<key>.<token>/   local: parts are written and hashed here

A commit uploads the parts under names no other writer uses, then publishes
the manifest with a create-only put. Of two writers of one key exactly one
put succeeds; the other deletes its parts and returns the winner's entry. A
reader only trusts a manifest, and a manifest only names parts that were
uploaded before it, so a reader sees a whole entry or none. Parts nobody's
manifest names (a writer killed between upload and publish) are removed by
``cache gc`` once older than ``--grace`` and not locked or leased, and so are
multipart uploads it began and never finished (parts the server keeps, and
bills, without any object to show them).

The per-key lock is a lock *object* (``.locks/<key>.json``) created with the
same create-only put and renewed with ``If-Match`` puts; one whose heartbeat
is older than the stale time (or whose holder ran on this node and has
exited) is taken over by an ``If-Match`` put, so of two breakers only one
succeeds. Staleness is judged by the waiter watching the object stop changing
(its own monotonic clock), the holder's ``beat`` only shortening that wait, so
a holder whose clock runs behind is not broken while it beats. It only saves
duplicate work: correctness rests on the manifest's create-only put alone.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path, PurePosixPath
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import CorruptEntryError, LockTimeoutError, StoreError
from pipeline.filehash import default_state_dir
from pipeline.locks import holder_dead, node_id
from pipeline.storage.entry import (
    LAYOUT_VERSION,
    MANIFEST,
    DamagedEntry,
    Entry,
    EntryWriter,
    check_store_marker,
    complete_manifest,
    manifest_problem,
    new_staging_dir,
    read_pin,
)
from pipeline.storage.objects import ObjectClient, ObjInfo, PreconditionFailed
from schemas.table import TableSchema

_PARALLEL = 16
# how stale_staging names an unfinished multipart upload; no object key starts with it
_UPLOADS = ".uploads"


def _parse_manifest(raw: bytes, stage: str, key: str) -> dict[str, Any]:
    manifest = json.loads(raw)
    problem = manifest_problem(manifest, stage, key)
    if problem:
        raise ValueError(problem)
    return manifest


class ObjectLock:
    """A per-key writer lock held as an object; see the module docstring."""

    def __init__(self, client: ObjectClient, key: str, timeout_s: float, stale_after_s: float) -> None:
        self.client = client
        self.key = key
        self.timeout_s = timeout_s
        self.stale_after_s = stale_after_s
        self.heartbeat_s = max(stale_after_s / 6.0, 0.05)
        self._token = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex}"
        self._etag: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.lost = False  # someone judged us stale and took over: our commit is still safe (create-only)

    def _body(self, since: float) -> bytes:
        return json.dumps(
            {"token": self._token, "host": socket.gethostname(), "pid": os.getpid(), "node": node_id(), "since": since, "beat": time.time()}
        ).encode()

    def _state(self) -> tuple[dict[str, Any], str] | None:
        got = self.client.get(self.key)
        if got is None:
            return None
        try:
            data = json.loads(got[0])
        except json.JSONDecodeError:
            data = {}
        return (data if isinstance(data, dict) else {}), got[1]

    def __enter__(self) -> ObjectLock:
        deadline = time.monotonic() + self.timeout_s
        since = time.time()
        poll = 0.05
        seen: tuple[str, float] | None = None  # the holder's etag and when (our monotonic clock) we first saw it
        while True:
            try:
                self._etag = self.client.put(self.key, self._body(since), if_none_match=True)
                break
            except PreconditionFailed:
                pass
            st = self._state()
            if st is None:
                continue  # released meanwhile: try again at once
            data, etag = st
            if seen is None or seen[0] != etag:
                seen = (etag, time.monotonic())
            if self._stale(data, time.monotonic() - seen[1]) or holder_dead(data):
                try:  # take over a dead holder's lock; of two breakers only one If-Match put succeeds
                    self._etag = self.client.put(self.key, self._body(since), if_match=etag)
                    break
                except PreconditionFailed:
                    continue
            if time.monotonic() > deadline:
                raise LockTimeoutError(
                    f"{self.client.uri(self.key)}: waited {self.timeout_s:.0f}s for another writer of this entry "
                    f"({data.get('host')}, pid {data.get('pid')}); if no other run is active anywhere, delete that object"
                )
            time.sleep(poll)
            poll = min(poll * 1.5, 0.5, max(self.stale_after_s / 4.0, 0.05))
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, args=(since,), name="objectlock-heartbeat", daemon=True)
        self._thread.start()
        return self

    def _stale(self, data: dict[str, Any], unchanged_s: float) -> bool:
        """Whether the holder has stopped beating, given how long this waiter has watched its object unchanged.

        The ``beat`` it wrote is its own clock's: a live holder whose clock runs behind looks stale by it
        alone, one whose clock runs ahead never does. Every beat rewrites the object, so an object that
        does not change while we watch is the sign that holds on any clock: an old ``beat`` counts once
        we have seen a couple of heartbeats go missing, and an object unchanged for ``stale_after_s``
        counts whatever its ``beat`` says.
        """
        beat = float(data.get("beat", 0.0) or 0.0)
        if unchanged_s > self.stale_after_s:
            return True
        return time.time() - beat > self.stale_after_s and unchanged_s > 2.0 * self.heartbeat_s

    def _beat(self, since: float) -> None:
        while not self._stop.wait(self.heartbeat_s):
            try:
                self._etag = self.client.put(self.key, self._body(since), if_match=self._etag)
            except PreconditionFailed:
                self.lost = True
                return
            except Exception:  # a flaky endpoint: try again next beat
                continue

    def __exit__(self, et, e, tb) -> None:  # type: ignore[no-untyped-def]
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        try:
            st = self._state()
            if st is not None and st[0].get("token") == self._token:  # never release a lock someone took over
                self.client.delete([self.key])
        except Exception:  # it goes stale on its own
            pass

    def held_by_other(self) -> bool:
        st = self._state()
        if st is None:
            return False
        data = st[0]
        fresh = time.time() - float(data.get("beat", 0.0) or 0.0) <= self.stale_after_s
        return data.get("token") != self._token and fresh and not holder_dead(data)


class ObjectShardJournal:
    """:class:`pipeline.shards.ShardJournal` on an object store: every shard one object, put whole."""

    def __init__(self, client: ObjectClient, prefix: str) -> None:
        self.client = client
        self.prefix = prefix.rstrip("/") + "/"
        self.root = client.uri(self.prefix.rstrip("/"))

    def _key(self, index: int) -> str:
        return f"{self.prefix}shard-{index:06d}.parquet"

    def completed(self) -> set[int]:
        out = set()
        for o in self.client.list(self.prefix):
            name = o.key.rsplit("/", 1)[-1]
            if name.startswith("shard-") and name.endswith(".parquet"):
                out.add(int(name[6:-8]))
        return out

    def write(self, index: int, table: pa.Table) -> None:
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink, compression="zstd")
        self.client.put(self._key(index), sink.getvalue().to_pybytes())

    def read(self, index: int) -> pa.Table:
        got = self.client.get(self._key(index))
        if got is None:
            raise FileNotFoundError(self.client.uri(self._key(index)))
        return pq.read_table(pa.BufferReader(got[0]))

    def clear(self) -> None:
        self.client.delete([o.key for o in self.client.list(self.prefix)])


#: after how long a store that has not answered its first request is said to be slow
SLOW_CONTACT_S = 5.0


class ObjectBackend:
    remote = True

    def __init__(
        self,
        client: ObjectClient,
        lock_timeout_s: float = 6 * 3600.0,
        stale_after_s: float = 60.0,
        staging_dir: Path | None = None,
    ) -> None:
        self.client = client
        self.root = client.uri()
        self.lock_timeout_s = lock_timeout_s
        self.stale_after_s = stale_after_s
        store_id = hashlib.sha256(self.root.encode()).hexdigest()[:12]
        self.staging_root = staging_dir or (default_state_dir() / "object-staging" / store_id)
        self._ensured = False
        self._manifests: dict[str, dict[str, Any]] = {}  # key -> manifest read by this process (gc's orphan scan)
        # as the local store does on every open: a newer version's store (or a damaged STORE.json) is
        # refused before `cache ls/verify/gc` or `status` read or remove anything, not only once a write
        # comes; one GET per open
        got = self._first_contact()
        if got is not None:
            self._check_marker(got[0])
            self._ensured = True  # ensure() would only read and check it again

    def _first_contact(self) -> tuple[bytes, str] | None:
        """STORE.json, or None; a store that does not answer is a StoreError, and one that is slow to is said.

        Without network or credentials a client retries for a long time (pyarrow's GCS client for 15 minutes
        unless told otherwise), and a command that opens a store printed nothing meanwhile."""
        import warnings

        notice = threading.Timer(
            SLOW_CONTACT_S,
            lambda: warnings.warn(
                f"{self.root} has not answered in {SLOW_CONTACT_S:.0f} s; still trying (Ctrl-C stops; check the network, "
                "the credentials and the address)",
                stacklevel=1,
            ),
        )
        notice.daemon = True
        notice.start()
        try:
            return self.client.get("STORE.json")
        except OSError as exc:
            reason = " ".join(str(exc).split())
            reason = reason if len(reason) <= 300 else reason[:300] + " ..."
            raise StoreError(
                f"{self.root}: the object store did not answer ({reason}); check the network, the credentials "
                "and the address, or give --artifacts a local directory"
            ) from None
        finally:
            notice.cancel()

    @property
    def location(self) -> str:
        return self.root

    # ---- naming -------------------------------------------------------
    def _prefix(self, stage: str, key: str) -> str:
        return f"{stage}/{key[:2]}/{key}/"

    def entry_dir(self, stage: str, key: str) -> PurePosixPath:
        return PurePosixPath(self.client.fs_path(self._prefix(stage, key).rstrip("/")))

    def _entry(self, stage: str, key: str, manifest: dict[str, Any]) -> Entry:
        p = self._prefix(stage, key).rstrip("/")
        self._manifests[key] = manifest
        return Entry(PurePosixPath(self.client.fs_path(p)), manifest, fs=self._fs_handle(), uri=self.client.uri(p))

    def _fs_handle(self) -> Any:
        factory = getattr(self.client, "fs_factory", None)
        return factory if factory is not None else self.client.fs

    # ---- layout -------------------------------------------------------
    def exists(self) -> bool:
        return self.client.get("STORE.json") is not None

    def workdir(self, name: str) -> Path:
        raise StoreError(
            f"{self.root}: an object store holds pipeline entries only, not the work area {name!r} "
            "(training runs, reports and evaluation need local directories); "
            "use a directory store (--artifacts DIR, which may be on NFS)"
        )

    def ensure(self) -> None:
        if self._ensured:
            return
        got = self.client.get("STORE.json")
        if got is None:
            self._probe_conditional_put()
            body = json.dumps({"layout": LAYOUT_VERSION, "created_by": "hyperdcm-pipe", "commits": "create-only manifest"}) + "\n"
            try:
                self.client.put("STORE.json", body.encode(), if_none_match=True)
            except PreconditionFailed:  # another process created the store at the same moment
                pass
            got = self.client.get("STORE.json")
        if got is None:
            raise StoreError(f"{self.client.uri('STORE.json')}: vanished right after it was created; retry")
        self._check_marker(got[0])
        self._ensured = True

    def _check_marker(self, raw: bytes) -> None:
        check_store_marker(raw, self.client.uri("STORE.json"), str(self.root), "use another prefix", "a new prefix")

    def _probe_conditional_put(self) -> None:
        """Refuse a server that ignores If-None-Match: on it two writers could both publish."""
        probe = f".probe/{uuid.uuid4().hex}"
        self.client.put(probe, b"1", if_none_match=True)
        try:
            self.client.put(probe, b"2", if_none_match=True)
        except PreconditionFailed:
            return
        finally:
            self.client.delete([probe])
        raise StoreError(
            f"{self.root}: the server accepted a second create-only put of one object (it ignores If-None-Match), "
            "so two writers of an entry could both publish; use a server with conditional writes (AWS S3, recent MinIO)"
        )

    def journal(self, key: str) -> ObjectShardJournal:
        return ObjectShardJournal(self.client, f".partial/{key}")

    def lock(self, key: str) -> ObjectLock:
        return ObjectLock(self.client, f".locks/{key}.json", self.lock_timeout_s, self.stale_after_s)

    # ---- reading ------------------------------------------------------
    def _sizes(self, stage: str, key: str) -> dict[str, int]:
        prefix = self._prefix(stage, key)
        return {o.key[len(prefix) :]: o.size for o in self.client.list(prefix)}

    def get(self, stage: str, key: str, quick_check: bool = True) -> Entry | None:
        prefix = self._prefix(stage, key)
        got = self.client.get(prefix + MANIFEST)
        if got is None:
            return None
        try:
            manifest = _parse_manifest(got[0], stage, key)
        except (json.JSONDecodeError, KeyError, ValueError, TypeError) as exc:
            raise CorruptEntryError(f"{self.client.uri(prefix.rstrip('/'))}: manifest.json is unreadable ({exc})") from None
        if quick_check:
            sizes = self._sizes(stage, key)
            where = self.client.uri(prefix.rstrip("/"))
            for f in manifest["files"]:
                size = sizes.get(f["name"])
                if size is None:
                    raise CorruptEntryError(f"{where}: part file {f['name']} is missing")
                if size != f["size"]:
                    raise CorruptEntryError(f"{where}: {f['name']} is {size} bytes, manifest says {f['size']}")
        return self._entry(stage, key, manifest)

    def _stages(self, stage: str | None) -> list[str]:
        if stage:
            return [stage]
        return [s for s in self.client.list_dirs("") if not s.startswith(".")]

    def _listing(self, stage: str | None) -> Iterator[tuple[str, str, list[ObjInfo]]]:
        """(stage, key, objects under the entry's prefix) for every entry prefix, in key order."""
        for s in self._stages(stage):
            groups: dict[str, list[ObjInfo]] = defaultdict(list)
            for o in self.client.list(f"{s}/"):
                parts = o.key.split("/")
                # stage/fan/key/manifest.json, stage/fan/key/data/part-*.parquet (layout 1: stage/fan/key/part-*)
                if len(parts) not in (4, 5) or len(parts[1]) != 2 or parts[2].startswith("."):
                    continue
                groups[parts[2]].append(o)
            for key in sorted(groups):
                yield s, key, groups[key]

    def list_keys(self) -> Iterator[tuple[str, str]]:
        for s, key, objs in self._listing(None):
            if any(o.key.endswith("/" + MANIFEST) for o in objs):
                yield s, key

    def iter_entries(self, stage: str | None = None) -> Iterator[Entry | DamagedEntry]:
        found = [(s, k) for s, k, objs in self._listing(stage) if any(o.key.endswith("/" + MANIFEST) for o in objs)]

        def load(sk: tuple[str, str]) -> Entry | DamagedEntry | None:
            s, k = sk
            try:
                return self.get(s, k, quick_check=False)
            except CorruptEntryError as exc:
                return DamagedEntry(s, k, self.entry_dir(s, k), str(exc).split(": ", 1)[-1])

        with ThreadPoolExecutor(max_workers=min(_PARALLEL, max(len(found), 1))) as pool:
            for item in pool.map(load, found):
                if item is not None:
                    yield item

    # ---- writing ------------------------------------------------------
    def clean_staging(self, key: str) -> int:
        n = 0
        if self.staging_root.exists():
            for p in self.staging_root.glob(f"{key}.*"):
                shutil.rmtree(p, ignore_errors=True)
                n += 1
        return n

    def new_staging(self, key: str) -> Path:
        self.ensure()
        return new_staging_dir(self.staging_root, key)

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
        prefix = self._prefix(stage, key)
        token = uuid.uuid4().hex[:12]
        uploaded: list[str] = []
        try:
            for f in files:
                local = staging / f["name"]
                stem = f["name"][: -len(".parquet")] if f["name"].endswith(".parquet") else f["name"]
                f["name"] = f"{stem}.{token}.parquet"
                self.client.upload(prefix + f["name"], local)
                uploaded.append(prefix + f["name"])
            full = {**complete_manifest(manifest, writer, files, packages), "writer": token}
            body = (json.dumps(full, indent=2, sort_keys=True) + "\n").encode()
            mkey = prefix + MANIFEST
            try:
                existing = self.client.get(mkey) if replace else None
                if existing is not None:  # --force: the old parts become orphans, gc takes them after --grace
                    self.client.put(mkey, body, if_match=existing[1])
                else:
                    self.client.put(mkey, body, if_none_match=True)
                back = self.client.get(mkey)  # read back: catches a server that silently ignored the condition
                won = back is not None and json.loads(back[0]).get("writer") == token
            except PreconditionFailed:
                won = False
            if not won:  # another writer published first: theirs stands
                self.client.delete(uploaded)
                uploaded = []
                entry = self.get(stage, key)
                if entry is None:
                    raise StoreError(f"{self.client.uri(mkey)}: lost the publish race but found no manifest; retry")
                return entry
            uploaded = []
            return self._entry(stage, key, full)
        except BaseException:
            if uploaded:
                try:
                    self.client.delete(uploaded)
                except Exception:  # gc removes unreferenced parts later
                    pass
            raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    # ---- removal ------------------------------------------------------
    def _trash_prefix(self, key: str, why: str) -> str:
        return f".trash/{key}.{why}.{int(time.time())}.{uuid.uuid4().hex[:6]}/"

    def _referenced(self, stage: str, key: str, raw: bytes) -> list[str] | None:
        prefix = self._prefix(stage, key)
        try:
            return [prefix + f["name"] for f in _parse_manifest(raw, stage, key)["files"]]
        except (json.JSONDecodeError, KeyError, ValueError, TypeError):
            return None

    def remove(self, stage: str, key: str, why: str = "gc") -> None:
        prefix = self._prefix(stage, key)
        got = self.client.get(prefix + MANIFEST)
        if got is None:
            return
        parts = self._referenced(stage, key, got[0])
        self.client.delete([prefix + MANIFEST])  # the entry leaves the index here, in one step
        self.client.delete(parts if parts is not None else [o.key for o in self.client.list(prefix)])
        self._manifests.pop(key, None)

    def remove_unless_leased(self, stage: str, key: str, leased: Callable[[], set[str]]) -> bool:
        prefix = self._prefix(stage, key)
        got = self.client.get(prefix + MANIFEST)
        if got is None:
            return False
        parts = self._referenced(stage, key, got[0]) or []
        keep = self._trash_prefix(key, "gc") + MANIFEST
        self.client.put(keep, got[0])  # to put back if a lease shows up
        self.client.delete([prefix + MANIFEST])
        if key in leased():
            try:
                self.client.put(prefix + MANIFEST, got[0], if_none_match=True)
            except PreconditionFailed:  # published again meanwhile: theirs stands
                pass
            self.client.delete([keep])
            return False
        self.client.delete([*parts, keep])
        self._manifests.pop(key, None)
        return True

    def quarantine(self, stage: str, key: str) -> PurePosixPath | None:
        prefix = self._prefix(stage, key)
        got = self.client.get(prefix + MANIFEST)
        if got is None:
            return None
        parts = self._referenced(stage, key, got[0])
        if parts is None:  # unreadable manifest: take everything under the entry's prefix along
            parts = [o.key for o in self.client.list(prefix) if not o.key.endswith("/" + MANIFEST)]
        dest = self._trash_prefix(key, "corrupt")
        self.client.put(dest + MANIFEST, got[0])
        for p in parts:
            try:
                self.client.copy(p, dest + p.rsplit("/", 1)[-1])
            except StoreError:  # a missing part is often why it is quarantined
                pass
        self.client.delete([prefix + MANIFEST])
        self.client.delete(parts)
        self._manifests.pop(key, None)
        return PurePosixPath(self.client.fs_path(dest.rstrip("/")))

    def empty_trash(self, older_than_s: float = 0.0) -> int:
        now = time.time()
        doomed, dirs = [], set()
        for o in self.client.list(".trash/"):
            if now - o.mtime >= older_than_s:
                doomed.append(o.key)
                dirs.add(o.key.split("/")[1])
        self.client.delete(doomed)
        return len(dirs)

    def stale_staging(self, grace_s: float, leased: set[str] | None = None) -> list[Path | PurePosixPath]:
        """Leftovers of writers that are gone: local staging dirs, remote partial journals, unreferenced parts,
        unfinished multipart uploads (as ``.uploads/<upload id>/<object key>``).

        Each is older than ``grace_s``, its key is neither locked nor leased.
        Remote ones come back as paths relative to the store's root.
        """
        now = time.time()
        leased = leased or set()
        out: list[Path | PurePosixPath] = []
        locked: dict[str, bool] = {}

        def busy(key: str) -> bool:
            if key in leased:
                return True
            if key not in locked:
                locked[key] = self.lock(key).held_by_other()
            return locked[key]

        if self.staging_root.exists():
            for p in sorted(self.staging_root.iterdir()):
                key = p.name.split(".", 1)[0]
                if now - p.stat().st_mtime >= grace_s and not busy(key):
                    out.append(p)
        journals: dict[str, float] = {}
        for o in self.client.list(".partial/"):
            k = o.key.split("/")[1]
            journals[k] = max(journals.get(k, 0.0), o.mtime)
        for k, newest in sorted(journals.items()):
            if now - newest >= grace_s and not busy(k):
                out.append(PurePosixPath(".partial", k))
        for s, key, objs in self._listing(None):
            prefix = self._prefix(s, key)
            names = {o.key[len(prefix) :]: o for o in objs}
            if MANIFEST in names:
                manifest = self._manifests.get(key)
                if manifest is None:
                    try:
                        entry = self.get(s, key, quick_check=False)
                    except CorruptEntryError:
                        continue  # verify's business, not gc's
                    if entry is None:
                        continue
                    manifest = entry.manifest
                referenced = {f["name"] for f in manifest["files"]} | {MANIFEST}
            else:
                referenced = set()
            for name, o in sorted(names.items()):
                if name not in referenced and now - o.mtime >= grace_s and not busy(key):
                    out.append(PurePosixPath(o.key))
        for u in self.client.list_uploads(""):
            parts = u.key.split("/")
            # an entry's part (<stage>/<fan>/<key>/[data/]<name>) or a journal's shard (.partial/<key>/<name>)
            key = parts[1] if parts[0] == ".partial" else parts[2] if len(parts) >= 4 and not parts[0].startswith(".") else ""
            if key and now - u.initiated >= grace_s and not busy(key):
                out.append(PurePosixPath(_UPLOADS, u.upload_id, u.key))
        return out

    def remove_leftover(self, path: Path | PurePosixPath) -> None:
        if isinstance(path, Path):
            shutil.rmtree(path, ignore_errors=True)
        elif path.parts[0] == _UPLOADS:
            self.client.abort_upload("/".join(path.parts[2:]), path.parts[1])
        elif path.parts[0] == ".partial":
            self.client.delete([o.key for o in self.client.list(f"{path.as_posix()}/")])
        else:
            self.client.delete([path.as_posix()])

    # ---- verification -------------------------------------------------
    def verify(self, entry: Entry) -> list[str]:
        problems = []
        stage, key = entry.stage, entry.key
        prefix = self._prefix(stage, key)
        sizes = self._sizes(stage, key)
        for f in entry.manifest["files"]:
            size = sizes.get(f["name"])
            if size is None:
                problems.append(f"{f['name']} is missing")
                continue
            if size != f["size"]:
                problems.append(f"{f['name']} is {size} bytes, manifest says {f['size']}")
                continue
            h = hashlib.sha256()
            for chunk in self.client.read_chunks(prefix + f["name"]):
                h.update(chunk)
            if h.hexdigest() != f["sha256"]:
                problems.append(f"{f['name']} does not match its sha256 (bytes changed in the store)")
        return problems

    # ---- pins ---------------------------------------------------------
    def pin(self, name: str, keys: Iterable[str]) -> None:
        wanted = sorted(set(keys))
        got = self.client.get(f".pins/{name}.json")
        if got is not None:
            try:
                if read_pin(name, got[0], self.client.uri(f".pins/{name}.json")) == wanted:
                    return  # pinned already: a fully cached rerun writes nothing (read-only credentials serve it)
            except StoreError:
                pass
        self.client.put(f".pins/{name}.json", json.dumps(wanted).encode())

    def _read_many(self, keys: list[str]) -> list[tuple[str, bytes | None]]:
        def one(k: str) -> tuple[str, bytes | None]:
            got = self.client.get(k)
            return k, got[0] if got else None

        if len(keys) <= 1:
            return [one(k) for k in keys]
        with ThreadPoolExecutor(max_workers=min(_PARALLEL, len(keys))) as pool:
            return list(pool.map(one, keys))

    def pinned_keys(self, exclude_prefix: str = "") -> set[str]:
        out: set[str] = set()
        names = [o.key for o in self.client.list(".pins/") if o.key.endswith(".json")]
        names = [n for n in names if not (exclude_prefix and n.rsplit("/", 1)[-1].startswith(exclude_prefix))]
        for name, raw in self._read_many(names):
            if raw is None:
                continue
            out.update(read_pin(name.rsplit("/", 1)[-1], raw, self.client.uri(name)))
        return out

    # ---- rebuild marks ------------------------------------------------
    def mark_rebuild(self, key: str, data: bytes) -> None:
        self.client.put(f".rebuild/{key}.json", data)

    def read_rebuild_marks(self) -> dict[str, bytes]:
        names = [o.key for o in self.client.list(".rebuild/") if o.key.endswith(".json")]
        return {k.rsplit("/", 1)[-1][: -len(".json")]: raw for k, raw in self._read_many(names) if raw is not None}

    def clear_rebuild(self, key: str) -> None:
        self.client.delete([f".rebuild/{key}.json"])

    # ---- leases (pipeline.storage.leases.LeaseBackend) ----------------
    def write_lease(self, lease_id: str, data: bytes) -> None:
        self.client.put(f".leases/{lease_id}.json", data)

    def delete_lease(self, lease_id: str) -> None:
        self.client.delete([f".leases/{lease_id}.json"])

    def read_leases(self) -> list[tuple[str, dict[str, Any] | None, float]]:
        now = time.time()
        objs = {o.key: o for o in self.client.list(".leases/") if o.key.endswith(".json")}
        out: list[tuple[str, dict[str, Any] | None, float]] = []
        for k, raw in self._read_many(sorted(objs)):
            if raw is None:
                continue
            try:
                data = json.loads(raw)
            except json.JSONDecodeError:
                data = None
            lease_id = k.rsplit("/", 1)[-1][: -len(".json")]
            out.append((lease_id, data if isinstance(data, dict) else None, now - objs[k].mtime))
        return out
