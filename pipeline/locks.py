"""Per-key locks, so two writers of the same entry compute it once.

Two modes:

* ``flock`` (default): ``fcntl.flock`` on a lock file. The kernel drops it when
  the holder dies, so a SIGKILLed writer never blocks the next run. Reliable
  on local disks; on some NFS mounts flock is emulated per client or not at
  all, so processes on two machines may both "hold" it.
* ``soft``: an ``mkdir``-created lock directory (atomic on NFS too) with an
  owner file whose mtime the holder refreshes from a heartbeat thread. A
  waiter breaks the lock when the heartbeat is older than ``stale_after_s``
  (its holder died or lost the mount), or at once when the holder ran on the
  waiter's own node (:func:`node_id`) and its pid has exited, by renaming it
  aside first so two waiters cannot both break and both take it. Staleness
  compares the owner file's mtime (set by the file server) with the waiter's
  clock: hosts need clocks well within ``stale_after_s`` of the server's.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import socket
import threading
import time
import uuid
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Protocol

from pipeline.errors import LockTimeoutError, StoreError

LockMode = Literal["flock", "soft"]
_POLL_S = 0.05


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    except (OverflowError, ValueError):
        return False
    return True


_NODE: str | None = None


def node_id() -> str:
    """Where this process's pid means something: host name, boot id and pid namespace.

    Two processes with equal node ids can judge each other's liveness by pid;
    containers that share a host name (host networking) have different pid
    namespaces, so they never mistake each other's pids.
    """
    global _NODE
    if _NODE is None:
        try:
            boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        except OSError:
            boot = ""
        try:
            ns = os.stat("/proc/self/ns/pid").st_ino
        except OSError:
            ns = 0
        _NODE = f"{socket.gethostname()}/{boot}/{ns}"
    return _NODE


def holder_dead(owner: dict) -> bool:  # type: ignore[type-arg]
    """True when a lock or lease record was written by a process on this node that has exited."""
    node, pid = owner.get("node"), owner.get("pid")
    if not node or node != node_id() or not isinstance(pid, int):
        return False
    return not pid_alive(pid)


class KeyLock(Protocol):
    def __enter__(self) -> KeyLock: ...

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None: ...

    def held_by_other(self) -> bool:
        """True when another live process holds the lock (a gc safety check)."""
        ...


#: what flock(2) says on a filesystem (some NFS mounts, CIFS, FUSE) that has no locks at all
_NO_FLOCK = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS, errno.EINVAL}


def _flock(fd: int, op: int, path: Path) -> None:
    """``fcntl.flock``; a filesystem without locks is a StoreError that says to use soft locks, not an OSError."""
    try:
        fcntl.flock(fd, op)
    except BlockingIOError:
        raise
    except OSError as exc:
        if exc.errno not in _NO_FLOCK:
            raise
        raise StoreError(
            f"{path}: the filesystem under the store does not support flock ({exc.strerror}); "
            'set lock = "soft" in the [store] table of the project config (or pass --set store.lock=soft) and rerun'
        ) from None


def _open_lock_file(path: Path) -> int:
    """The lock file's descriptor, created if missing.

    Mode 0o666 lets the umask decide, as for every other file the store writes: in a group store
    (umask 002, setgid folders) another member must be able to lock the same key. A lock file this
    user may not write (created by an older version, 0644) is opened read-only: flock does not
    need write access.
    """
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except PermissionError:
        if not path.exists():
            raise
        return os.open(path, os.O_RDONLY)


class FlockLock:
    def __init__(self, path: Path, timeout_s: float) -> None:
        self.path = path
        self.timeout_s = timeout_s
        self._fd: int | None = None

    def __enter__(self) -> FlockLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = _open_lock_file(self.path)
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                _flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB, self.path)
                break
            except StoreError:
                os.close(fd)
                raise
            except BlockingIOError:
                if time.monotonic() > deadline:
                    os.close(fd)
                    raise LockTimeoutError(
                        f"{self.path}: waited {self.timeout_s:.0f}s for another writer of this entry; "
                        "if no other run is active, raise store.lock_timeout_s or delete the lock file"
                    ) from None
                time.sleep(_POLL_S)
        self._fd = fd
        return self

    def __exit__(self, et, e, tb) -> None:  # type: ignore[no-untyped-def]
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def held_by_other(self) -> bool:
        if not self.path.exists():
            return False
        # read-only and shared: asking needs no write access (`cache gc --dry-run` on a read-only store),
        # and a shared probe still fails while a writer holds the lock exclusively
        fd = os.open(self.path, os.O_RDONLY)
        try:
            _flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB, self.path)
        except BlockingIOError:
            return True
        else:
            fcntl.flock(fd, fcntl.LOCK_UN)
            return False
        finally:
            os.close(fd)


class SoftLock:
    def __init__(self, path: Path, timeout_s: float, stale_after_s: float = 60.0) -> None:
        self.path = path.with_suffix(".softlock")
        self.timeout_s = timeout_s
        self.stale_after_s = stale_after_s
        self.heartbeat_s = max(stale_after_s / 6.0, 0.05)
        self._token = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex}"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def _owner(self) -> Path:
        return self.path / "owner.json"

    def _try_take(self) -> bool:
        try:
            os.mkdir(self.path)
        except FileExistsError:
            return False
        self._owner.write_text(
            json.dumps({"token": self._token, "since": time.time(), "host": socket.gethostname(), "pid": os.getpid(), "node": node_id()})
        )
        return True

    def _read_owner(self, where: Path | None = None) -> dict[str, Any] | None:
        try:
            owner = json.loads(((where or self.path) / "owner.json").read_text())
        except (FileNotFoundError, NotADirectoryError, json.JSONDecodeError, UnicodeDecodeError):
            return None
        return owner if isinstance(owner, dict) else None

    def _owner_dead(self) -> bool:
        owner = self._read_owner()
        return owner is not None and holder_dead(owner)

    def _heartbeat_age(self) -> float | None:
        try:
            return time.time() - self._owner.stat().st_mtime
        except FileNotFoundError:
            try:  # created but owner file not yet written: judge by the dir
                return time.time() - self.path.stat().st_mtime
            except FileNotFoundError:
                return None

    def _break_stale(self, judged: str | None) -> None:
        """Rename the lock aside and delete it, unless it turns out not to be the one judged stale.

        ``judged`` is the token of the owner found stale (None: no owner file yet). Two waiters can judge
        one dead lock stale at once; the first breaks it and takes a fresh one before the second
        renames, so the second's rename moves the *live* lock aside. It sees another token there and
        puts the lock back, instead of taking it too.
        """
        aside = self.path.with_name(f"{self.path.name}.broken-{uuid.uuid4().hex}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return
        found = self._read_owner(aside)
        if found is not None and found.get("token") != judged:
            try:
                os.rename(aside, self.path)
                return
            except OSError:  # taken again meanwhile: the one we moved has lost it, as a stale holder does
                pass
        shutil.rmtree(aside, ignore_errors=True)

    def __enter__(self) -> SoftLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        deadline = time.monotonic() + self.timeout_s
        while not self._try_take():
            owner = self._read_owner()
            age = self._heartbeat_age()
            if age is not None and (age > self.stale_after_s or (owner is not None and holder_dead(owner))):
                self._break_stale(owner.get("token") if owner is not None else None)
                continue
            if time.monotonic() > deadline:
                raise LockTimeoutError(
                    f"{self.path}: waited {self.timeout_s:.0f}s for another writer of this entry; "
                    "if no other run is active anywhere, delete this directory"
                )
            time.sleep(_POLL_S)
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, name="softlock-heartbeat", daemon=True)
        self._thread.start()
        return self

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            try:
                os.utime(self._owner)
            except FileNotFoundError:  # broken by someone who judged us stale
                return

    def __exit__(self, et, e, tb) -> None:  # type: ignore[no-untyped-def]
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        try:
            owner = json.loads(self._owner.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return
        if owner.get("token") == self._token:  # never release a lock someone else took over
            self._break_stale(self._token)

    def held_by_other(self) -> bool:
        age = self._heartbeat_age()
        return age is not None and age <= self.stale_after_s and not self._owner_dead()


def make_lock(mode: LockMode, path: Path, timeout_s: float, stale_after_s: float = 60.0) -> KeyLock:
    if mode == "flock":
        return FlockLock(path, timeout_s)
    return SoftLock(path, timeout_s, stale_after_s)
