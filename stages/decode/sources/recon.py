"""RECON-style HDF5: ``jackal/position`` [T, >=2], ``jackal/yaw`` [T] or [T, 1],
``images/rgb_left`` [T] of encoded images (variable-length bytes).

One file is one continuous recording (RECON stores one trajectory per
file); frames get timestamps ``i / processed_rate_hz``. Dataset names are
config (``hdf5_*_key``). Images are read one element at a time in the second
pass, so memory does not grow with the file.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import SourceError
from pipeline.stage import StageReport
from stages.decode.sources.base import (
    CorruptImage,
    EncodedImage,
    ImagePayload,
    ImageStamp,
    RecordingReader,
    ScanEvent,
    TopicTable,
)

HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
# deflate cannot compress better than about 1032:1, so a dataset declaring more
# bytes than this many times the file's size cannot be real data (it is unallocated
# fill, and reading it would allocate the declared size).
MAX_DECLARED_BYTES_PER_FILE_BYTE = 1100
# soft links may chain; a loop must not hang the check
MAX_SOFT_LINK_DEPTH = 16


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


class ReconReader(RecordingReader):
    format = "recon"
    presampled = True

    def __init__(self, path: Path, report: StageReport, rate_hz: float, image_key: str, position_key: str, yaw_key: str) -> None:
        super().__init__(path, report)
        import h5py

        if path.is_file() and path.stat().st_size == 0:
            raise SourceError(f"{path}: the recording is empty (0 bytes)")
        try:
            self._f = h5py.File(path, "r")
        except OSError as err:
            raise SourceError(f"{path}: cannot open as HDF5 ({err}); the file may be truncated or not HDF5") from None
        self.keys = {"image": image_key, "position": position_key, "yaw": yaw_key}
        try:
            found = {k: _refuse_outside_data(self._f, k, path) for k in self.keys.values()}
        except SourceError:
            self._f.close()
            raise
        except Exception as err:  # noqa: BLE001 - h5py raises OSError/KeyError/ValueError on damage
            self._f.close()
            raise SourceError(f"{path}: the HDF5 structure cannot be read ({err}); the file may be damaged") from None
        missing = [k for k, obj in found.items() if obj is None]
        if missing:
            have = ", ".join(_datasets(self._f)) or "(none)"
            self._f.close()
            raise SourceError(
                f"{path}: no dataset {', '.join(repr(m) for m in missing)}; datasets in the file: {have}; "
                f"set decode.hdf5_image_key / hdf5_position_key / hdf5_yaw_key"
            )
        self.period_ns = int(round(1e9 / rate_hz))
        self._table = TopicTable()
        self._table.add(image_key, "hdf5 images", int(self._f[image_key].shape[0]) if self._f[image_key].shape else 0)

    def close(self) -> None:
        try:
            self._f.close()
        except Exception:  # noqa: BLE001
            pass

    def known_topics(self) -> TopicTable:
        return self._table

    def topics(self) -> TopicTable:
        return self._table

    def scan(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        try:
            pos = np.asarray(self._f[self.keys["position"]][()], dtype=np.float64)
            yaw = np.asarray(self._f[self.keys["yaw"]][()], dtype=np.float64)
            n_img = int(self._f[self.keys["image"]].shape[0])
        except Exception as err:  # noqa: BLE001 - h5py raises OSError/KeyError/ValueError on damage
            raise SourceError(f"{self.path}: the pose datasets cannot be read ({err}); the file may be truncated") from None
        if pos.ndim != 2 or pos.shape[1] < 2:
            raise SourceError(f"{self.path}: {self.keys['position']} has shape {pos.shape}, expected [T, 2] or [T, 3]")
        if yaw.ndim == 2 and yaw.shape[1] == 1:
            yaw = yaw[:, 0]
        if yaw.ndim != 1:
            raise SourceError(f"{self.path}: {self.keys['yaw']} has shape {yaw.shape}, expected [T] or [T, 1]")
        n = min(len(pos), len(yaw), n_img)
        if not (len(pos) == len(yaw) == n_img):
            self.report.warn(
                f"{self.path.name}: {len(pos)} positions, {len(yaw)} yaws and {n_img} images; the first {n} frames are used"
            )
        topic = self.keys["image"]
        for i in range(n):
            yield ImageStamp(topic, i, i * self.period_ns, 0, (float(pos[i, 0]), float(pos[i, 1]), float(yaw[i])))

    def read_images(self, topic: str, keys: Collection[int]) -> Iterator[tuple[int, ImagePayload]]:
        ds = self._f[self.keys["image"]]
        for i in sorted(keys):
            try:
                data = _as_bytes(ds[i])
            except Exception as err:  # noqa: BLE001
                yield i, CorruptImage(f"element {i} of {self.keys['image']} cannot be read ({type(err).__name__}: {err})")
                continue
            yield i, EncodedImage(data, "")
