"""NoMaD "processed" folders: ``<traj>/0.jpg .. T-1.jpg`` + ``traj_data.pkl``.

The recording is either one trajectory folder (it holds ``traj_data.pkl``)
or a dataset folder whose sub-folders are trajectories (natural name order:
``t2`` before ``t10``). Each trajectory is its own reader segment, so
trajectories are never joined. Frames get timestamps ``i / processed_rate_hz``
counted across the whole recording.

``traj_data.pkl`` is unpickled with an allow-list (numpy arrays, dicts,
lists and numbers only), so a pickle from elsewhere cannot run code.
"""

from __future__ import annotations

import importlib
import io
import pickle
import re
from array import array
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

if TYPE_CHECKING:
    from stages.decode.config import DecodeConfig


TRAJ_FILE = "traj_data.pkl"
TOPIC = "frames"

_ALLOWED = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("builtins", "dict"),
    ("builtins", "list"),
    ("builtins", "tuple"),
    ("builtins", "float"),
    ("builtins", "int"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),
}


class _SafeUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _ALLOWED:
            raise pickle.UnpicklingError(f"{module}.{name} is not allowed in {TRAJ_FILE}")
        return getattr(importlib.import_module(module), name)


def load_traj_data(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(position [T, 2], yaw [T]) of one ``traj_data.pkl``; ValueError with the reason otherwise."""
    try:
        data = _SafeUnpickler(io.BytesIO(path.read_bytes())).load()
    except Exception as err:  # noqa: BLE001 - truncated / hostile / not a pickle
        raise ValueError(f"does not unpickle ({type(err).__name__}: {err})") from None
    if not isinstance(data, dict) or "position" not in data or "yaw" not in data:
        keys = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"needs keys 'position' and 'yaw', has {keys}")
    pos = np.asarray(data["position"], dtype=np.float64)
    yaw = np.asarray(data["yaw"], dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] < 2:
        raise ValueError(f"position has shape {pos.shape}, expected [T, 2]")
    if yaw.ndim == 2 and yaw.shape[1] == 1:
        yaw = yaw[:, 0]
    if yaw.ndim != 1:
        raise ValueError(f"yaw has shape {yaw.shape}, expected [T] or [T, 1]")
    return pos[:, :2], yaw


def _natural_key(name: str) -> list[Any]:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def trajectory_dirs(root: Path) -> list[Path]:
    if (root / TRAJ_FILE).is_file():
        return [root]
    subs = [p for p in root.iterdir() if p.is_dir() and (p / TRAJ_FILE).is_file()]
    return sorted(subs, key=lambda p: _natural_key(p.name))


class ProcessedReader(RecordingReader):
    format = "processed"
    presampled = True

    def __init__(self, path: Path, report: StageReport, rate_hz: float) -> None:
        super().__init__(path, report)
        if not path.is_dir():
            raise SourceError(f"{path}: a processed recording is a folder of trajectories (0.jpg.. + {TRAJ_FILE})")
        self.dirs = trajectory_dirs(path)
        if not self.dirs:
            raise SourceError(
                f"{path}: no {TRAJ_FILE} in the folder or its sub-folders; a NoMaD processed recording is "
                f"<traj>/0.jpg..T.jpg + <traj>/{TRAJ_FILE}"
            )
        self.period_ns = int(round(1e9 / rate_hz))
        # key -> (trajectory folder index, image index), 8 bytes per frame
        self._seg = array("i")
        self._idx = array("i")
        self._table = TopicTable()

    def known_topics(self) -> TopicTable:
        return self.topics()

    def topics(self) -> TopicTable:
        if not self._table.topics:
            self._table.add(TOPIC, "processed frames", len(self._seg) or None)
        return self._table

    def scan(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        key = 0
        unreadable = 0
        for seg, d in enumerate(self.dirs):
            try:
                pos, yaw = load_traj_data(d / TRAJ_FILE)
            except (OSError, ValueError) as err:
                unreadable += 1
                self.report.warn(f"{d / TRAJ_FILE}: {err}; trajectory {d.name} skipped")
                continue
            n = min(len(pos), len(yaw))
            if len(pos) != len(yaw):
                self.report.warn(
                    f"{d / TRAJ_FILE}: {len(pos)} positions but {len(yaw)} yaws; the first {n} frames are used"
                )
            missing = 0
            for i in range(n):
                if not (d / f"{i}.jpg").is_file():
                    missing += 1
                    continue
                self._seg.append(seg)
                self._idx.append(i)
                yield ImageStamp(TOPIC, key, key * self.period_ns, seg, (float(pos[i, 0]), float(pos[i, 1]), float(yaw[i])))
                key += 1
            if missing:
                self.report.count("images_missing", missing)
                self.report.warn(f"{d}: {missing} of {n} images (<i>.jpg) are missing; those frames are skipped")
            extra = sum(1 for p in d.glob("*.jpg") if p.stem.isdigit() and int(p.stem) >= n)
            if extra:
                self.report.warn(f"{d}: {extra} images have no pose in {TRAJ_FILE} and were ignored")
        if unreadable:
            self.report.count("trajectories_unreadable", unreadable)
        self._table = TopicTable()
        self._table.add(TOPIC, "processed frames", key)

    def read_images(self, topic: str, keys: Collection[int]) -> Iterator[tuple[int, ImagePayload]]:
        for key in sorted(keys):
            seg, i = self._seg[key], self._idx[key]
            path = self.dirs[seg] / f"{i}.jpg"
            try:
                data = path.read_bytes()
            except OSError as err:
                yield key, CorruptImage(f"{path} cannot be read ({err.strerror})")
                continue
            yield key, EncodedImage(data, "jpeg")


def _open(path: Path, config: DecodeConfig, report: StageReport) -> ProcessedReader:
    return ProcessedReader(path, report, config.processed_rate_hz)


FORMAT = RecordingFormat(
    "NoMaD processed folders", _open, lambda path, head: head is None and bool(trajectory_dirs(path)),
    folder=f"a NoMaD processed folder (<traj>/{TRAJ_FILE})",
)  # fmt: skip
