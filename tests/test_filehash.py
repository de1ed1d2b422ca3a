"""The file digest memo: right digests, reuse, and never a failed run because of the memo itself."""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import sqlite3
import warnings
from pathlib import Path

import pytest

from pipeline import filehash
from pipeline.errors import SourceError
from pipeline.filehash import FileDigests


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    p = tmp_path / "rec.bin"
    p.write_bytes(bytes(range(256)) * 1000)
    return p


def _truth(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_digest_is_sha256_and_is_remembered(tmp_path: Path, recording: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert FileDigests(tmp_path / "state").digest(recording) == (_truth(recording), 256_000)
    calls: list[Path] = []
    monkeypatch.setattr(filehash, "sha256_file", lambda p: calls.append(p) or "x")
    assert FileDigests(tmp_path / "state").digest(recording)[0] == _truth(recording), "a new process re-hashed"
    assert calls == []
    recording.write_bytes(b"changed")
    assert FileDigests(tmp_path / "state").digest(recording)[0] == "x", "a changed file must be hashed again"


def test_a_file_rewritten_in_place_with_its_mtime_put_back_is_hashed_again(tmp_path: Path, recording: Path) -> None:
    """Same size, same inode, mtime restored (``touch -r``, rsync --times): only the ctime tells, and it must."""
    st = recording.stat()
    assert FileDigests(tmp_path / "state").digest(recording)[0] == _truth(recording)
    with open(recording, "r+b") as f:  # in place: the inode stays
        f.write(b"\xff" * 16)
    os.utime(recording, ns=(st.st_atime_ns, st.st_mtime_ns))
    after = recording.stat()
    assert (after.st_ino, after.st_size, after.st_mtime_ns) == (st.st_ino, st.st_size, st.st_mtime_ns)
    assert FileDigests(tmp_path / "state").digest(recording)[0] == _truth(recording), "the stale digest was served"


def test_a_locked_new_table_is_waited_for(tmp_path: Path, recording: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Processes starting together race to switch a new table to WAL; the losers get 'database is locked' at once."""
    real_connect = sqlite3.connect
    refusals = {"left": 3}

    class Racing:
        def __init__(self, conn: sqlite3.Connection) -> None:
            self.conn = conn

        def execute(self, sql: str, *args: object) -> object:
            if sql.startswith("PRAGMA journal_mode") and refusals["left"]:
                refusals["left"] -= 1
                raise sqlite3.OperationalError("database is locked")
            return self.conn.execute(sql, *args)

        def close(self) -> None:
            self.conn.close()

    monkeypatch.setattr(filehash.sqlite3, "connect", lambda *a, **k: Racing(real_connect(*a, **k)))
    d = FileDigests(tmp_path / "state")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # waiting out the race is normal, not worth a warning
        assert d.digest(recording)[0] == _truth(recording)
    assert refusals["left"] == 0
    d.close()
    monkeypatch.setattr(filehash.sqlite3, "connect", real_connect)
    rows = real_connect(tmp_path / "state" / "filehash.sqlite").execute("SELECT sha256 FROM digests2").fetchall()
    assert rows == [(_truth(recording),)], "the digest was not remembered after the wait"


def test_an_unusable_table_still_gives_right_digests(tmp_path: Path, recording: Path) -> None:
    state = tmp_path / "state"
    state.mkdir()
    (state / "filehash.sqlite").write_bytes(b"this is not a database" * 100)
    with pytest.warns(RuntimeWarning, match=r"filehash\.sqlite.*hashing recordings every run.*Delete that file"):
        d = FileDigests(state)
        assert d.digest(recording) == (_truth(recording), 256_000)
    assert d.digest(recording)[0] == _truth(recording)


def test_missing_recording_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match=r"nope\.mcap: recording not found"):
        FileDigests(tmp_path / "state").digest(tmp_path / "nope.mcap")


def _digest_in_child(state: str, path: str, out: mp.Queue) -> None:  # type: ignore[type-arg]
    try:
        out.put(FileDigests(Path(state)).digest(Path(path))[0])
    except Exception as exc:  # reported to the parent, which fails the test
        out.put(f"{type(exc).__name__}: {exc}")


def test_processes_starting_together_on_a_new_table(tmp_path: Path, recording: Path) -> None:
    ctx = mp.get_context("spawn")
    for round_ in range(3):
        out: mp.Queue = ctx.Queue()  # type: ignore[type-arg]
        procs = [ctx.Process(target=_digest_in_child, args=(str(tmp_path / f"state{round_}"), str(recording), out)) for _ in range(4)]
        for p in procs:
            p.start()
        got = [out.get(timeout=120) for _ in procs]
        for p in procs:
            p.join(timeout=60)
        assert got == [_truth(recording)] * 4

