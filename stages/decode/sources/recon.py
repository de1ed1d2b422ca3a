"""RECON-style HDF5: ``jackal/position`` [T, >=2], ``jackal/yaw`` [T] or [T, 1],
``images/rgb_left`` [T] of encoded images (variable-length bytes).

One file is one continuous recording (RECON stores one trajectory per
file); frames get timestamps ``i / processed_rate_hz``. Dataset names are
config (``hdf5_*_key``). Images are read one element at a time in the second
pass, so memory does not grow with the file.

Every libhdf5 call runs in a child process (:mod:`stages.decode.sources.hdf5_worker`)
and each answer has a deadline (``decode.hdf5_read_timeout_s``): libhdf5 can
loop forever on a damaged file, and that must end as a recording error naming
the file, not as a stage that never returns.
"""

from __future__ import annotations

import atexit
import json
import os
import select
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.errors import SourceError
from pipeline.stage import StageReport
from stages.decode.sources.base import (
    CorruptImage,
    EncodedImage,
    ImagePayload,
    ImageStamp,
    RecordingFormat,
    RecordingReader,
    ScanEvent,
    TopicTable,
)
from stages.decode.sources.hdf5_worker import FRAME_PREFIX, encode_frame, frame_sizes

if TYPE_CHECKING:
    from stages.decode.config import DecodeConfig


# The child imports numpy and h5py before it says it is ready; on a loaded machine
# that can take seconds, and it is not the file's fault, so it has its own limit.
STARTUP_TIMEOUT_S = 120.0
_REPO = Path(__file__).resolve().parents[3]
_WORKER = Path(__file__).resolve().with_name("hdf5_worker.py")


class _Stalled(Exception):
    """The child did not answer within the deadline."""


class _Gone(Exception):
    """The child exited (crashed) instead of answering."""


class _Hdf5Child:
    """A running :mod:`hdf5_worker` and the deadline-bounded pipe to it."""

    def __init__(self, path: Path, timeout_s: float) -> None:
        self.path = path
        self.timeout_s = timeout_s
        #: answers to an images request are still coming (reusing the child now would mix them up)
        self.streaming = False
        self._stderr = tempfile.TemporaryFile()
        # run as a file, not as stages.decode.sources.hdf5_worker: importing the packages above it would
        # load pyarrow and pydantic for nothing; sys.path[0] (the working folder, for -c) becomes the repository
        code = f"import sys, runpy; sys.path[0] = {str(_REPO)!r}; runpy.run_path({str(_WORKER)!r}, run_name='__main__')"
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, bufsize=0
        )
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._in = self.proc.stdin
        self._out = self.proc.stdout.fileno()
        self.receive("starting the HDF5 reader", STARTUP_TIMEOUT_S)

    def send(self, header: dict[str, Any], payload: bytes = b"") -> None:
        try:
            self._in.write(encode_frame(header, payload))
        except (BrokenPipeError, OSError):
            pass  # the child is gone; the next receive says how

    def _read(self, n: int, deadline: float) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._out], [], [], left)[0]:
                raise _Stalled
            chunk = os.read(self._out, min(n - len(buf), 1 << 20))
            if not chunk:
                raise _Gone
            buf += chunk
        return bytes(buf)

    def receive(self, doing: str, timeout_s: float | None = None) -> tuple[dict[str, Any], bytes]:
        """The next answer, or a :class:`SourceError` naming the file when the child stalls or dies."""
        limit = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + limit
        try:
            head_len, payload_len = frame_sizes(self._read(FRAME_PREFIX, deadline))
            header = json.loads(self._read(head_len, deadline))
            payload = self._read(payload_len, deadline) if payload_len else b""
        except _Stalled:
            self.kill()
            raise SourceError(
                f"{self.path}: libhdf5 did not finish {doing} within {limit:g} s and was stopped "
                "(it can loop forever on a damaged file); replace the file, or raise decode.hdf5_read_timeout_s "
                "if it is sound but on very slow storage"
            ) from None
        except _Gone:
            death = self._death()
            self.close()
            raise SourceError(f"{self.path}: the HDF5 reader crashed while {doing} ({death}); the file is damaged") from None
        if "error" in header:
            raise SourceError(str(header["error"]))
        return header, payload

    def _death(self) -> str:
        code = self.proc.wait()
        self._stderr.seek(0)
        lines = [ln for ln in self._stderr.read().decode("utf-8", "replace").splitlines() if ln.strip()]
        how = f"killed by signal {-code}" if code < 0 else f"exit status {code}"
        return f"{how}: {lines[-1].strip()}" if lines else how

    def alive(self) -> bool:
        return self.proc.poll() is None and not self._stderr.closed

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._stderr.close()

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self._in.close()  # the child ends its loop on end of input
                self.proc.wait(timeout=2.0)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        self._stderr.close()


# Children kept between recordings: a RECON data set is thousands of files, and starting
# Python + h5py for each would cost more than reading it. A child goes back here only
# after it answered everything it was asked; one that stalled or crashed is gone.
MAX_IDLE_CHILDREN = 4
_idle: list[_Hdf5Child] = []
_idle_lock = threading.Lock()


def _acquire(path: Path, timeout_s: float) -> _Hdf5Child:
    with _idle_lock:
        while _idle:
            child = _idle.pop()
            if child.alive():
                child.path, child.timeout_s = path, timeout_s
                return child
            child.close()
    return _Hdf5Child(path, timeout_s)


