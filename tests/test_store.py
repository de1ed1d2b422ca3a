"""The store: atomic commits, streaming writes, verification, locks."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.errors import CorruptEntryError, LockTimeoutError, StageError, StoreError
from pipeline.locks import SoftLock, make_lock
from pipeline.store import ArtifactStore, EntryWriter
from schemas.table import TableSchema

SCHEMA = TableSchema("t", 1, pa.schema([("i", pa.int64()), ("blob", pa.binary())]))


def _commit(store: ArtifactStore, key: str, batches: list[pa.RecordBatch], **writer_kw):
    staging = store.new_staging(key)
    writer = EntryWriter(staging, SCHEMA, {"stage": "t", "key": key}, **writer_kw)
    for b in batches:
        writer.write(b, "t")
    return store.commit(staging, writer, {"key": key, "stage": "t", "config": {}, "inputs": {}})


def _batch(start: int, n: int, blob: bytes = b"x" * 100) -> pa.RecordBatch:
    return pa.RecordBatch.from_pydict({"i": list(range(start, start + n)), "blob": [blob] * n}, schema=SCHEMA.arrow)


def test_commit_layout_manifest_and_provenance(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "store")
    key = "ab" + "0" * 62
    entry = _commit(store, key, [_batch(0, 10), _batch(10, 5)])
    assert entry.path == tmp_path / "store" / "t" / "ab" / key
    m = json.loads((entry.path / "manifest.json").read_text())
    assert m["rows"] == 15 and m["key"] == key and m["schema"]["version"] == 1
    assert {"size", "sha256", "name", "rows"} <= set(m["files"][0])
    assert "pyarrow" in m["packages"] and m["created"]
    part = entry.part_paths[0]
    assert pq.ParquetFile(part).metadata.row_group(0).column(0).compression == "ZSTD"
    prov = json.loads(pq.read_schema(part).metadata[b"hyperdcm"])
    assert prov["key"] == key
    assert entry.read().column("i").to_pylist() == list(range(15))
    assert not list((tmp_path / "store" / ".staging").iterdir())


def test_large_output_streams_in_row_groups_and_parts(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    blob = bytes(range(256)) * 40  # ~10 KB rows, incompressible enough
    entry = _commit(
        store, "cd" + "1" * 62, [_batch(i * 50, 50, blob) for i in range(40)], row_group_rows=100, part_bytes=1 << 20
    )
    assert entry.num_rows == 2000
    assert len(entry.part_paths) >= 5  # rolled over at ~1 MiB
    groups = [pq.ParquetFile(p).metadata.num_row_groups for p in entry.part_paths]
    assert sum(groups) == 20  # 100-row groups: buffered, never the whole output at once
    assert sum(b.num_rows for b in entry.iter_batches()) == 2000


@pytest.mark.parametrize("delta", [+7, -7])
def test_a_manifest_row_count_that_disagrees_with_the_parts_is_refused(tmp_path: Path, delta: int) -> None:
    """Sound parts, a manifest whose "rows" was edited: every read names the entry, verify reports it."""
    store = ArtifactStore(tmp_path / "s")
    key = "cd" + "2" * 62
    entry = _commit(store, key, [_batch(i * 50, 50, bytes(range(256)) * 40) for i in range(8)], row_group_rows=50, part_bytes=1 << 20)
    held = entry.num_rows
    assert len(entry.part_paths) >= 2 and sum(b.num_rows for b in entry.iter_batches()) == held
    mpath = Path(entry.path) / "manifest.json"
    manifest = json.loads(mpath.read_text())
    manifest["rows"] = held + delta
    manifest["files"][-1]["rows"] += delta  # a consistent edit: only the footers can tell
    mpath.write_text(json.dumps(manifest))
    edited = store.get("t", key)
    assert edited is not None and edited.num_rows == held + delta
    said = rf"{edited.location}: the parts hold {'at least ' if delta < 0 else ''}\d+ rows, the manifest says {held + delta} \(stage t, key {key[:12]}\)"
    got = 0
    with pytest.raises(CorruptEntryError, match=said):
        for batch in edited.iter_batches(columns=["i"]):
            got += batch.num_rows
    assert got <= held + delta  # never more rows than the manifest's count were handed out
    with pytest.raises(CorruptEntryError, match=said):
        edited.read(columns=["i"])  # a column subset is checked too
    assert store.verify(edited) == [f"the parts hold {held} rows, the manifest says {held + delta}"]


def test_schema_mismatch_names_the_stage_and_columns(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    writer = EntryWriter(store.new_staging("ee" * 32), SCHEMA, {})
    bad = pa.RecordBatch.from_pydict({"i": [1], "wrong": [b"x"]})
    with pytest.raises(StageError, match=r"stage 'mystage'.*missing \['blob'\].*unexpected \['wrong'\]"):
        writer.write(bad, "mystage")


def test_quick_check_and_verify_catch_damage(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    key = "12" * 32
    entry = _commit(store, key, [_batch(0, 100)])
    assert store.verify(entry) == []
    part = entry.part_paths[0]
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0xFF
    part.write_bytes(bytes(data))
    assert store.get("t", key) is not None  # same size: only a re-hash can tell
    assert "does not match its sha256" in store.verify(entry)[0]
    (entry.path / "manifest.json").write_text('{"key": "12')
    with pytest.raises(CorruptEntryError, match="manifest.json is unreadable"):
        store.get("t", key)
    assert store.quarantine("t", key) is not None
    assert store.get("t", key) is None


def test_second_commit_of_a_key_keeps_the_first(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    key = "34" * 32
    first = _commit(store, key, [_batch(0, 3)])
    second = _commit(store, key, [_batch(0, 4)])
    assert second.num_rows == first.num_rows == 3
    assert len(list((tmp_path / "s" / ".staging").iterdir())) == 0


def _contended(lock_factory, n_threads: int = 4) -> list[tuple[float, float]]:
    spans: list[tuple[float, float]] = []

    def work() -> None:
        with lock_factory():
            t0 = time.monotonic()
            time.sleep(0.05)
            spans.append((t0, time.monotonic()))

    threads = [threading.Thread(target=work) for _ in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sorted(spans)


@pytest.mark.parametrize("mode", ["flock", "soft"])
def test_locks_exclude_each_other(tmp_path: Path, mode: str) -> None:
    spans = _contended(lambda: make_lock(mode, tmp_path / "k.lock", timeout_s=10))  # type: ignore[arg-type]
    assert len(spans) == 4
    for (a0, a1), (b0, _) in zip(spans, spans[1:]):
        assert b0 >= a1 - 1e-3, "two holders overlapped"


def test_soft_lock_breaks_a_dead_holders_lock(tmp_path: Path) -> None:
    dead = SoftLock(tmp_path / "k.lock", timeout_s=1, stale_after_s=0.3)
    dead.path.parent.mkdir(parents=True, exist_ok=True)
    dead.path.mkdir()  # a holder that died before its first heartbeat
    (dead.path / "owner.json").write_text('{"token": "gone"}')
    time.sleep(0.4)
    with SoftLock(tmp_path / "k.lock", timeout_s=2, stale_after_s=0.3) as lock:
        assert json.loads((lock.path / "owner.json").read_text())["token"] != "gone"
    assert not lock.path.exists()


def test_soft_lock_heartbeat_keeps_a_live_holder(tmp_path: Path) -> None:
    with SoftLock(tmp_path / "k.lock", timeout_s=5, stale_after_s=0.3):
        time.sleep(0.8)  # several stale periods: the heartbeat must keep it fresh
        waiter = SoftLock(tmp_path / "k.lock", timeout_s=0.3, stale_after_s=0.3)
        assert waiter.held_by_other()
        with pytest.raises(LockTimeoutError, match="waited"):
            waiter.__enter__()


def test_every_single_bit_flip_in_a_part_is_caught_on_read(tmp_path: Path) -> None:
    """300 random single-bit flips (seeded): each read is a CorruptEntryError, never other rows."""
    import random

    store = ArtifactStore(tmp_path / "s")
    entry = _commit(store, "ef" + "2" * 62, [_batch(0, 200, b"payload" * 20)])
    good = entry.read()
    part = entry.part_paths[0]
    original = part.read_bytes()
    first = part.stat().st_mtime_ns
    rng = random.Random(13)
    for i in range(300):
        data = bytearray(original)
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        part.write_bytes(bytes(data))
        # a new mtime per flip, as a real rewrite a tick later has: what is tested is the digest, not the memo
        os.utime(part, ns=(first + (i + 1) * 10**9, first + (i + 1) * 10**9))
        with pytest.raises(CorruptEntryError, match=r"part-00000\.parquet does not match its sha256 in the manifest"):
            store.get("t", entry.key).read()  # type: ignore[union-attr]
    part.write_bytes(original)
    assert store.get("t", entry.key).read().equals(good)  # type: ignore[union-attr]


def _flip_keeping_mtime(part: Path) -> None:
    """One bit changed in place, same size, mtime put back as ``cp -p`` or ``touch -r`` would."""
    st = part.stat()
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0x10
    time.sleep(0.05)  # the kernel stamps ctime from a clock that ticks every few ms
    part.write_bytes(bytes(data))
    os.utime(part, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert part.stat().st_mtime_ns == st.st_mtime_ns and part.stat().st_size == st.st_size


def test_a_rewrite_that_puts_the_mtime_back_is_not_trusted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The read memo keys on ctime too: same path, inode, size and mtime, other bytes, is hashed again."""
    from pipeline.storage import entry as entry_module

    monkeypatch.setattr(entry_module, "_RACY_NS", 0)  # memoise at once, as for a part older than the racy window
    store = ArtifactStore(tmp_path / "s")
    entry = _commit(store, "ef" + "3" * 62, [_batch(0, 200, b"payload" * 20)])
    assert entry.read().num_rows == 200
    part = entry.part_paths[0]
    assert any(m[0] == str(part) for m in entry_module._VERIFIED_PARTS)  # the memo holds the sound part
    _flip_keeping_mtime(part)
    with pytest.raises(CorruptEntryError, match=r"part-00000\.parquet does not match its sha256 in the manifest"):
        store.get("t", entry.key).read()  # type: ignore[union-attr]


