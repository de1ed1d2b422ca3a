"""One store shared the way labs share it: copied to another place or machine, reached through links, under
odd folder names, read by a user who may not write it.

Every case ends with the original keys and rows, or with one StoreError line that names the path and the
fix; never an empty-looking store (a silent rebuild of everything) or a traceback. A reader the store's
permissions bind is this user, or when that is root (whom permissions do not bind) a forked child that drops
to another uid; the cases of two members of one group need that switch, so they run as root only.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import sys
import tarfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest

from pipeline.errors import StoreError
from pipeline.store import ArtifactStore, Entry, EntryWriter
from schemas.table import TableSchema
from tests.conftest import run_cli

SCHEMA = TableSchema("t", 1, pa.schema([("i", pa.int64())]))
KEYS = ["ab" + "1" * 62, "cd" + "2" * 62]
#: two uids that share one gid (nobody's), standing for two members of a lab group
OTHER_UID, SECOND_UID, SHARED_GID = 65534, 65533, 65534


def _commit(store: ArtifactStore, key: str, rows: int = 30, part_bytes: int = 512 << 20) -> Path:
    staging = store.new_staging(key)
    writer = EntryWriter(staging, SCHEMA, {"stage": "t", "key": key}, row_group_rows=10, part_bytes=part_bytes)
    for start in range(0, rows, 10):
        writer.write(pa.RecordBatch.from_pydict({"i": list(range(start, min(start + 10, rows)))}, schema=SCHEMA.arrow), "t")
    manifest = {"key": key, "stage": "t", "config": {}, "inputs": {}, "unit": {"scene": "A", "recording": "r"}}
    return Path(store.commit(staging, writer, manifest).path)


def _rows(store: ArtifactStore) -> dict[str, list[int]]:
    """Every committed entry's rows, read and hashed as a stage reads its inputs."""
    out = {}
    for entry in store.iter_entries():
        assert isinstance(entry, Entry), entry
        out[entry.key] = entry.read().column("i").to_pylist()
    return out


def _built(project: Path) -> list[tuple[str, int]]:
    """(key, rows) of every committed entry of the project's store, from the manifests."""
    found = []
    for m in (project / "artifacts").glob("*/*/*/manifest.json"):
        doc = json.loads(m.read_text())
        found.append((doc["key"], doc["rows"]))
    return sorted(found)


def _one_line(proc: Any) -> str:
    lines = proc.stderr.strip().splitlines()
    assert proc.stdout == "" and len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    return lines[0]


# ---- a store reached through a link whose target is gone ------------------------------------------


@pytest.mark.parametrize("where", ["the root", "a folder above the root"])
def test_a_store_behind_a_dangling_link_is_refused_not_read_as_empty(tmp_path: Path, where: str) -> None:
    """A project moved with a relative `artifacts` link, or a store on a disk that is not mounted: reading
    it as an empty store would report every entry "not built yet" and `run` would rebuild them all."""
    target = tmp_path / "disk" / "store"
    if where == "the root":
        link = root = tmp_path / "artifacts"
        os.symlink("disk/store", link)
    else:
        link = tmp_path / "mnt"
        os.symlink("disk", link)
        root = link / "store"
    target.parent.mkdir()
    _commit(ArtifactStore(target), KEYS[0])
    unmounted = tmp_path / "disk.away"
    (tmp_path / "disk").rename(unmounted)
    for attempt in (lambda: ArtifactStore(root), lambda: ArtifactStore(root, lock_mode="soft").backend.ensure()):
        with pytest.raises(StoreError) as said:
            attempt()
        message = str(said.value)
        assert message.startswith(f"{link}: is a symbolic link to disk") and "which does not exist" in message
        assert "mount" in message and "\n" not in message
    assert not (tmp_path / "disk").exists()  # nothing was created where the link points
    unmounted.rename(tmp_path / "disk")  # mounted again: the same entries, untouched
    assert list(_rows(ArtifactStore(root))) == [KEYS[0]]


def test_status_and_run_on_a_store_behind_a_dangling_link_say_so_in_one_line(toy_project: Path) -> None:
    (toy_project / "artifacts").symlink_to("../moved-away-store")
    for args in (["status"], ["run", "toy"]):
        proc = run_cli(args, toy_project)
        line = _one_line(proc)
        assert proc.returncode == 4 and f"{toy_project / 'artifacts'}: is a symbolic link to ../moved-away-store" in line
    assert not (toy_project / "moved-away-store").exists()


