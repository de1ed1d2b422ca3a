"""The child process that does every libhdf5 call of the RECON reader, and its wire format.

libhdf5 can loop forever on some damaged files (a corrupt global heap or
B-tree), inside C code that no Python signal or thread can interrupt. So the
reader (:mod:`stages.decode.sources.recon`) never calls h5py itself: it starts
this module as a child process, sends it requests and waits for each answer
with a deadline; a child that does not answer in time is killed and the
recording is reported as damaged. A child that crashes (libhdf5 can also
segfault on damage) takes only itself down.

Wire format, both ways on the child's stdin/stdout: a frame is
``struct "<IQ"`` (header length, payload length), a JSON header, then raw
payload bytes. No pickle: the parent only ever decodes JSON and raw numbers.

Requests: ``open`` (path and dataset names; runs the outside-data checks),
``poses`` (the position and yaw datasets as float64), ``images`` (payload:
int64 keys; one answer per key, then ``{"done": true}``), ``close`` (let go
of the file, so the child can wait for the next one).
"""

from __future__ import annotations

import json
import os
import struct
import sys
from pathlib import Path
from typing import IO, Any

import numpy as np

from pipeline.errors import SourceError

_FRAME = struct.Struct("<IQ")

# deflate cannot compress better than about 1032:1, so a dataset declaring more
# bytes than this many times the file's size cannot be real data (it is unallocated
# fill, and reading it would allocate the declared size).
MAX_DECLARED_BYTES_PER_FILE_BYTE = 1100
# soft links may chain; a loop must not hang the check
MAX_SOFT_LINK_DEPTH = 16


def encode_frame(header: dict[str, Any], payload: bytes | memoryview = b"") -> bytes:
    head = json.dumps(header).encode()
    return _FRAME.pack(len(head), len(payload)) + head + bytes(payload)


def frame_sizes(prefix: bytes) -> tuple[int, int]:
    """(header length, payload length) from a frame's first :data:`FRAME_PREFIX` bytes."""
    head_len, payload_len = _FRAME.unpack(prefix)
    return int(head_len), int(payload_len)


FRAME_PREFIX = _FRAME.size


# ---------------------------------------------------------------------------
# child side: everything below runs only in the child process


def _as_bytes(value: Any) -> bytes:
    if isinstance(value, (bytes, bytearray)):
        return bytes(value)
    if isinstance(value, np.void):
        return value.tobytes()
    if isinstance(value, np.ndarray):
        return np.ascontiguousarray(value).tobytes()
    if isinstance(value, str):
        return value.encode("latin-1")
    raise TypeError(f"image element of type {type(value).__name__}")


def _refuse_outside_data(f: Any, key: str, path: Path, depth: int = 0) -> Any:
    """The dataset at ``key``, refusing anything that makes HDF5 read bytes from outside ``path``.

    External links, external raw storage and virtual datasets all read other
    files (``/etc/passwd`` into the pose columns); checked link by link with
    ``getlink`` so h5py never resolves an external link on the way.
    """
    import h5py

    if depth > MAX_SOFT_LINK_DEPTH:
        raise SourceError(f"{path}: {key!r} is reached through more than {MAX_SOFT_LINK_DEPTH} soft links; the file is not a RECON recording")
    group = f
    parts = [p for p in key.split("/") if p]
    for i, name in enumerate(parts):
        link = group.get(name, getlink=True)
        here = "/".join(parts[: i + 1])
        if link is None:
            return None
        if isinstance(link, h5py.ExternalLink):
            raise SourceError(
                f"{path}: {here!r} is an external link to {link.filename}:{link.path}; "
                "recordings must hold their own data (copy it in, e.g. with h5copy)"
            )
        if isinstance(link, h5py.SoftLink):
            target = link.path if link.path.startswith("/") else "/".join(parts[:i] + [link.path])
            rest = "/".join(parts[i + 1 :])
            return _refuse_outside_data(f, f"{target}/{rest}" if rest else target, path, depth + 1)
        group = group[name]
    if isinstance(group, h5py.Dataset):
        if group.is_virtual:
            raise SourceError(f"{path}: {key!r} is a virtual dataset that maps other files; recordings must hold their own data")
        if group.external:
            raise SourceError(
                f"{path}: {key!r} keeps its raw data in external file(s) ({', '.join(str(e[0]) for e in group.external)}); "
                "recordings must hold their own data"
            )
        declared = int(np.prod(group.shape, dtype=np.float64) * group.dtype.itemsize) if group.shape else group.dtype.itemsize
        size = path.stat().st_size
        if declared > MAX_DECLARED_BYTES_PER_FILE_BYTE * size:
            raise SourceError(
                f"{path}: {key!r} declares shape {group.shape} ({declared / 2**20:.1f} MiB) in a file of {size} bytes; "
                "the file is damaged or not a real recording"
            )
    return group


