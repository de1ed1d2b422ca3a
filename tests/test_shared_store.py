"""A store that several processes (or machines, over NFS) share: soft locks, leases, gc.

Everything here runs against a local directory with ``lock = "soft"``, the
mode meant for shared filesystems; it checks the protocol (mkdir locks with a
heartbeat, lease records, gc's second look), not an NFS server's semantics.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow as pa
import pytest

from pipeline.locks import node_id
from pipeline.store import ArtifactStore, EntryWriter
from schemas.table import TableSchema
from tests.conftest import CLI, REPO, cli_env, run_cli

SOFT = '\n[store]\nlock = "soft"\n'
SLOW = ["--set", "numbers.batch_rows=10", "--set", "numbers.sleep_per_batch_s=0.1"]
SCHEMA = TableSchema("t", 1, pa.schema([("i", pa.int64())]))


def _soft(project: Path) -> None:
    cfg = project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text() + SOFT)


def _calls(log: Path) -> list[str]:
    return log.read_text().splitlines() if log.exists() else []


def _manifests(project: Path) -> list[Path]:
    return [p for p in (project / "artifacts").rglob("manifest.json") if ".trash" not in p.parts]


def _wait_for(path: Path, proc: subprocess.Popen, what: str, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert proc.poll() is None, f"{what}: process ended early ({proc.returncode})"
        assert time.monotonic() < deadline, f"{what}: timed out"
        time.sleep(0.02)


def test_soft_locks_two_processes_build_each_entry_once(toy_project: Path, tmp_path: Path) -> None:
    _soft(toy_project)
    log = tmp_path / "calls.log"
    env = cli_env(TOY_CALLS_LOG=str(log))
    procs = [
        subprocess.Popen([*CLI, "run", "toy", "--scene", "A", *SLOW], cwd=toy_project, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert sorted(line.split()[0] for line in _calls(log)) == ["numbers", "squares", "total"], "an entry was computed twice"
    assert "reused from another process" in " ".join(o[0] for o in outs)
    assert len(_manifests(toy_project)) == 3
    locks = toy_project / "artifacts" / ".locks"
    assert not any(p.suffix == ".softlock" for p in locks.iterdir()), "a soft lock was left behind"


def _kill_mid_write(project: Path, tmp_path: Path) -> Path:
    """Start a writer, SIGKILL it halfway; return the lock directory it left."""
    marker = tmp_path / "halfway"
    proc = subprocess.Popen(
        [*CLI, "run", "numbers", "--scene", "A", *SLOW], cwd=project, env=cli_env(TOY_MARKER=str(marker)),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    _wait_for(marker, proc, "writer")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    held = [p for p in (project / "artifacts" / ".locks").iterdir() if p.suffix == ".softlock"]
    assert len(held) == 1, "the killed writer should have left its lock directory"
    return held[0]


def test_soft_lock_of_a_writer_killed_on_this_machine_is_broken_at_once(toy_project: Path, tmp_path: Path) -> None:
    _soft(toy_project)
    lock = _kill_mid_write(toy_project, tmp_path)
    # a stale time of an hour and a lock timeout of 20 s: a lock not broken at once would end this rerun in a
    # LockTimeoutError (exit 4), so success says the dead pid was seen, with no wall-clock bound to race
    never_stale = ["--set", "store.soft_lock_stale_after_s=3600", "--set", "store.lock_timeout_s=20"]
    rerun = run_cli(["run", "numbers", "--scene", "A", *never_stale, *SLOW], toy_project)
    assert rerun.returncode == 0 and "1 built" in rerun.stdout, (rerun.stdout, rerun.stderr)
    assert not lock.exists() and len(_manifests(toy_project)) == 1


def test_soft_lock_of_a_writer_killed_elsewhere_is_broken_after_the_stale_time(toy_project: Path, tmp_path: Path) -> None:
    _soft(toy_project)
    lock = _kill_mid_write(toy_project, tmp_path)
    owner = json.loads((lock / "owner.json").read_text())
    owner["node"] = "another-machine/boot/1"  # its pid means nothing here: only the heartbeat's age counts
    (lock / "owner.json").write_text(json.dumps(owner))
    t0 = time.monotonic()
    # the waiter judges staleness by its own setting; a short one keeps the test quick
    rerun = run_cli(["run", "numbers", "--scene", "A", "--set", "store.soft_lock_stale_after_s=1.5", *SLOW], toy_project, check=True)
    waited = time.monotonic() - t0
    assert "1 built" in rerun.stdout
    assert waited >= 1.5, f"the lock was broken after {waited:.2f}s, before it went stale"
    assert not lock.exists() and len(_manifests(toy_project)) == 1


def _holder_script(store: Path, keys: list[str], ready: Path, release: Path, ttl: float = 0.6) -> list[str]:
    code = (
        "import sys, time; from pathlib import Path\n"
        f"sys.path.insert(0, {str(REPO)!r})\n"
        "from pipeline.store import ArtifactStore\n"
        f"store = ArtifactStore(Path({str(store)!r}))\n"
        f"with store.lease({keys!r}, holder='test reader', ttl_s={ttl}):\n"
        f"    Path({str(ready)!r}).touch()\n"
        f"    while not Path({str(release)!r}).exists():\n"
        "        time.sleep(0.05)\n"
    )
    return [sys.executable, "-c", code]


def _unreachable_keys(project: Path) -> list[str]:
    ls = json.loads(run_cli(["cache", "ls", "--format", "json"], project, check=True).stdout)
    dry = run_cli(["run", "toy", "--scene", "A", "--dry-run"], project, check=True).stdout
    return [e["key"] for e in ls["entries"] if e["key"][:12] not in dry]


def test_gc_keeps_entries_a_live_lease_names_and_collects_them_after(toy_project: Path, tmp_path: Path) -> None:
    _soft(toy_project)
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    run_cli(["run", "toy", "--scene", "A", "--set", "squares.offset=7"], toy_project, check=True)
    doomed = _unreachable_keys(toy_project)
    assert len(doomed) == 2  # squares and total of offset=7
    ready, release = tmp_path / "ready", tmp_path / "release"
    holder = subprocess.Popen(_holder_script(toy_project / "artifacts", doomed, ready, release), env=cli_env())
    try:
        _wait_for(ready, holder, "lease holder")
        time.sleep(1.5)  # several heartbeats: a lease of ttl 0.6 s stays live only by being renewed
        gc = run_cli(["cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
        assert "0 entries" in gc.stdout and "2 unreachable ones kept" in gc.stdout, gc.stdout
        assert len(_manifests(toy_project)) == 5
        release.touch()
        assert holder.wait(timeout=30) == 0
    finally:
        if holder.poll() is None:
            holder.kill()
    assert not list((toy_project / "artifacts" / ".leases").glob("*.json")), "a released lease left its record"
    gc = run_cli(["cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
    assert "2 entries" in gc.stdout, gc.stdout
    assert len(_manifests(toy_project)) == 3


def test_gc_ignores_the_lease_of_a_killed_holder(toy_project: Path, tmp_path: Path) -> None:
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    run_cli(["run", "toy", "--scene", "A", "--set", "squares.offset=7"], toy_project, check=True)
    doomed = _unreachable_keys(toy_project)
    ready = tmp_path / "ready"
    holder = subprocess.Popen(_holder_script(toy_project / "artifacts", doomed, ready, tmp_path / "never", ttl=3600), env=cli_env())
    _wait_for(ready, holder, "lease holder")
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    assert len(list((toy_project / "artifacts" / ".leases").glob("*.json"))) == 1  # not expired for an hour
    gc = run_cli(["cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
    assert "2 entries" in gc.stdout, gc.stdout  # same host, dead pid: the lease counts for nothing
    assert not list((toy_project / "artifacts" / ".leases").glob("*.json")), "gc should prune dead holders' leases"


def test_gc_spares_a_writer_mid_write(toy_project: Path, tmp_path: Path) -> None:
    _soft(toy_project)
    marker = tmp_path / "halfway"
    writer = subprocess.Popen(
        [*CLI, "run", "numbers", "--scene", "A", "--set", "numbers.batch_rows=10", "--set", "numbers.sleep_per_batch_s=0.25"],
        cwd=toy_project, env=cli_env(TOY_MARKER=str(marker)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    _wait_for(marker, writer, "writer")
    staging = list((toy_project / "artifacts" / ".staging").iterdir())
    assert len(staging) == 1
    gc = run_cli(["cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
    assert "0 staging dirs" in gc.stdout, gc.stdout
    out, err = writer.communicate(timeout=120)
    assert writer.returncode == 0, err
    assert "1 built" in out
    assert "1 ok, 0 damaged" in run_cli(["cache", "verify"], toy_project, check=True).stdout


# ---- leases, in-process ----------------------------------------------------


def _commit(store: ArtifactStore, key: str) -> None:
    staging = store.new_staging(key)
    writer = EntryWriter(staging, SCHEMA, {"stage": "t", "key": key})
    writer.write(pa.RecordBatch.from_pydict({"i": [1, 2]}, schema=SCHEMA.arrow), "t")
    store.commit(staging, writer, {"key": key, "stage": "t", "config": {}, "inputs": {}})


def test_lease_heartbeat_keeps_it_live_and_release_removes_it(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    with store.lease(["k1"], holder="reader", ttl_s=0.3) as lease:
        time.sleep(1.0)  # three times the ttl: alive only through renewals
        assert store.leased_keys() == {"k1"} and lease.renewals >= 3
        lease.add(["k2"])
        assert store.leased_keys() == {"k1", "k2"}
        rec = store.leases()[0]
        assert rec.holder == "reader" and rec.host == socket.gethostname() and rec.pid == os.getpid()
    assert store.leased_keys() == set()
    assert not list((tmp_path / "s" / ".leases").glob("*.json"))


def test_expired_and_foreign_leases(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    now = time.time()
    here = socket.gethostname()
    for lease_id, host, node, expires, key in [
        ("expired", "other-host", "other-host/b/1", now - 1, "old"),
        ("foreign", "other-host", "other-host/b/1", now + 600, "theirs"),  # another machine, within its ttl: live
        ("deadpid", here, node_id(), now + 600, "dead"),  # this node, pid gone: dead at once
        ("container", here, f"{here}/b/999", now + 600, "sibling"),  # same host name, other pid namespace: live
    ]:
        rec = {"id": lease_id, "holder": "x", "kind": "read", "host": host, "node": node, "pid": 2**22 + 12345,
               "keys": [key], "created": now, "expires": expires}
        store.backend.write_lease(lease_id, json.dumps(rec).encode())
    assert store.leased_keys() == {"theirs", "sibling"}
    assert store.prune_leases() == 2
    assert sorted(r.id for r in store.leases()) == ["container", "foreign"]


def test_gc_second_look_puts_back_an_entry_leased_meanwhile(tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path / "s")
    key = "ab" * 32
    _commit(store, key)
    # a reader's lease that gc's first look missed shows up before the entry is deleted
    assert store.backend.remove_unless_leased("t", key, lambda: {key}) is False
    entry = store.get("t", key)
    assert entry is not None and entry.read().num_rows == 2
    assert store.remove_unless_leased("t", key) is True
    assert store.get("t", key) is None


def test_object_backend_over_a_pyarrow_filesystem(tmp_path: Path) -> None:
    """The object layout and create-only commits without S3: ObjectBackend over pyarrow's LocalFileSystem."""
    import pyarrow.fs as pafs

    from pipeline.storage.object_backend import ObjectBackend
    from pipeline.storage.objects import FsObjectClient

    def make() -> ArtifactStore:
        client = FsObjectClient(pafs.LocalFileSystem(), str(tmp_path / "bucket"), uri_prefix="local-object://bucket")
        return ArtifactStore("unused", backend=ObjectBackend(client, staging_dir=tmp_path / "staging"))

    a, b = make(), make()
    key = "ab" * 32
    staged = []
    for store, n in ((a, 3), (b, 4)):
        staging = store.new_staging(key)
        writer = EntryWriter(staging, SCHEMA, {"stage": "t", "key": key})
        writer.write(pa.RecordBatch.from_pydict({"i": list(range(n))}, schema=SCHEMA.arrow), "t")
        staged.append((store, staging, writer))
    first = staged[0][0].commit(staged[0][1], staged[0][2], {"key": key, "stage": "t", "config": {}, "inputs": {}})
    second = staged[1][0].commit(staged[1][1], staged[1][2], {"key": key, "stage": "t", "config": {}, "inputs": {}})
    assert first.manifest["writer"] == second.manifest["writer"] and second.num_rows == 3, "the second writer must reuse the first"
    edir = tmp_path / "bucket" / "t" / "ab" / key
    assert sorted(p.relative_to(edir).as_posix() for p in edir.rglob("*") if p.is_file()) == sorted(["manifest.json", first.manifest["files"][0]["name"]])
    assert a.get("t", key).read().num_rows == 3 and a.verify(first) == []
    part = edir / first.manifest["files"][0]["name"]
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0xFF
    part.write_bytes(bytes(data))
    assert "sha256" in a.verify(first)[0]
    (edir / "part-00000.0rphan000000.parquet").write_bytes(b"x")  # a writer killed before publishing
    leftovers = a.stale_staging(0)
    assert [p.name for p in leftovers] == ["part-00000.0rphan000000.parquet"]
    a.remove_leftover(leftovers[0])
    with a.lease([key], holder="reader"):
        assert a.remove_unless_leased("t", key) is False
    assert a.remove_unless_leased("t", key) is True
    # objects are gone; a local filesystem may keep the emptied folders, which an object store does not have
    assert a.get("t", key) is None and [p for p in edir.rglob("*") if p.is_file()] == []