# ---- a store below a folder whose name is not UTF-8 ----------------------------------------------


def _non_utf8_dir(tmp_path: Path) -> Path:
    path = tmp_path / os.fsdecode(b"caf\xe9 store")  # Latin-1, as an old share names it
    try:
        os.mkdir(path)
    except (OSError, UnicodeEncodeError) as exc:
        pytest.skip(f"this filesystem does not take a non-UTF-8 folder name ({exc})")
    return path


def test_a_store_below_a_folder_named_in_latin1_writes_reads_and_verifies(tmp_path: Path) -> None:
    """pyarrow takes paths as UTF-8 and raised UnicodeEncodeError (a traceback, exit 70) on every part."""
    if sys.getfilesystemencoding() != "utf-8":
        pytest.skip("the filesystem encoding is not UTF-8, so the name does not stand for other bytes")
    store = ArtifactStore(_non_utf8_dir(tmp_path) / "artifacts")
    rows = 35
    path = _commit(store, KEYS[0], rows=rows, part_bytes=1)  # a part per row group: several parts to read
    entry = store.get("t", KEYS[0])
    assert entry is not None and len(entry.manifest["files"]) > 1
    assert entry.read().column("i").to_pylist() == list(range(rows))
    assert [v for b in entry.iter_batches(batch_size=7) for v in b.column("i").to_pylist()] == list(range(rows))
    assert store.verify(entry) == []
    assert os.fsencode(path).startswith(os.fsencode(tmp_path) + b"/caf\xe9 store/")