def _datasets(f: Any) -> list[str]:
    names: list[str] = []
    f.visititems(lambda name, obj: names.append(name) if hasattr(obj, "shape") else None)
    return names


class _Session:
    """One open RECON file in the child; each method answers one request."""

    def __init__(self) -> None:
        self.f: Any = None
        self.path = Path()
        self.keys: dict[str, str] = {}

    def open(self, req: dict[str, Any], out: IO[bytes]) -> None:
        import h5py

        if self.f is not None:  # the child is reused from one recording to the next
            self.f.close()
            self.f = None
        self.path = Path(req["path"])
        self.keys = dict(req["keys"])
        try:
            self.f = h5py.File(self.path, "r")
        except OSError as err:
            raise SourceError(f"{self.path}: cannot open as HDF5 ({err}); the file may be truncated or not HDF5") from None
        try:
            found = {k: _refuse_outside_data(self.f, k, self.path) for k in self.keys.values()}
        except SourceError:
            raise
        except Exception as err:  # noqa: BLE001 - h5py raises OSError/KeyError/ValueError on damage
            raise SourceError(f"{self.path}: the HDF5 structure cannot be read ({err}); the file may be damaged") from None
        missing = [k for k, obj in found.items() if obj is None]
        if missing:
            have = ", ".join(_datasets(self.f)) or "(none)"
            raise SourceError(
                f"{self.path}: no dataset {', '.join(repr(m) for m in missing)}; datasets in the file: {have}; "
                f"set decode.hdf5_image_key / hdf5_position_key / hdf5_yaw_key"
            )
        images = self.f[self.keys["image"]]
        out.write(encode_frame({"ok": True, "n_images": int(images.shape[0]) if images.shape else 0}))

    def close(self, out: IO[bytes]) -> None:
        """Let go of the file (h5py holds a lock on it) before the child waits for the next recording."""
        if self.f is not None:
            self.f.close()
            self.f = None
        out.write(encode_frame({"ok": True}))

    def poses(self, req: dict[str, Any], out: IO[bytes]) -> None:
        try:
            # np.array, not np.ascontiguousarray: that turns a scalar dataset into shape (1,), hiding the bad shape
            pos = np.array(self.f[self.keys["position"]][()], dtype=np.float64, order="C")
            yaw = np.array(self.f[self.keys["yaw"]][()], dtype=np.float64, order="C")
            n_img = int(self.f[self.keys["image"]].shape[0])
        except Exception as err:  # noqa: BLE001 - h5py raises OSError/KeyError/ValueError on damage
            raise SourceError(f"{self.path}: the pose datasets cannot be read ({err}); the file may be truncated") from None
        header = {"ok": True, "position_shape": list(pos.shape), "yaw_shape": list(yaw.shape), "n_images": n_img}
        out.write(encode_frame(header, pos.tobytes() + yaw.tobytes()))

    def images(self, req: dict[str, Any], out: IO[bytes], payload: bytes) -> None:
        ds = self.f[self.keys["image"]]
        for i in np.frombuffer(payload, dtype="<i8").tolist():
            try:
                data = _as_bytes(ds[i])
            except Exception as err:  # noqa: BLE001 - a damaged element is one lost image, not a lost file
                out.write(encode_frame({"key": i, "corrupt": f"element {i} of {self.keys['image']} cannot be read ({type(err).__name__}: {err})"}))
                continue
            out.write(encode_frame({"key": i}, data))
            out.flush()
        out.write(encode_frame({"done": True}))


def _read_exact(inp: IO[bytes], n: int) -> bytes | None:
    data = inp.read(n)
    return data if data is not None and len(data) == n else None


def serve(inp: IO[bytes], out: IO[bytes]) -> None:
    """Answer requests until the parent closes the pipe."""
    import h5py  # noqa: F401 - imported before "ready", so the parent's deadline does not include start-up

    out.write(encode_frame({"ready": True}))
    out.flush()
    session = _Session()
    while True:
        prefix = _read_exact(inp, FRAME_PREFIX)
        if prefix is None:
            return
        head_len, payload_len = frame_sizes(prefix)
        head = _read_exact(inp, head_len)
        payload = _read_exact(inp, payload_len) if payload_len else b""
        if head is None or payload is None:
            return
        req = json.loads(head)
        try:
            if req["op"] == "open":
                session.open(req, out)
            elif req["op"] == "poses":
                session.poses(req, out)
            elif req["op"] == "images":
                session.images(req, out, payload)
            elif req["op"] == "close":
                session.close(out)
            else:
                raise SourceError(f"unknown request {req['op']!r}")
        except SourceError as err:
            out.write(encode_frame({"error": str(err)}))
        out.flush()


def main() -> None:
    # only frames may reach the parent's pipe: anything printed (by a library) goes to stderr
    out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    serve(sys.stdin.buffer, out)


if __name__ == "__main__":
    main()