def _release(child: _Hdf5Child) -> None:
    if child.alive() and not child.streaming:
        child.send({"op": "close"})
        try:
            child.receive("closing the file")
        except SourceError:  # it stalled or died closing the file: not kept
            child.kill()
            return
        with _idle_lock:
            if len(_idle) < MAX_IDLE_CHILDREN:
                _idle.append(child)
                return
    child.close()


def _close_idle() -> None:
    with _idle_lock:
        while _idle:
            _idle.pop().close()


def _forget_idle() -> None:
    _idle.clear()  # a forked process must not share its parent's children (their pipes are the parent's)


atexit.register(_close_idle)
os.register_at_fork(after_in_child=_forget_idle)


class ReconReader(RecordingReader):
    format = "recon"
    presampled = True

    def __init__(
        self,
        path: Path,
        report: StageReport,
        rate_hz: float,
        image_key: str,
        position_key: str,
        yaw_key: str,
        read_timeout_s: float = 60.0,
    ) -> None:
        super().__init__(path, report)
        if path.is_file() and path.stat().st_size == 0:
            raise SourceError(f"{path}: the recording is empty (0 bytes)")
        self.keys = {"image": image_key, "position": position_key, "yaw": yaw_key}
        self.read_timeout_s = read_timeout_s
        self.period_ns = int(round(1e9 / rate_hz))
        self._child: _Hdf5Child | None = None
        n_images = self._open()
        self._table = TopicTable()
        self._table.add(image_key, "hdf5 images", n_images)

    def _open(self) -> int:
        """A child with the file open; the image count it reports."""
        child = _acquire(self.path, self.read_timeout_s)
        try:
            child.send({"op": "open", "path": str(self.path), "keys": self.keys})
            header, _ = child.receive("opening the file")
        except SourceError:
            _release(child)  # a refused file leaves the child sound; one that stalled or crashed is not kept
            raise
        except BaseException:
            child.close()
            raise
        self._child = child
        return int(header["n_images"])

    def _running(self) -> _Hdf5Child:
        if self._child is None or not self._child.alive():
            self._open()
        assert self._child is not None
        return self._child

    def close(self) -> None:
        if self._child is not None:
            _release(self._child)
            self._child = None

    def known_topics(self) -> TopicTable:
        return self._table

    def topics(self) -> TopicTable:
        return self._table

    def scan(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        child = self._running()
        child.send({"op": "poses"})
        header, payload = child.receive("reading the pose datasets")
        pos_shape, yaw_shape = tuple(header["position_shape"]), tuple(header["yaw_shape"])
        n_pos = int(np.prod(pos_shape, dtype=np.int64))
        values = np.frombuffer(payload, dtype=np.float64)
        pos, yaw = values[:n_pos].reshape(pos_shape), values[n_pos:].reshape(yaw_shape)
        n_img = int(header["n_images"])
        if pos.ndim != 2 or pos.shape[1] < 2:
            raise SourceError(f"{self.path}: {self.keys['position']} has shape {pos.shape}, expected [T, 2] or [T, 3]")
        if yaw.ndim == 2 and yaw.shape[1] == 1:
            yaw = yaw[:, 0]
        if yaw.ndim != 1:
            raise SourceError(f"{self.path}: {self.keys['yaw']} has shape {yaw.shape}, expected [T] or [T, 1]")
        n = min(len(pos), len(yaw), n_img)
        if not (len(pos) == len(yaw) == n_img):
            self.report.count("frames_truncated", max(len(pos), len(yaw), n_img) - n)
            self.report.warn(
                f"{self.path.name}: {len(pos)} positions, {len(yaw)} yaws and {n_img} images; the first {n} frames are used"
            )
        topic = self.keys["image"]
        for i in range(n):
            yield ImageStamp(topic, i, i * self.period_ns, 0, (float(pos[i, 0]), float(pos[i, 1]), float(yaw[i])))

    def read_images(self, topic: str, keys: Collection[int]) -> Iterator[tuple[int, ImagePayload]]:
        wanted = sorted(keys)
        if not wanted:
            return
        child = self._running()
        child.send({"op": "images"}, np.asarray(wanted, dtype="<i8").tobytes())
        child.streaming = True
        finished = False
        answered = 0
        try:
            while True:
                doing = f"reading element {wanted[answered]} of {self.keys['image']}" if answered < len(wanted) else "ending a read"
                header, payload = child.receive(doing)
                answered += 1
                if header.get("done"):
                    finished = True
                    child.streaming = False
                    return
                key = int(header["key"])
                if "corrupt" in header:
                    yield key, CorruptImage(str(header["corrupt"]))
                else:
                    yield key, EncodedImage(payload, "")
        finally:
            if not finished:  # abandoned mid-stream: its unread answers would answer the next request
                child.kill()
                if self._child is child:
                    self._child = None


_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def _is_hdf5(path: Path, head: bytes | None) -> bool:
    """HDF5 files may carry a user block: the superblock sits at 0, 512, 1024, ..."""
    if head is None:
        return False
    size = path.stat().st_size
    offset = 0
    with open(path, "rb") as f:
        while offset < min(size, 1 << 20):
            f.seek(offset)
            if f.read(8) == _HDF5_MAGIC:
                return True
            offset = 512 if offset == 0 else offset * 2
    return False


def _open(path: Path, config: DecodeConfig, report: StageReport) -> ReconReader:
    return ReconReader(
        path, report, config.processed_rate_hz, config.hdf5_image_key, config.hdf5_position_key, config.hdf5_yaw_key,
        config.hdf5_read_timeout_s,
    )  # fmt: skip


FORMAT = RecordingFormat("RECON HDF5", _open, _is_hdf5, suffixes=(".h5", ".hdf5"))
