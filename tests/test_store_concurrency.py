"""The store with several writers, readers and gc at once, on clocks and filesystems that disagree."""

from __future__ import annotations

import time
import types
from pathlib import Path

import pyarrow as pa
import pytest

import pipeline.storage.leases as leases_mod
from pipeline.store import ArtifactStore
from schemas.table import TableSchema

SCHEMA = TableSchema("t", 1, pa.schema([("i", pa.int64())]))


def _commit(store: ArtifactStore, key: str, stage: str = "s") -> None:
    store._ensure()
    staging = store.new_staging(key)
    w = store.open_writer(staging, SCHEMA, {"key": key})
    w.write(pa.table({"i": [1, 2, 3]}), stage)
    store.commit(staging, w, {"key": key, "stage": stage, "unit": {"scene": "A", "recording": "r"}})


def _lease_from_a_slow_clock(store: ArtifactStore, keys: list[str], behind_s: float, monkeypatch: pytest.MonkeyPatch) -> leases_mod.Lease:
    """A lease whose holder's clock runs ``behind_s`` behind everyone else's (its record written, no heartbeat)."""
    lease = store.lease(keys, holder="train slow-clock", ttl_s=120.0)
    real = time.time
    with monkeypatch.context() as m:
        m.setattr(leases_mod, "time", types.SimpleNamespace(time=lambda: real() - behind_s))
        lease.renew()
    return lease


def _check_slow_clock_lease_is_kept(store: ArtifactStore, monkeypatch: pytest.MonkeyPatch) -> None:
    key = "ab" + "0" * 62
    _commit(store, key)
    lease = _lease_from_a_slow_clock(store, [key], behind_s=600.0, monkeypatch=monkeypatch)
    try:
        assert key in store.leased_keys(), "a live holder with a slow clock must still protect its entries"
        assert store.prune_leases() == 0
        assert store.remove_unless_leased("s", key) is False
        assert store.get("s", key) is not None
    finally:
        lease.release()
    assert key not in store.leased_keys()


