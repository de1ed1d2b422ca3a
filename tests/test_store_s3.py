"""The store on S3: create-only commits, the CLI against s3://, reuse, races, gc.

The server is **moto, an S3 emulator running on a loopback port inside this
test, not AWS**. It is served one request at a time: moto checks
``If-None-Match`` and then writes without holding a lock, so a threaded moto
could let two conditional puts of one key both succeed, where S3 guarantees
that exactly one does. Serialising requests gives the emulator S3's
atomicity; the store's own read-back after publishing is checked separately.

Endpoint and credentials reach the CLI processes through the environment:
``HYPERDCM_S3_ENDPOINT`` and the ``AWS_*`` variables (one test uses the
``[store] s3_endpoint`` config key instead).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pytest

boto3 = pytest.importorskip("boto3", reason="the S3 store needs boto3: pip install -e '.[s3,dev]'")
pytest.importorskip("moto", reason="the S3 tests need the moto emulator: pip install 'moto[server]' (in the dev extra)")
werkzeug_app = pytest.importorskip("moto.moto_server.werkzeug_app", reason="moto's server mode needs moto[server]")

from pipeline.store import ArtifactStore, EntryWriter  # noqa: E402
from schemas.table import TableSchema  # noqa: E402
from tests.conftest import CLI, cli_env, run_cli  # noqa: E402

SCHEMA = TableSchema("t", 1, pa.schema([("i", pa.int64())]))
SLOW = ["--set", "numbers.batch_rows=10", "--set", "numbers.sleep_per_batch_s=0.1"]


class _QuietHandler(werkzeug_app.MotoRequestHandler):  # type: ignore[name-defined,misc]
    def log_request(self, *args: object, **kwargs: object) -> None:
        pass


@pytest.fixture(scope="module")
def s3_endpoint() -> Iterator[str]:
    from werkzeug.serving import make_server

    app = werkzeug_app.DomainDispatcherApplication(werkzeug_app.create_backend_app)
    server = make_server("127.0.0.1", 0, app, threaded=False, request_handler=_QuietHandler)
    thread = threading.Thread(target=server.serve_forever, name="moto-s3", daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        thread.join(timeout=10)


@pytest.fixture
def s3(s3_endpoint: str, monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    """A fresh bucket on the emulator; the environment points every process at it."""
    for var in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "HYPERDCM_S3_REGION"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "emulator")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "emulator")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    monkeypatch.setenv("HYPERDCM_S3_ENDPOINT", s3_endpoint)
    client = boto3.client("s3", endpoint_url=s3_endpoint, region_name="us-east-1")
    bucket = f"hyperdcm-{uuid.uuid4().hex[:10]}"
    client.create_bucket(Bucket=bucket)

    class S3:
        endpoint = s3_endpoint
        uri = f"s3://{bucket}/store"

        def __init__(self) -> None:
            self.bucket, self.client = bucket, client

        def keys(self, sub: str = "") -> list[str]:
            pages = client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=f"store/{sub}")
            return sorted(o["Key"][len("store/") :] for p in pages for o in p.get("Contents", []))

        def manifests(self) -> list[str]:
            return [k for k in self.keys() if k.endswith("/manifest.json") and not k.startswith(".")]

        def store(self, **kw: object) -> ArtifactStore:
            return ArtifactStore(self.uri, **kw)  # type: ignore[arg-type]

    return S3()


def _calls(log: Path) -> list[str]:
    return log.read_text().splitlines() if log.exists() else []


def test_cli_run_ls_show_and_verify_on_s3(toy_project: Path, s3, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "calls.log"
    art = ["--artifacts", s3.uri]
    run = run_cli([*art, "run", "toy"], toy_project, check=True, TOY_CALLS_LOG=str(log))
    assert "9 built" in run.stdout and s3.uri in run.stdout
    assert not (toy_project / "artifacts").exists(), "nothing may be written to the local default store"
    assert len(s3.manifests()) == 9 and len(_calls(log)) == 9
    assert not [k for k in s3.keys() if k.startswith((".locks/", ".leases/", ".probe/"))], "locks or leases left behind"

    ls = json.loads(run_cli([*art, "cache", "ls", "--format", "json"], toy_project, check=True).stdout)
    assert ls["store"] == s3.uri and len(ls["entries"]) == 9 and ls["damaged"] == []
    squares_a = next(e for e in ls["entries"] if e["stage"] == "squares" and e["scene"] == "A")
    assert squares_a["rows"] == 100 and squares_a["bytes"] > 0
    show = json.loads(run_cli([*art, "cache", "show", squares_a["key"][:10]], toy_project, check=True).stdout)
    assert show["path"].startswith(s3.uri + "/squares/") and show["config"] == {"offset": 1}

    # flip one byte of one part, keeping its size: only a re-hash can tell
    part_key = f"store/squares/{squares_a['key'][:2]}/{squares_a['key']}/{show['files'][0]['name']}"
    data = bytearray(s3.client.get_object(Bucket=s3.bucket, Key=part_key)["Body"].read())
    data[len(data) // 3] ^= 0x01
    s3.client.put_object(Bucket=s3.bucket, Key=part_key, Body=bytes(data))
    reread = run_cli([*art, "run", "total", "--scene", "A", "--force"], toy_project)  # reads the damaged part
    assert reread.returncode == 4 and "does not match its sha256 in the manifest" in reread.stderr, reread.stderr
    verify = run_cli([*art, "cache", "verify"], toy_project)
    assert verify.returncode == 1, verify.stdout + verify.stderr
    assert f"DAMAGED squares/{squares_a['key']}" in verify.stdout and "sha256" in verify.stdout
    assert "7 ok, 1 damaged, 1 built from damaged ones" in verify.stdout  # total, built from the squares, is marked
    assert [k for k in s3.keys(".trash/") if k.endswith("manifest.json")], "the damaged entry is kept in .trash for inspection"
    total_a = next(e for e in ls["entries"] if e["stage"] == "total" and e["scene"] == "A")
    assert f"REBUILD total/{total_a['key']}: built from damaged {squares_a['key'][:12]}" in verify.stdout
    assert s3.keys(f".rebuild/{total_a['key']}.json"), "total's sound bytes stay; a mark makes `run` rebuild it"
    assert json.loads(run_cli([*art, "cache", "show", total_a["key"]], toy_project, check=True).stdout)["created"] == total_a["created"]
    dry = run_cli([*art, "run", "toy", "--dry-run"], toy_project, check=True)
    assert "7 HIT, 2 MISS" in dry.stdout
    rerun = run_cli([*art, "run", "toy"], toy_project, check=True, TOY_CALLS_LOG=str(log))
    assert "2 built" in rerun.stdout and len(_calls(log)) == 11
    assert not s3.keys(".rebuild/"), "the mark goes with the rebuild"
    assert "9 ok, 0 damaged" in run_cli([*art, "cache", "verify"], toy_project, check=True).stdout


def test_a_second_process_reuses_entries_without_calling_a_stage(toy_project: Path, s3, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "calls.log"
    run_cli(["--artifacts", s3.uri, "run", "toy"], toy_project, check=True, TOY_CALLS_LOG=str(log))
    assert len(_calls(log)) == 9
    # the second process finds the store through the config file alone: [store] path and s3_endpoint
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text() + f'\n[store]\npath = "{s3.uri}"\ns3_endpoint = "{s3.endpoint}"\n')
    env = {k: v for k, v in cli_env(TOY_CALLS_LOG=str(log)).items() if k != "HYPERDCM_S3_ENDPOINT"}
    proc = subprocess.run([*CLI, "run", "toy"], cwd=toy_project, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "0 built, 0 reused from another process, 9 cached" in proc.stdout
    assert len(_calls(log)) == 9, "a cached run on S3 called a stage function"
    totals = json.loads(run_cli(["cache", "ls", "--format", "json", "--stage", "total"], toy_project, check=True).stdout)
    assert len(totals["entries"]) == 3 and totals["store"] == s3.uri


def test_two_cli_writers_on_s3_compute_each_entry_once(toy_project: Path, s3, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "calls.log"
    env = cli_env(TOY_CALLS_LOG=str(log))
    procs = [
        subprocess.Popen([*CLI, "--artifacts", s3.uri, "run", "toy", "--scene", "A", *SLOW], cwd=toy_project, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=180) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert sorted(line.split()[0] for line in _calls(log)) == ["numbers", "squares", "total"], "the lock object let both compute"
    assert "reused from another process" in " ".join(o[0] for o in outs)
    assert len(s3.manifests()) == 3


def _write(store: ArtifactStore, key: str, rows: int) -> tuple[object, object]:
    staging = store.new_staging(key)
    writer = EntryWriter(staging, SCHEMA, {"stage": "t", "key": key})
    writer.write(pa.RecordBatch.from_pydict({"i": list(range(rows))}, schema=SCHEMA.arrow), "t")
    return staging, writer


def test_racing_writers_of_one_key_publish_exactly_one_manifest(s3) -> None:  # type: ignore[no-untyped-def]
    key = "cd" * 32
    n = 4
    stores = [s3.store() for _ in range(n)]
    stores[0]._ensure()
    prepared = [_write(st, key, rows=10 + i) for i, st in enumerate(stores)]
    barrier = threading.Barrier(n)
    results: list[object] = [None] * n

    def commit(i: int) -> None:  # no lock taken: only the create-only put decides
        staging, writer = prepared[i]
        barrier.wait()
        results[i] = stores[i].commit(staging, writer, {"key": key, "stage": "t", "config": {}, "inputs": {}})  # type: ignore[arg-type]

    threads = [threading.Thread(target=commit, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    winners = {r.manifest["writer"] for r in results}  # type: ignore[attr-defined]
    assert len(winners) == 1, "two writers both published"
    assert s3.manifests() == [f"t/cd/{key}/manifest.json"]
    entry = s3.store().get("t", key)
    assert entry is not None and entry.manifest["writer"] in winners
    rows = entry.num_rows
    assert all(r.num_rows == rows for r in results)  # type: ignore[attr-defined]
    objects = [k for k in s3.keys("t/") if not k.endswith("manifest.json")]
    assert objects == [f"t/cd/{key}/{f['name']}" for f in entry.manifest["files"]], "losers' parts were left behind"
    assert entry.read().column("i").to_pylist() == list(range(rows))


def test_a_server_that_ignores_if_none_match_is_refused(s3, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    from pipeline.errors import StoreError
    from pipeline.storage.s3 import S3ObjectClient

    real_put = S3ObjectClient.put

    def ignoring(self, key, data, if_none_match=False, if_match=None):  # type: ignore[no-untyped-def]
        return real_put(self, key, data)

    monkeypatch.setattr(S3ObjectClient, "put", ignoring)
    with pytest.raises(StoreError, match="ignores If-None-Match"):
        s3.store().new_staging("ef" * 32)


def test_a_killed_writers_lock_object_goes_stale(toy_project: Path, s3, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    marker = tmp_path / "halfway"
    proc = subprocess.Popen([*CLI, "--artifacts", s3.uri, "run", "numbers", "--scene", "A", *SLOW], cwd=toy_project,
                            env=cli_env(TOY_MARKER=str(marker)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not marker.exists():
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(s3.keys(".locks/")) == 1 and s3.manifests() == []
    # as if the writer had run on another machine: its pid means nothing here, only the heartbeat's age counts
    lock_key = "store/" + s3.keys(".locks/")[0]
    body = json.loads(s3.client.get_object(Bucket=s3.bucket, Key=lock_key)["Body"].read())
    s3.client.put_object(Bucket=s3.bucket, Key=lock_key, Body=json.dumps({**body, "node": "another-machine/boot/1", "beat": time.time()}))
    t0 = time.monotonic()
    rerun = run_cli(["--artifacts", s3.uri, "run", "numbers", "--scene", "A", "--set", "store.soft_lock_stale_after_s=1.5", *SLOW],
                    toy_project, check=True)
    assert "1 built" in rerun.stdout and time.monotonic() - t0 >= 1.5, "the lock was broken before it went stale"
    assert s3.keys(".locks/") == [] and len(s3.manifests()) == 1


def test_gc_on_s3_keeps_leased_entries_and_removes_orphans(toy_project: Path, s3) -> None:  # type: ignore[no-untyped-def]
    art = ["--artifacts", s3.uri]
    run_cli([*art, "run", "toy", "--scene", "A"], toy_project, check=True)
    run_cli([*art, "run", "toy", "--scene", "A", "--set", "squares.offset=7"], toy_project, check=True)
    ls = json.loads(run_cli([*art, "cache", "ls", "--format", "json"], toy_project, check=True).stdout)
    dry = run_cli([*art, "run", "toy", "--scene", "A", "--dry-run"], toy_project, check=True).stdout
    doomed = [e for e in ls["entries"] if e["key"][:12] not in dry]
    assert len(doomed) == 2
    # a writer killed between uploading a part and publishing its manifest: invisible to readers
    orphan_key = "ee" * 32
    s3.client.put_object(Bucket=s3.bucket, Key=f"store/numbers/ee/{orphan_key}/part-00000.deadbeef0000.parquet", Body=b"x" * 10)
    s3.client.put_object(Bucket=s3.bucket, Key=f"store/.partial/{orphan_key}/shard-000000.parquet", Body=b"y")
    store = s3.store()
    assert store.get("numbers", orphan_key) is None
    assert orphan_key not in {e.key for e in store.iter_entries()}

    with store.lease([e["key"] for e in doomed], holder="test trainer", ttl_s=0.6):
        time.sleep(1.0)
        gc = run_cli([*art, "cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
        assert "0 entries" in gc.stdout and "2 unreachable ones kept" in gc.stdout, gc.stdout
        assert "2 staging dirs" in gc.stdout  # the orphan part and the stale journal
        assert len(s3.manifests()) == 5
    assert not [k for k in s3.keys() if orphan_key in k], "the orphan part and journal should be gone"
    assert s3.keys(".leases/") == []
    gc = run_cli([*art, "cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
    assert "2 entries" in gc.stdout, gc.stdout
    assert len(s3.manifests()) == 3
    assert s3.keys(".trash/") == []
    left = {k.split("/")[2] for k in s3.keys() if not k.startswith(".") and "/" in k}
    assert left == {e["key"] for e in ls["entries"]} - {e["key"] for e in doomed}, "parts of removed entries remain"
    assert "3 HIT, 0 MISS" in run_cli([*art, "run", "toy", "--scene", "A", "--dry-run"], toy_project, check=True).stdout


def test_gc_on_s3_aborts_unfinished_multipart_uploads_of_writers_that_are_gone(toy_project: Path, s3) -> None:  # type: ignore[no-untyped-def]
    art = ["--artifacts", s3.uri]
    run_cli([*art, "run", "toy", "--scene", "A"], toy_project, check=True)

    def begin(key: str) -> str:  # what upload_file leaves behind when its process is killed between parts
        upload = s3.client.create_multipart_upload(Bucket=s3.bucket, Key=f"store/{key}")["UploadId"]
        s3.client.upload_part(Bucket=s3.bucket, Key=f"store/{key}", UploadId=upload, PartNumber=1, Body=b"z" * 1024)
        return str(upload)

    def unfinished() -> set[str]:
        return {u["Key"] for u in s3.client.list_multipart_uploads(Bucket=s3.bucket, Prefix="store/").get("Uploads", [])}

    gone, busy = "ab" * 32, "cd" * 32
    begin(f"numbers/ab/{gone}/data/part-00000.0123456789ab.parquet")
    begin(f".partial/{gone}/shard-000001.parquet")
    begin(f"numbers/cd/{busy}/data/part-00000.0123456789ab.parquet")
    # outside the store's prefix: another tenant's upload in the same bucket is not ours to abort
    s3.client.create_multipart_upload(Bucket=s3.bucket, Key="elsewhere/big.bin")
    assert len(unfinished()) == 3

    store = s3.store()
    with store.lock(busy):  # a live writer of that key, still uploading
        dry = run_cli([*art, "cache", "gc", "--grace", "0", "--dry-run"], toy_project, check=True).stdout
        assert dry.count("would remove staging leftover") == 2, dry
        assert len(unfinished()) == 3, "a dry run aborted an upload"
        run_cli([*art, "cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
        assert unfinished() == {f"store/numbers/cd/{busy}/data/part-00000.0123456789ab.parquet"}
    # moto reports every upload as begun in 2010, so --grace is checked against a start of now
    from pipeline.storage.objects import UploadInfo

    client = store.backend.client
    listed = list(client.list_uploads(""))
    young = [UploadInfo(u.key, u.upload_id, time.time()) for u in listed]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(client, "list_uploads", lambda prefix: iter(young))
        assert store.stale_staging(3600) == [] and len(store.stale_staging(0)) == 1
    run_cli([*art, "cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
    assert unfinished() == set()
    others = s3.client.list_multipart_uploads(Bucket=s3.bucket, Prefix="elsewhere/").get("Uploads", [])
    assert len(others) == 1
    assert " 0 MISS" in run_cli([*art, "run", "toy", "--scene", "A", "--dry-run"], toy_project, check=True).stdout


def test_an_interrupted_sharded_stage_resumes_from_its_journal_on_s3(toy_project: Path, s3, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "calls.log"
    art = ["--artifacts", s3.uri]
    crashed = run_cli([*art, "run", "chunked", "--scene", "A"], toy_project, TOY_CALLS_LOG=str(log), TOY_CRASH_AFTER="4")
    assert crashed.returncode == 9
    assert len([k for k in s3.keys(".partial/") if k.endswith(".parquet")]) == 4
    run_cli([*art, "run", "chunked", "--scene", "A"], toy_project, check=True, TOY_CALLS_LOG=str(log))
    shards = [line for line in _calls(log) if line.startswith("chunked-shard")]
    assert shards == [f"chunked-shard {i}" for i in range(10)], "finished shards were recomputed"
    assert s3.keys(".partial/") == []
    entry = json.loads(run_cli([*art, "cache", "ls", "--format", "json", "--stage", "chunked"], toy_project, check=True).stdout)["entries"][0]
    assert entry["rows"] == 100


def test_an_object_store_has_no_work_area_and_says_what_to_use(s3) -> None:  # type: ignore[no-untyped-def]
    from pipeline.errors import StoreError

    store = s3.store()
    assert not store.exists()
    store.backend.ensure()
    assert store.exists()
    with pytest.raises(StoreError, match=r"holds pipeline entries only, not the work area 'runs'.*--artifacts DIR"):
        store.workdir("runs")


def test_an_s3_entry_pickles_for_worker_processes(s3) -> None:  # type: ignore[no-untyped-def]
    import pickle

    store = s3.store()
    key = "ab" * 32
    staging, writer = _write(store, key, rows=5)
    store.commit(staging, writer, {"key": key, "stage": "t", "config": {}, "inputs": {}})  # type: ignore[arg-type]
    entry = store.get("t", key)
    assert entry is not None and entry.location == f"{s3.uri}/t/ab/{key}"
    clone = pickle.loads(pickle.dumps(entry))
    assert clone.read().column("i").to_pylist() == list(range(5))
    assert sum(b.num_rows for b in clone.iter_batches()) == 5


def test_entry_data_folder_on_s3_reads_as_one_dataset(s3) -> None:  # type: ignore[no-untyped-def]
    import pyarrow.dataset as pads
    from pyarrow import fs as pafs

    store = s3.store()
    key = "da" + "7" * 62
    schema = TableSchema("t", 1, pa.schema([("i", pa.int64())]))
    staging = store.new_staging(key)
    writer = EntryWriter(staging, schema, {"stage": "t", "key": key})
    writer.write(pa.table({"i": list(range(12))}), "t")
    entry = store.commit(staging, writer, {"key": key, "stage": "t", "config": {}, "inputs": {}})
    parts = [k for k in s3.keys(f"t/da/{key}/") if not k.endswith("manifest.json")]
    assert parts and all(k.startswith(f"t/da/{key}/data/part-") for k in parts)
    assert entry.data_location == f"{s3.uri}/t/da/{key}/data" and store.get("t", key).read().num_rows == 12
    filesystem = pafs.S3FileSystem(endpoint_override=s3.endpoint, region="us-east-1", access_key="emulator", secret_key="emulator", scheme="http")
    table = pads.dataset(f"{s3.bucket}/store/t/da/{key}/data", filesystem=filesystem, format="parquet").to_table()
    assert sorted(table.column("i").to_pylist()) == list(range(12))