def test_an_object_store_that_does_not_answer_is_said_while_it_waits_and_is_a_store_error(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Without network or credentials a client retries for minutes: a warning after a few seconds, then one
    StoreError naming the store, never the client's OSError as "a bug"."""
    import threading
    import warnings

    import pytest

    import pipeline.storage.object_backend as object_backend
    from pipeline.errors import StoreError
    from pipeline.storage.object_backend import ObjectBackend

    warned = threading.Event()

    class Unreachable:
        def uri(self, key: str = "") -> str:
            return "gs://bucket/x"

        def get(self, key: str):  # type: ignore[no-untyped-def]
            assert warned.wait(10), "the slow-contact warning should come while the request still waits"
            raise OSError("google::cloud::Status(UNAVAILABLE: Retry policy exhausted ...\n more detail)")

    monkeypatch.setattr(object_backend, "SLOW_CONTACT_S", 0.05)
    seen: list[str] = []

    def show(message, *args, **kwargs):  # type: ignore[no-untyped-def]
        seen.append(str(message))
        warned.set()

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        with pytest.raises(StoreError, match=r"gs://bucket/x: the object store did not answer \(google::cloud::Status\(UNAVAILABLE: Retry policy exhausted \.\.\. more detail\)\); check the network"):
            ObjectBackend(Unreachable(), staging_dir=tmp_path / "staging")  # type: ignore[arg-type]
    assert seen == ["gs://bucket/x has not answered in 0 s; still trying (Ctrl-C stops; check the network, the credentials and the address)"]


def test_a_gcs_store_retries_for_a_bounded_time_unless_its_uri_says_otherwise() -> None:
    from pipeline.storage import GCS_RETRY_LIMIT_S, _bounded_retries

    assert _bounded_retries("gs://bucket/p") == f"gs://bucket/p?retry_limit_seconds={GCS_RETRY_LIMIT_S}"
    assert _bounded_retries("gs://bucket/p?scheme=http") == f"gs://bucket/p?scheme=http&retry_limit_seconds={GCS_RETRY_LIMIT_S}"
    assert _bounded_retries("gs://bucket/p?retry_limit_seconds=600") == "gs://bucket/p?retry_limit_seconds=600"
    assert _bounded_retries("hdfs://host/p") == "hdfs://host/p"


# ---- extraction leases its inputs -----------------------------------------


def test_extraction_leases_its_inputs_and_rebuilds_one_removed_after_planning(toy_runner) -> None:  # type: ignore[no-untyped-def]
    from pipeline.runner import QuietEvents

    toy_runner().run(toy_runner().plan("numbers", ["A"]))
    runner = toy_runner()
    plan = runner.plan("toy", ["A"])
    numbers = next(n for n in plan.nodes if n.stage == "numbers")
    assert numbers.status == "HIT"
    kept: list[bool] = []

    class GcWhileBuilding(QuietEvents):
        def stage_started(self, node):  # type: ignore[no-untyped-def]
            if node.stage == "squares":  # gc from another config, --grace 0: the input is unreachable to it
                kept.append(not runner.store.remove_unless_leased("numbers", numbers.key))
                assert numbers.key in runner.store.leased_keys()
            return super().stage_started(node)

    summary = runner.run(plan, GcWhileBuilding())
    assert kept == [True] and runner.store.get("numbers", numbers.key) is not None
    assert {n.stage for n in summary.computed} == {"squares", "total"}
    assert runner.store.leased_keys() == set()  # released when the run ended

    # removed between planning and running (before the lease named it): rebuilt, not a crash
    again = toy_runner(("squares.offset=5",))
    plan = again.plan("toy", ["A"])
    assert [n.status for n in plan.nodes if n.stage == "numbers"] == ["HIT"]
    again.store.remove("numbers", numbers.key)
    summary = again.run(plan)
    assert {n.stage for n in summary.computed} == {"numbers", "squares", "total"}
    assert again.store.get("numbers", numbers.key) is not None


def _entry_keys(store: Path) -> set[str]:
    return {m.parent.name for m in store.rglob("manifest.json")}


def test_gc_from_one_project_keeps_what_another_project_on_the_store_last_ran(toy_project: Path, tmp_path: Path) -> None:
    store = tmp_path / "shared"
    other = tmp_path / "other"
    other.mkdir()
    (other / "hyperdcm.toml").write_text((toy_project / "hyperdcm.toml").read_text().replace("offset = 1", "offset = 3").replace('"data/', '"../data/'))
    run_cli(["--artifacts", str(store), "run", "squares", "--scene", "A"], toy_project, check=True)
    mine = _entry_keys(store)
    run_cli(["--artifacts", str(store), "run", "squares", "--scene", "A"], other, check=True)
    theirs = _entry_keys(store) - mine
    assert theirs, "the other project's offset gives other entries"

    gc = run_cli(["--artifacts", str(store), "cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
    assert _entry_keys(store) == mine | theirs, gc.stdout
    assert f"{len(theirs)} kept because other projects sharing this store ran them" in gc.stdout

    # a project's own earlier runs are no reason to keep anything its current config no longer reaches
    run_cli(["--artifacts", str(store), "run", "squares", "--scene", "A", "--set", "squares.offset=9"], toy_project, check=True)
    extra = _entry_keys(store) - mine - theirs
    assert extra
    run_cli(["--artifacts", str(store), "cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
    assert _entry_keys(store) == mine | theirs

    gc = run_cli(["--artifacts", str(store), "cache", "gc", "--grace", "0", "--yes", "--ignore-other-projects"], toy_project, check=True)
    assert _entry_keys(store) == mine, gc.stdout
    # the other project finds its entries gone and rebuilds them: nothing it reads was half removed
    rerun = run_cli(["--artifacts", str(store), "run", "squares", "--scene", "A"], other, check=True)
    assert _entry_keys(store) == mine | theirs, rerun.stdout


@pytest.mark.skipif(shutil.which("bash") is None or not Path("/dev/fd").is_dir(), reason="process substitution needs bash and /dev/fd")
def test_gc_keeps_another_projects_entries_when_both_give_their_config_as_a_process_substitution(toy_project: Path, tmp_path: Path) -> None:
    """`-c <(envsubst < tmpl.toml)` is /dev/fd/63 in every project: the pins of a run were named after that path,
    so gc from one such project took another's pins for its own and removed what only the other one reaches."""
    import shlex

    store = tmp_path / "shared"
    other = tmp_path / "other"
    other.mkdir()
    (other / "hyperdcm.toml").write_text((toy_project / "hyperdcm.toml").read_text().replace("offset = 1", "offset = 3").replace('"data/', '"../data/'))

    def piped(cwd: Path, *args: str) -> None:
        line = f"{shlex.join(CLI)} --artifacts {shlex.quote(str(store))} -c <(cat hyperdcm.toml) {shlex.join(args)}"
        proc = subprocess.run(["bash", "-c", line], cwd=cwd, env=cli_env(), capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stdout + proc.stderr

    piped(toy_project, "run", "squares", "--scene", "A")
    mine = _entry_keys(store)
    piped(other, "run", "squares", "--scene", "A")
    theirs = _entry_keys(store) - mine
    assert theirs, "the other project's offset gives other entries"
    piped(toy_project, "cache", "gc", "--grace", "0", "--yes")
    assert _entry_keys(store) == mine | theirs


def test_a_store_path_under_the_home_directory_is_the_home_directorys(toy_project: Path, tmp_path: Path) -> None:
    home = tmp_path / "home"
    home.mkdir()
    config = toy_project / "hyperdcm.toml"
    config.write_text(config.read_text() + '\n[store]\npath = "~/lab-store"\n')
    run_cli(["run", "numbers", "--scene", "A"], toy_project, check=True, HOME=str(home))
    assert _entry_keys(home / "lab-store") and not (toy_project / "~").exists()
    # the environment's override, quoted so that no shell expanded it
    run_cli(["run", "numbers", "--scene", "A"], toy_project, check=True, HOME=str(home), HYPERDCM_ARTIFACTS="~/other-store")
    assert _entry_keys(home / "other-store") and not (toy_project / "~").exists()