def test_shards_and_the_rerun_memo_work_below_a_folder_named_in_latin1(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pyarrow as pa

    from pipeline.rerun_memo import code_fingerprint
    from pipeline.shards import ShardJournal

    if sys.getfilesystemencoding() != "utf-8":
        pytest.skip("the filesystem encoding is not UTF-8, so the name does not stand for other bytes")
    folder = _non_utf8_dir(tmp_path)
    journal = ShardJournal(folder / "shards")
    table = pa.table({"i": list(range(5))})
    journal.write(0, table)
    assert journal.completed() == {0}
    assert journal.read(0).equals(table)
    monkeypatch.syspath_prepend(str(folder))  # an interpreter or venv below such a folder: its sys.path entries
    assert len(code_fingerprint()) == 64


# ---- copies of a store ---------------------------------------------------------------------------


def _cp_r(src: Path, dst: Path) -> None:
    shutil.copytree(src, dst, symlinks=True, copy_function=shutil.copyfile)  # cp -r: new mtimes and ctimes


def _cp_a(src: Path, dst: Path) -> None:
    shutil.copytree(src, dst, symlinks=True)  # cp -a, rsync -a: mtimes kept, ctimes new


def _tar(src: Path, dst: Path) -> None:
    archive = dst.with_suffix(".tar")
    with tarfile.open(archive, "w") as tar:
        tar.add(src, arcname=".")
    dst.mkdir()
    with tarfile.open(archive) as tar:
        tar.extractall(dst, filter="tar")


COPIES: dict[str, Callable[[Path, Path], None]] = {"cp -r": _cp_r, "cp -a": _cp_a, "tar": _tar}


@pytest.mark.parametrize("how", list(COPIES))
def test_a_copied_store_reads_the_same_entries_and_rows(tmp_path: Path, how: str) -> None:
    original = ArtifactStore(tmp_path / "a" / "artifacts")
    for i, key in enumerate(KEYS):
        _commit(original, key, rows=10 + i)
    COPIES[how](tmp_path / "a", tmp_path / "b")
    copy = ArtifactStore(tmp_path / "b" / "artifacts")
    assert _rows(copy) == _rows(original) and len(_rows(copy)) == len(KEYS)
    assert all(isinstance(e, Entry) and copy.verify(e) == [] for e in copy.iter_entries())


def test_a_project_copied_elsewhere_plans_every_entry_as_built(toy_project: Path, tmp_path: Path) -> None:
    """Keys name content, not paths: a project copied (`cp -r`) to a folder with spaces and non-ASCII
    letters, its relative store with it, has every entry of the original and builds nothing."""
    run_cli(["run", "toy"], toy_project, check=True)
    before = {key for key, _ in _built(toy_project)}
    moved = tmp_path / "elsewhere" / "Projekt Ü 2"
    _cp_r(toy_project, moved)
    plan = json.loads(run_cli(["run", "toy", "--dry-run", "--format", "json"], moved, check=True).stdout)
    assert plan["misses"] == 0 and plan["store"] == str(moved / "artifacts")
    assert {e["key"] for e in plan["entries"]} == before and plan["hits"] == len(before)


def test_a_copy_taken_while_a_run_was_writing_rebuilds_only_what_it_lacks(toy_project: Path, tmp_path: Path) -> None:
    """A copy caught halfway: an entry folder before its manifest, a part cut short, an entry not copied
    yet and a writer's staging folder. `run` rebuilds those entries alone and ends with the original rows."""
    run_cli(["run", "toy"], toy_project, check=True)
    before = _built(toy_project)
    copy = tmp_path / "copy"
    _cp_r(toy_project, copy)
    store = copy / "artifacts"
    numbers = sorted(p.parent for p in store.glob("numbers/*/*/manifest.json"))
    assert len(numbers) >= 3, "the toy project has fewer recordings than this test breaks"
    (numbers[0] / "manifest.json").unlink()
    part = next((numbers[1] / "data").iterdir())
    part.write_bytes(part.read_bytes()[:100])
    shutil.rmtree(numbers[2])
    leftover = store / ".staging" / f"{numbers[0].name}.otherhost-4242-0badcafe"
    (leftover / "data").mkdir(parents=True)
    (leftover / "data" / "part-00000.parquet").write_bytes(b"PAR1 half")
    log = tmp_path / "calls.log"
    run_cli(["run", "toy"], copy, check=True, TOY_CALLS_LOG=str(log))
    rebuilt = [line.split()[0] for line in log.read_text().splitlines()]
    assert rebuilt == ["numbers"] * 3  # their users' keys did not change, so they stand
    assert _built(copy) == before and not leftover.exists()
    copied = ArtifactStore(store)
    for entry in copied.iter_entries():  # every part whole again, the cut one included
        assert isinstance(entry, Entry) and copied.verify(entry) == []


# ---- another user ----------------------------------------------------------------------------------


needs_root = pytest.mark.skipif(
    not hasattr(os, "fork") or os.geteuid() != 0, reason="switching to a second user needs root (and fork)"
)


def _as_user(uid: int, gid: int, umask: int, fn: Callable[[], Any]) -> Any:
    """``fn()`` in a forked child running as ``uid``:``gid`` with ``umask``; its exception comes back as one."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            os.close(r)
            os.setgroups([gid])
            os.setgid(gid)
            os.setuid(uid)
            os.umask(umask)
            try:
                out: tuple[str, Any] = ("ok", fn())
            except BaseException as exc:  # noqa: BLE001 - handed to the parent to raise
                out = ("raised", exc)
            try:
                data = pickle.dumps(out)
            except Exception as exc:  # noqa: BLE001
                data = pickle.dumps(("raised", RuntimeError(f"unpicklable result: {exc!r}")))
            os.write(w, data)
        finally:
            os._exit(0)
    os.close(w)
    chunks = []
    with os.fdopen(r, "rb") as f:
        chunks.append(f.read())
    os.waitpid(pid, 0)
    kind, value = pickle.loads(b"".join(chunks))
    if kind == "raised":
        raise value
    return value


@pytest.fixture
def shared_dir() -> Iterator[Path]:
    """A folder every uid can reach (pytest's own tmp folders are root's alone), setgid to the shared group."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="hyperdcm-share-") as d:
        path = Path(d)
        if os.geteuid() == 0:
            os.chown(path, 0, SHARED_GID)
        os.chmod(path, 0o2775)
        yield path


def _as_reader(fn: Callable[[], Any]) -> Any:
    """``fn()`` as a user the store's permissions bind: another uid when we are root (root writes anyway)."""
    if os.geteuid() != 0:
        return fn()
    if not hasattr(os, "fork"):
        pytest.skip("switching to a second user needs fork")
    return _as_user(OTHER_UID, SHARED_GID, 0o022, fn)


def _read_only(root: Path) -> None:
    """`chmod -R a-w`, standing for a read-only mount."""
    for p in [root, *root.rglob("*")]:
        p.chmod(p.stat().st_mode & ~0o222)


def _writable(root: Path) -> None:
    for p in [root, *root.rglob("*")]:
        p.chmod(p.stat().st_mode | 0o200)


def test_a_reader_without_write_permission_reads_and_verifies_a_read_only_store(shared_dir: Path) -> None:
    store = ArtifactStore(shared_dir / "store")
    for i, key in enumerate(KEYS):
        _commit(store, key, rows=5 + i)
    expected = _rows(store)
    _read_only(store.backend.root)

    def read_back() -> tuple[dict[str, list[int]], list[list[str]]]:
        ro = ArtifactStore(shared_dir / "store")
        return _rows(ro), [ro.verify(e) for e in ro.iter_entries() if isinstance(e, Entry)]

    def write() -> None:
        _commit(ArtifactStore(shared_dir / "store"), "ef" + "3" * 62)

    try:
        rows, problems = _as_reader(read_back)
        assert rows == expected and problems == [[] for _ in KEYS]
        with pytest.raises(PermissionError):  # the CLI turns it into one line naming the path (exit 4)
            _as_reader(write)
    finally:
        _writable(store.backend.root)


def test_a_reader_without_write_permission_can_ask_for_a_finished_training_runs_pin(shared_dir: Path) -> None:
    """`train` with a finished run's arguments pins its inputs again before it reports the results: a reader
    of a read-only store got `.pins/...: access denied` instead of the results it only had to read."""
    store = ArtifactStore(shared_dir / "store")
    for key in KEYS:
        _commit(store, key)
    store.pin("run-hyp-1", reversed(KEYS))
    _read_only(store.backend.root)

    def pin(keys: list[str]) -> set[str]:
        ro = ArtifactStore(shared_dir / "store")
        ro.pin("run-hyp-1", keys)
        return ro.pinned_keys()

    try:
        assert _as_reader(lambda: pin(KEYS + KEYS[:1])) == set(KEYS)
        with pytest.raises(PermissionError):  # other keys must be written, and cannot be here
            _as_reader(lambda: pin(KEYS[:1]))
    finally:
        _writable(store.backend.root)
    store.pin("run-hyp-1", KEYS[:1])  # the owner still repins with other keys
    assert store.pinned_keys() == set(KEYS[:1])


@needs_root
def test_an_entry_another_user_wrote_with_umask_077_is_an_error_not_absent(shared_dir: Path) -> None:
    """Entries one user cannot read must stop the reader, not look unbuilt (a rebuild that then fails or
    replaces the owner's entry)."""
    shared = os.umask(0o002)
    try:
        ArtifactStore(shared_dir / "store").backend.ensure()  # the lab's store: group-readable and writable
    finally:
        os.umask(shared)

    def write() -> None:
        _commit(ArtifactStore(shared_dir / "store"), KEYS[0])

    _as_user(SECOND_UID, SHARED_GID, 0o077, write)
    assert (shared_dir / "store" / "STORE.json").stat().st_mode & 0o040  # the store itself stays readable

    def look() -> Any:
        return ArtifactStore(shared_dir / "store").get("t", KEYS[0])

    with pytest.raises(PermissionError):
        _as_user(OTHER_UID, SHARED_GID, 0o002, look)


@needs_root
def test_two_members_of_a_group_with_umask_002_take_the_same_keys_lock(shared_dir: Path) -> None:
    def lock_once() -> bool:
        with ArtifactStore(shared_dir / "store").lock(KEYS[0]):
            return True

    assert _as_user(SECOND_UID, SHARED_GID, 0o002, lock_once)
    assert _as_user(OTHER_UID, SHARED_GID, 0o002, lock_once)


@needs_root
def test_a_reader_without_write_permission_can_ask_whether_a_key_is_locked(shared_dir: Path) -> None:
    store = ArtifactStore(shared_dir / "store")
    with store.lock(KEYS[0]):
        pass
    assert not _as_user(OTHER_UID, SHARED_GID, 0o022, lambda: ArtifactStore(shared_dir / "store").lock(KEYS[0]).held_by_other())