def test_gc_keeps_the_entries_of_a_lease_whose_holder_clock_runs_behind(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _check_slow_clock_lease_is_kept(ArtifactStore(tmp_path / "store"), monkeypatch)


def test_a_lease_whose_holder_stopped_still_lapses_by_the_storage_clock(tmp_path: Path) -> None:
    """The storage's timestamp keeps a slow-clocked holder's lease, but not forever: it lapses ttl after its last write."""
    store = ArtifactStore(tmp_path / "store")
    lease = store.lease(["k" * 64], holder="gone", ttl_s=0.3)
    lease.renew()  # written once, then its holder is gone (no heartbeat, record left behind)
    assert "k" * 64 in store.leased_keys()
    time.sleep(0.5)
    assert store.leased_keys() == set()
    assert store.prune_leases() == 1


def test_gc_on_s3_keeps_the_entries_of_a_lease_whose_holder_clock_runs_behind(s3, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    _check_slow_clock_lease_is_kept(s3.store(), monkeypatch)


# the emulator's fixtures, for the S3 case above (skipped where moto is not installed)
try:
    from tests.test_store_s3 import s3, s3_endpoint  # noqa: E402,F401
except pytest.skip.Exception:  # pragma: no cover - moto or boto3 missing
    @pytest.fixture
    def s3():  # type: ignore[no-untyped-def]
        pytest.skip("the S3 tests need boto3 and moto[server]")


def _object_lock(tmp_path: Path, stale_after_s: float, timeout_s: float):  # type: ignore[no-untyped-def]
    import pyarrow.fs as pafs

    from pipeline.storage.object_backend import ObjectLock
    from pipeline.storage.objects import FsObjectClient

    client = FsObjectClient(pafs.LocalFileSystem(), str(tmp_path / "bucket"))
    return client, ObjectLock(client, ".locks/k.json", timeout_s=timeout_s, stale_after_s=stale_after_s)


def _foreign_holder_body(behind_s: float, n: int) -> bytes:
    import json

    return json.dumps({"token": f"elsewhere:{n}", "host": "elsewhere", "pid": 1, "node": "elsewhere/boot/1",
                       "since": time.time() - behind_s, "beat": time.time() - behind_s}).encode()


def test_an_object_lock_holder_whose_clock_runs_behind_keeps_its_lock_while_it_beats(tmp_path: Path) -> None:
    """Another machine, 10 minutes behind, heartbeating: its lock is not broken; once its beats stop, it is."""
    import threading

    from pipeline.errors import LockTimeoutError

    client, waiter = _object_lock(tmp_path, stale_after_s=0.6, timeout_s=1.5)
    client.put(".locks/k.json", _foreign_holder_body(600.0, 0), if_none_match=True)
    stop = threading.Event()

    def beat() -> None:
        n = 0
        while not stop.wait(0.1):  # the holder's heartbeat, stale_after_s / 6
            n += 1
            client.put(".locks/k.json", _foreign_holder_body(600.0, n))

    t = threading.Thread(target=beat, daemon=True)
    t.start()
    try:
        with pytest.raises(LockTimeoutError):
            with waiter:
                pass
    finally:
        stop.set()
        t.join()
    # the holder died: the object stops changing, and the waiter takes over in a few heartbeats
    # taken before its 5 s timeout is the check (a wall-clock upper bound would race a loaded machine)
    _, waiter = _object_lock(tmp_path, stale_after_s=0.6, timeout_s=5.0)
    with waiter:
        pass


def test_an_object_lock_of_a_dead_holder_whose_clock_ran_ahead_is_still_broken(tmp_path: Path) -> None:
    """A holder elsewhere that died with its clock an hour ahead: its beat never looks old, its silence does."""
    client, waiter = _object_lock(tmp_path, stale_after_s=0.5, timeout_s=5.0)
    client.put(".locks/k.json", _foreign_holder_body(-3600.0, 0), if_none_match=True)
    t0 = time.monotonic()
    with waiter:  # taken before its 5 s timeout, although the holder's clock says its beat is an hour young
        waited = time.monotonic() - t0
    assert waited >= 0.5  # only after a stale period of silence (a lower bound: load cannot break it)


def test_a_store_on_a_filesystem_without_flock_says_to_use_soft_locks(toy_project: Path, tmp_path: Path) -> None:
    """flock(2) failing with ENOLCK (an NFS mount without lockd, some FUSE and CIFS mounts): one line, the fix, no traceback."""
    import os

    from tests.conftest import REPO, run_cli

    hook = tmp_path / "noflock"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(
        "import errno, fcntl\n"
        "def _no_locks(fd, op):\n"
        "    raise OSError(errno.ENOLCK, 'No locks available')\n"
        "fcntl.flock = _no_locks\n"
    )
    env = {"PYTHONPATH": os.pathsep.join([str(hook), str(REPO), os.environ.get("PYTHONPATH", "")]), "HYPERDCM_DEBUG": "0"}
    first = run_cli(["run", "numbers", "--scene", "A"], toy_project, **env)
    assert first.returncode == 4, first.stderr
    assert "Traceback" not in first.stderr
    assert "does not support flock" in first.stderr and "store.lock=soft" in first.stderr and ".locks" in first.stderr
    again = run_cli(["run", "numbers", "--scene", "A", "--set", "store.lock=soft"], toy_project, **env)
    assert again.returncode == 0, again.stderr
    assert "1 built" in again.stdout


def test_two_waiters_breaking_one_stale_soft_lock_do_not_both_take_it(tmp_path: Path) -> None:
    """Both judge a dead holder's lock stale; the first breaks and takes it before the second's rename: one holder."""
    import json
    import os

    from pipeline.errors import LockTimeoutError
    from pipeline.locks import SoftLock

    path = tmp_path / ".locks" / "k.lock"
    lockdir = path.with_suffix(".softlock")
    lockdir.mkdir(parents=True)
    owner = lockdir / "owner.json"
    owner.write_text(json.dumps({"token": "dead", "host": "elsewhere", "pid": 1, "node": "elsewhere/b/1"}))
    os.utime(owner, (time.time() - 3600, time.time() - 3600))  # its heartbeat stopped an hour ago

    first = SoftLock(path, timeout_s=5.0, stale_after_s=30.0)
    second = SoftLock(path, timeout_s=0.5, stale_after_s=30.0)
    breaks = second._break_stale

    def late_break(judged: str | None) -> None:  # second judged it stale; first gets in before its rename
        first.__enter__()
        breaks(judged)

    second._break_stale = late_break  # type: ignore[method-assign]
    try:
        with pytest.raises(LockTimeoutError):
            second.__enter__()
        assert json.loads(owner.read_text())["token"] == first._token
        assert SoftLock(path, 1.0, 30.0).held_by_other()
    finally:
        first.__exit__(None, None, None)
    assert not lockdir.exists()


def test_an_entry_folder_without_its_manifest_is_rebuilt_not_a_crash(toy_project: Path) -> None:
    """A store copied from another machine caught halfway (parts there, manifest not yet): `run` rebuilds the key."""
    from tests.conftest import run_cli

    run_cli(["run", "numbers", "--scene", "A"], toy_project, check=True)
    (entry,) = (toy_project / "artifacts" / "numbers").glob("*/*")
    (entry / "manifest.json").unlink()
    rerun = run_cli(["run", "numbers", "--scene", "A"], toy_project, HYPERDCM_DEBUG="0")
    assert rerun.returncode == 0, rerun.stderr
    assert "1 built" in rerun.stdout
    assert (entry / "manifest.json").is_file()
    verify = run_cli(["cache", "verify"], toy_project, check=True)
    assert "1 ok, 0 damaged" in verify.stdout
