"""Leases: "I am reading (or writing) these entries; gc, keep your hands off".

A lease is one small record per holder, ``<root>/.leases/<id>.json``::

    {"id": ..., "holder": "train hyp-3f2a", "kind": "read", "host": ..., "pid": ...,
     "keys": [...], "created": <epoch s>, "expires": <epoch s>}

The holder rewrites it from a heartbeat thread every ``ttl_s / 3`` with a new
``expires``, and deletes it when done. ``cache gc`` keeps every entry whose
key is named by a *live* lease: one that has not expired and whose holder,
when it ran on the gc's own node (host, boot and pid namespace:
:func:`pipeline.locks.node_id`), is still alive (a SIGKILLed holder's lease
is ignored at once there; elsewhere it is ignored once it expires).

One record per holder rather than one per key keeps a long reader (a training
run over hundreds of entries) at one small write per heartbeat, and gc at one
read per holder.

Expiry is judged two ways, and a lease lapses only when both say so: by the
``expires`` the holder wrote (the holder's clock against the reader's), and by
the age of the record as the storage stamped it (the file server's or object
store's clock against the reader's) against the ``ttl`` the record carries. A
holder whose clock runs behind by more than ``ttl_s`` would otherwise have its
lease ignored at once, and gc would delete the entries it is reading; with
the storage's stamp only a reader whose own clock is off by more than
``ttl_s`` misjudges it (NTP keeps all of them well within that).
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal, Protocol

from pipeline.locks import node_id, pid_alive

LeaseKind = Literal["read", "write"]
DEFAULT_TTL_S = 120.0


class LeaseBackend(Protocol):
    def write_lease(self, lease_id: str, data: bytes) -> None: ...

    def delete_lease(self, lease_id: str) -> None: ...

    def read_leases(self) -> list[tuple[str, dict[str, Any] | None, float]]:
        """(id, parsed record or None when unreadable, age of the record in seconds)."""
        ...


@dataclass(frozen=True)
class LeaseRecord:
    id: str
    holder: str
    kind: str
    host: str
    pid: int
    keys: tuple[str, ...]
    created: float
    expires: float
    node: str = ""
    #: the holder's ttl (0: a record from a version that did not write it) and the record's age by the
    #: storage's timestamp, so expiry does not rest on the holder's clock alone
    ttl: float = 0.0
    age: float = float("inf")

    @classmethod
    def parse(cls, lease_id: str, data: dict[str, Any], age: float = float("inf")) -> LeaseRecord:
        return cls(
            id=lease_id,
            holder=str(data.get("holder", "")),
            kind=str(data.get("kind", "read")),
            host=str(data.get("host", "")),
            pid=int(data.get("pid", 0)),
            keys=tuple(str(k) for k in data.get("keys", [])),
            created=float(data.get("created", 0.0)),
            expires=float(data.get("expires", 0.0)),
            node=str(data.get("node", "")),
            ttl=float(data.get("ttl", 0.0) or 0.0),
            age=float(age),
        )

    def dead_here(self) -> bool:
        """Written by a process of this node (host, boot, pid namespace) that has exited."""
        return bool(self.node) and self.node == node_id() and not pid_alive(self.pid)

    def unexpired(self, now: float, slack_s: float = 0.0) -> bool:
        """Not yet ``slack_s`` past its expiry by the holder's clock or by the storage's timestamp."""
        return now < self.expires + slack_s or (self.ttl > 0 and self.age < self.ttl + slack_s)

    def live(self, now: float | None = None) -> bool:
        now = time.time() if now is None else now
        return self.unexpired(now) and not self.dead_here()


def live_leases(backend: LeaseBackend) -> list[LeaseRecord]:
    now = time.time()
    out = []
    for lease_id, data, age in backend.read_leases():
        if data is None:
            continue
        try:
            rec = LeaseRecord.parse(lease_id, data, age)
        except (TypeError, ValueError):
            continue
        if rec.live(now):
            out.append(rec)
    return out


def prune_dead_leases(backend: LeaseBackend, min_age_s: float = 0.0) -> int:
    """Delete the records of dead or expired holders (and unreadable ones older than ``min_age_s``)."""
    now = time.time()
    n = 0
    for lease_id, data, age in backend.read_leases():
        if data is None:
            if age >= max(min_age_s, 60.0):  # a record caught mid-write reads as garbage for an instant
                backend.delete_lease(lease_id)
                n += 1
            continue
        try:
            rec = LeaseRecord.parse(lease_id, data, age)
        except (TypeError, ValueError):
            continue
        if rec.dead_here() or not rec.unexpired(now, min_age_s):
            backend.delete_lease(lease_id)
            n += 1
    return n


class Lease:
    """A held lease; use as a context manager (``ArtifactStore.lease(...)``).

    Entering writes the record and starts the heartbeat; leaving stops it and
    deletes the record. ``add(keys)`` extends the set while held.
    """

    def __init__(
        self,
        backend: LeaseBackend,
        keys: Iterable[str],
        holder: str,
        ttl_s: float = DEFAULT_TTL_S,
        kind: LeaseKind = "read",
    ) -> None:
        if ttl_s <= 0:
            raise ValueError("lease ttl_s must be positive")
        self.backend = backend
        self.keys: set[str] = set(keys)
        self.holder = holder
        self.ttl_s = float(ttl_s)
        self.kind = kind
        self.host = socket.gethostname()
        self.pid = os.getpid()
        self.id = f"{self.host}-{self.pid}-{uuid.uuid4().hex[:12]}"
        self.created = time.time()
        self.renewals = 0
        self.last_error: BaseException | None = None
        self._mutex = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def heartbeat_s(self) -> float:
        return max(self.ttl_s / 3.0, 0.05)

    def _record(self) -> bytes:
        return json.dumps(
            {
                "id": self.id,
                "holder": self.holder,
                "kind": self.kind,
                "host": self.host,
                "pid": self.pid,
                "node": node_id(),
                "keys": sorted(self.keys),
                "created": self.created,
                "expires": time.time() + self.ttl_s,
                "ttl": self.ttl_s,
            },
            sort_keys=True,
        ).encode()

    def renew(self) -> None:
        with self._mutex:
            self.backend.write_lease(self.id, self._record())
            self.renewals += 1

    def add(self, keys: Iterable[str]) -> None:
        with self._mutex:
            self.keys.update(keys)
        self.renew()

    def __enter__(self) -> Lease:
        self.renew()
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, name=f"lease-{self.id}", daemon=True)
        self._thread.start()
        return self

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            try:
                self.renew()
            except Exception as exc:  # a flaky mount or endpoint: keep trying until the lease expires
                self.last_error = exc

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.release()

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        try:
            self.backend.delete_lease(self.id)
        except Exception:  # it expires on its own
            pass
