"""A store whose contents were edited, damaged or replaced: every command ends in a damaged entry or a
one-line StoreError, never a library traceback, and `run` rebuilds what was lost."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest

from pipeline.errors import CorruptEntryError, StoreError
from pipeline.shards import ShardJournal
from pipeline.store import ArtifactStore, DamagedEntry, EntryWriter
from schemas.table import TableSchema
from tests.conftest import run_cli

SCHEMA = TableSchema("t", 1, pa.schema([("i", pa.int64())]))
KEY = "ab" + "7" * 62


def _commit(store: ArtifactStore, key: str = KEY, rows: int = 30) -> Path:
    staging = store.new_staging(key)
    writer = EntryWriter(staging, SCHEMA, {"stage": "t", "key": key})
    writer.write(pa.RecordBatch.from_pydict({"i": list(range(rows))}, schema=SCHEMA.arrow), "t")
    manifest = {"key": key, "stage": "t", "config": {}, "inputs": {}, "unit": {"scene": "A", "recording": "r"}}
    return Path(store.commit(staging, writer, manifest).path)


def _part(m: dict[str, Any]) -> dict[str, Any]:
    return m["files"][0]


#: hand edits that leave valid JSON of the wrong shape; each must read as a damaged entry
EDITS: dict[str, Callable[[dict[str, Any]], Any]] = {
    "rows not a number": lambda m: {**m, "rows": "seven"},
    "rows missing": lambda m: {k: v for k, v in m.items() if k != "rows"},
    "rows edited, parts not": lambda m: {**m, "rows": m["rows"] + 1},
    "files a string": lambda m: {**m, "files": "data/part-00000.parquet"},
    "files a table": lambda m: {**m, "files": {"a": 1}},
    "files empty": lambda m: {**m, "files": []},
    "part without size": lambda m: {**m, "files": [{k: v for k, v in _part(m).items() if k != "size"}]},
    "part without name": lambda m: {**m, "files": [{k: v for k, v in _part(m).items() if k != "name"}]},
    "size a string": lambda m: {**m, "files": [{**_part(m), "size": "big"}]},
    "part outside the entry": lambda m: {**m, "files": [{**_part(m), "name": "../../../STORE.json"}]},
    "absolute part": lambda m: {**m, "files": [{**_part(m), "name": "/etc/hostname"}]},
    "not an object": lambda m: [m],
    "another stage": lambda m: {**m, "stage": "other"},
    "unit a string": lambda m: {**m, "unit": "A"},
    "inputs a list": lambda m: {**m, "inputs": ["x"]},
    "report a list": lambda m: {**m, "report": [1]},
    "created not a time": lambda m: {**m, "created": "yesterday"},
    "layout a string": lambda m: {**m, "layout": "2"},
}


@pytest.mark.parametrize("edit", list(EDITS))
def test_a_manifest_of_the_wrong_shape_is_a_damaged_entry(tmp_path: Path, edit: str) -> None:
    store = ArtifactStore(tmp_path / "s")
    path = _commit(store)
    mpath = path / "manifest.json"
    mpath.write_text(json.dumps(EDITS[edit](json.loads(mpath.read_text()))))
    with pytest.raises(CorruptEntryError, match=r"manifest.json is unreadable"):
        store.get("t", KEY)
    listed = list(store.iter_entries())
    assert [type(e) for e in listed] == [DamagedEntry] and listed[0].key == KEY
    assert store.quarantine("t", KEY) is not None and not path.exists()  # verify can move it out
    assert store.get("t", KEY) is None  # and the key is free to be rebuilt


def test_an_entry_folder_or_manifest_of_the_wrong_kind_is_a_damaged_entry(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    path = _commit(store)
    (path / "manifest.json").unlink()
    (path / "manifest.json").mkdir()
    with pytest.raises(CorruptEntryError, match="manifest.json is unreadable"):
        store.get("t", KEY)
    shutil.rmtree(path)
    path.write_text("not a folder")
    with pytest.raises(CorruptEntryError, match="is a file, not an entry folder"):
        store.get("t", KEY)
    store.quarantine("t", KEY)
    assert not path.exists() and store.get("t", KEY) is None


@pytest.mark.parametrize(
    "marker, said",
    [
        ('{"layout": 9}', "store layout 9, this hyperdcm-pipe reads layouts 1, 2"),
        ("{{{", "STORE.json: unreadable"),
        ("[2]", "STORE.json: unreadable"),
        ('{"layout": "2"}', "STORE.json: 'layout' is '2', not a whole number"),  # was "store layout 2, this reads layouts 1, 2"
        ('{"layout": true}', "STORE.json: 'layout' is True, not a whole number"),  # was read as layout 1
        ("[" * 5000 + "]" * 5000, "STORE.json: unreadable"),  # RecursionError, exit 70
        (None, "STORE.json: unreadable"),  # a folder
    ],
)
def test_a_store_this_version_cannot_read_is_refused_before_anything_reads_it(tmp_path: Path, marker: str | None, said: str) -> None:
    root = tmp_path / "s"
    _commit(ArtifactStore(root))
    (root / "STORE.json").unlink()
    if marker is None:
        (root / "STORE.json").mkdir()
    else:
        (root / "STORE.json").write_text(marker)
    # not only writers: `status`, `cache ls` and `cache gc` open the store the same way
    with pytest.raises(StoreError, match=said):
        ArtifactStore(root)


def test_files_where_the_store_keeps_folders_are_one_line_errors(tmp_path: Path) -> None:
    root = tmp_path / "s"
    root.write_text("x")
    with pytest.raises(StoreError, match="is a file, not an artifact store directory"):
        ArtifactStore(root)
    root.unlink()
    _commit(ArtifactStore(root))
    (root / ".trash").write_text("x")
    with pytest.raises(StoreError, match=r"\.trash: is a file where the store keeps a folder"):
        ArtifactStore(root)
    (root / ".trash").unlink()
    shutil.rmtree(root / "t")
    (root / "t").write_text("x")  # a stage folder
    store = ArtifactStore(root)
    with pytest.raises(StoreError, match=r"/t: is a file where the store keeps a folder"):
        store.get("t", KEY)


@pytest.mark.parametrize("pin", ["5", '{"a": 1}', "[1, 2]", "not json"])
def test_an_unreadable_pin_stops_gc_instead_of_unpinning(tmp_path: Path, pin: str) -> None:
    store = ArtifactStore(tmp_path / "s")
    store.pin("run1", [KEY])
    (tmp_path / "s" / ".pins" / "run2.json").write_text(pin)
    with pytest.raises(StoreError, match=r"run2.json is not a list of entry keys"):
        store.pinned_keys()
    (tmp_path / "s" / ".pins" / "run2.json").unlink()
    assert store.pinned_keys() == {KEY}


def test_find_names_a_damaged_entry_instead_of_saying_there_is_none(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    path = _commit(store)
    (path / "manifest.json").write_text("{")
    with pytest.raises(CorruptEntryError, match=rf"{KEY}: manifest.json is unreadable.*cache verify"):
        store.find(KEY[:8])


def test_a_damaged_shard_is_computed_again_instead_of_failing_every_rerun(tmp_path: Path) -> None:
    journal = ShardJournal(tmp_path / "j")
    tables = [pa.table({"i": list(range(n * 10, n * 10 + 10))}) for n in range(3)]
    for n, t in enumerate(tables):
        journal.write(n, t)
    sound = journal._path(1).read_bytes()
    journal._path(1).write_bytes(sound[:40])  # torn: no footer
    assert journal.completed() == {0, 2} and not journal._path(1).exists()
    journal.write(1, tables[1])
    data = bytearray(sound)
    data[4:40] = bytes(36)  # the footer reads, the pages do not
    journal._path(1).write_bytes(bytes(data))
    assert 1 in journal.completed()
    with pytest.raises(StoreError, match=r"shard-000001.parquet: a finished shard .* is damaged") as said:
        journal.read(1)
    assert "\n" not in str(said.value)  # one line, whatever pyarrow said
    assert 1 not in journal.completed()  # removed: the rerun computes it
    assert journal.read(2).equals(tables[2])


def test_cache_commands_and_run_on_a_hand_edited_manifest(toy_project: Path) -> None:
    """The user's view: `cache ls --format json` stays JSON, `verify` moves the entry out (exit 1), `run` rebuilds it."""
    run_cli(["run", "toy"], toy_project, check=True)
    manifests = sorted((toy_project / "artifacts" / "numbers").glob("*/*/manifest.json"))
    edited = manifests[0]
    m = json.loads(edited.read_text())
    edited.write_text(json.dumps({**m, "files": [{k: v for k, v in m["files"][0].items() if k != "size"}]}))
    ls = run_cli(["cache", "ls", "--format", "json"], toy_project)
    doc = json.loads(ls.stdout)
    assert ls.returncode == 0 and len(doc["damaged"]) == 1 and m["key"] in doc["damaged"][0]
    assert len(doc["entries"]) == len(list((toy_project / "artifacts").glob("*/*/*/manifest.json"))) - 1
    status = run_cli(["status", "--format", "json"], toy_project)
    assert status.returncode == 0, status.stderr
    verify = run_cli(["cache", "verify"], toy_project)
    assert verify.returncode == 1 and f"DAMAGED numbers/{m['key']}" in verify.stdout
    assert not edited.exists()
    marked = verify.stdout.count("REBUILD ")  # entries built from it: rebuilt with it
    rerun = run_cli(["run", "toy"], toy_project, check=True)
    assert rerun.stdout.startswith(f"{1 + marked} built") and edited.exists()
    assert run_cli(["cache", "verify"], toy_project).returncode == 0
