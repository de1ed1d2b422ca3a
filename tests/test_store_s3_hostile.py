"""Hostile contents of an S3 store (moto on loopback, as in test_store_s3.py): edited manifests, a STORE.json
of a newer layout or not JSON, garbage lock objects. Each is a damaged entry or a one-line error, never a traceback."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest

pytest.importorskip("boto3", reason="the S3 store needs boto3: pip install -e '.[s3,dev]'")
pytest.importorskip("moto", reason="the S3 tests need the moto emulator: pip install 'moto[server]' (in the dev extra)")

from pipeline.errors import CorruptEntryError, StoreError  # noqa: E402
from pipeline.store import DamagedEntry, Entry, EntryWriter  # noqa: E402
from tests.conftest import run_cli  # noqa: E402
from tests.test_store_s3 import SCHEMA, s3, s3_endpoint  # noqa: E402,F401

KEY = "4d" * 32
ROWS = 7


def _commit(store: Any, key: str = KEY, rows: int = ROWS) -> Entry:
    staging = store.new_staging(key)
    writer = EntryWriter(staging, SCHEMA, {"stage": "t", "key": key})
    writer.write(pa.RecordBatch.from_pydict({"i": list(range(rows))}, schema=SCHEMA.arrow), "t")
    return store.commit(staging, writer, {"key": key, "stage": "t", "config": {}, "inputs": {}})


EDITS: dict[str, Callable[[dict[str, Any]], Any]] = {
    "rows as a string": lambda m: {**m, "rows": str(m["rows"])},
    "a part named ../x": lambda m: {**m, "files": [{**m["files"][0], "name": "../x"}]},
    "a row total that disagrees with its parts": lambda m: {**m, "rows": m["rows"] + 1},
    "a size as a string": lambda m: {**m, "files": [{**m["files"][0], "size": str(m["files"][0]["size"])}]},
    "a list instead of an object": lambda m: [m],
}


@pytest.mark.parametrize("edit", list(EDITS))
def test_an_edited_manifest_object_is_a_damaged_entry(s3, edit: str) -> None:  # type: ignore[no-untyped-def]
    store = s3.store()
    entry = _commit(store)
    key = f"store/t/{KEY[:2]}/{KEY}/manifest.json"
    manifest = json.loads(s3.client.get_object(Bucket=s3.bucket, Key=key)["Body"].read())
    s3.client.put_object(Bucket=s3.bucket, Key=key, Body=json.dumps(EDITS[edit](manifest)).encode())
    fresh = s3.store()
    with pytest.raises(CorruptEntryError, match=f"^{entry.location}: manifest.json is unreadable"):
        fresh.get("t", KEY)
    (damaged,) = list(fresh.iter_entries())
    assert isinstance(damaged, DamagedEntry) and damaged.key == KEY
    # verify's move-out takes the entry's part along, so a rebuild starts clean
    fresh.quarantine("t", KEY)
    assert fresh.get("t", KEY) is None and s3.keys(f"t/{KEY[:2]}/") == []
    assert [k for k in s3.keys(".trash/") if k.endswith(".parquet")], "the part is kept in .trash for inspection"


@pytest.mark.parametrize("marker", [json.dumps({"layout": 99}).encode(), b"\x00\xffnot json"], ids=["newer layout", "not JSON"])
def test_a_store_json_it_cannot_read_stops_reading_commands_too(toy_project: Path, s3, marker: bytes) -> None:  # type: ignore[no-untyped-def]
    store = s3.store()
    _commit(store)
    s3.client.put_object(Bucket=s3.bucket, Key="store/STORE.json", Body=marker)
    before = s3.keys()
    with pytest.raises(StoreError, match="STORE.json: unreadable|store layout 99"):
        s3.store()
    for cmd in (["cache", "ls"], ["status"], ["cache", "verify"], ["cache", "gc", "--grace", "0", "--yes"]):
        proc = run_cli(["--artifacts", s3.uri, *cmd], toy_project, HYPERDCM_DEBUG="0")
        assert proc.returncode == 4, (cmd, proc.stdout, proc.stderr)
        assert proc.stderr.startswith("error: s3://") and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert "Traceback" not in proc.stderr
    assert s3.keys() == before, "a command changed a store whose layout it cannot read"


def test_a_garbage_lock_object_is_taken_over(s3) -> None:  # type: ignore[no-untyped-def]
    store = s3.store(stale_after_s=0.5)
    store.backend.ensure()
    s3.client.put_object(Bucket=s3.bucket, Key=f"store/.locks/{KEY}.json", Body=b"\x00garbage")
    with store.lock(KEY):
        entry = _commit(store)
    assert entry.read().column("i").to_pylist() == list(range(ROWS))
    assert s3.keys(".locks/") == [], "the lock object was left behind"