def test_a_part_changed_within_the_racy_window_is_hashed_on_every_read(tmp_path: Path) -> None:
    """A rewrite in the same timestamp tick keeps every stamp, so a just-written part is never memoised."""
    from pipeline.storage import entry as entry_module

    store = ArtifactStore(tmp_path / "s")
    entry = _commit(store, "ef" + "4" * 62, [_batch(0, 200, b"payload" * 20)])
    part = entry.part_paths[0]
    for _ in range(2):
        assert entry.read().num_rows == 200
        assert not any(m[0] == str(part) for m in entry_module._VERIFIED_PARTS)
    _flip_keeping_mtime(part)
    with pytest.raises(CorruptEntryError, match=r"does not match its sha256 in the manifest"):
        entry.read()


def test_entry_parts_live_in_data_folder_that_reads_as_one_dataset(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    entry = _commit(store, "ef" + "2" * 62, [_batch(i * 50, 50, bytes(range(256)) * 40) for i in range(4)], row_group_rows=50, part_bytes=1 << 16)
    assert len(entry.part_paths) >= 2 and all(p.parent == entry.path / "data" for p in entry.part_paths)
    assert sorted(p.name for p in (entry.path / "data").iterdir()) == sorted(p.name for p in entry.part_paths)  # nothing else
    assert entry.data_location == str(entry.path / "data")
    assert pq.read_table(entry.path / "data").column("i").to_pylist() == list(range(200))
    assert json.loads((tmp_path / "s" / "STORE.json").read_text())["layout"] == 2


def test_layout_1_store_reads_old_entries_and_writes_new_ones_under_data(tmp_path: Path) -> None:
    """A store written before data/ existed: parts beside the manifest, STORE.json layout 1."""
    root = tmp_path / "old"
    store = ArtifactStore(root)
    old_key = "aa" + "3" * 62
    entry = _commit(store, old_key, [_batch(0, 7)])
    # turn it into what the layout-1 writer left on disk
    manifest = json.loads((entry.path / "manifest.json").read_text())
    for f in manifest["files"]:
        (entry.path / f["name"]).rename(entry.path / Path(f["name"]).name)
        f["name"] = Path(f["name"]).name
    (entry.path / "data").rmdir()
    manifest["layout"] = 1
    (entry.path / "manifest.json").write_text(json.dumps(manifest))
    (root / "STORE.json").write_text(json.dumps({"layout": 1, "created_by": "hyperdcm-pipe"}))

    store = ArtifactStore(root)
    old = store.get("t", old_key)
    assert old is not None and old.read().column("i").to_pylist() == list(range(7))
    assert old.data_location == str(old.path) and store.verify(old) == []
    new = _commit(store, "bb" + "4" * 62, [_batch(0, 3)])  # the old store takes new entries, in the new layout
    assert new.part_paths[0].parent.name == "data" and new.read().num_rows == 3
    assert {e.key for e in store.iter_entries()} == {old_key, new.key}
    (root / "STORE.json").write_text(json.dumps({"layout": 9}))
    with pytest.raises(StoreError, match="store layout 9, this hyperdcm-pipe reads layouts 1, 2"):
        ArtifactStore(root).new_staging("cc" + "5" * 62)


def test_a_work_area_is_a_named_local_folder_the_store_is_found_from(tmp_path: Path) -> None:
    from pipeline.store import store_holding

    store = ArtifactStore(tmp_path / "s")
    assert not store.exists() and store.workdir("runs") == tmp_path / "s" / "runs"  # naming it creates nothing
    assert not (tmp_path / "s").exists() and store_holding(tmp_path / "s" / "runs" / "r1", "runs") is None
    _commit(store, "cd" + "6" * 62, [_batch(0, 2)])
    run = store.workdir("runs") / "r1"
    run.mkdir(parents=True)
    assert store.exists() and {e.key for e in store.iter_entries()} == {"cd" + "6" * 62}  # not read as a stage
    for path in (run, run.parent):
        found = store_holding(path, "runs")
        assert found is not None and found.location == str(tmp_path / "s")
    assert store_holding(run, "other") is None
    for bad in ("", ".pins", "a/b"):
        with pytest.raises(StoreError, match="plain folder name"):
            store.workdir(bad)
