"""NoMaD "processed" folders: ``<traj>/0.jpg .. T-1.jpg`` + ``traj_data.pkl``.

The recording is either one trajectory folder (it holds ``traj_data.pkl``),
a dataset folder whose sub-folders are trajectories, or a folder of such
data sets (``datasets/recon/<traj>``): the trajectories are the folders with
``traj_data.pkl`` at the shallowest depth that has any, in natural order
(``t2`` before ``t10``); any deeper ones are named in a counted warning.
Each trajectory is its own reader segment, so trajectories are never joined. Frame ``i`` gets the timestamp
``i / processed_rate_hz`` counted across the whole recording by pose index,
so a missing image leaves a time gap and the trajectory is cut there like
at any other gap (consumers assume consecutive frames are one period apart).
Images are ``<i>.jpg`` as NoMaD writes them; ``<i>.jpeg``, ``<i>.png`` and
``<i>.webp`` are read too (the bytes decide the format, not the name).

``traj_data.pkl`` is unpickled with an allow-list (numpy arrays, dicts,
lists and numbers only), so a pickle from elsewhere cannot run code.
"""

from __future__ import annotations

import importlib
import io
import os
import pickle
import re
from array import array
from collections.abc import Callable, Collection, Iterator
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
#: image file endings, in the order preferred when one frame has several
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp")
#: how many folder levels below the recording are searched for trajectories (datasets/<set>/<traj> is 2)
MAX_DEPTH = 3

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


#: bytes an array may take beyond the pickle's own size (numpy's own pickles never need more than the file)
_SLACK_BYTES = 1 << 20


def _nbytes(shape: Any, dtype: Any) -> int:
    dims = (shape,) if isinstance(shape, int) else tuple(shape)
    n = int(np.dtype(dtype if dtype is not None else float).itemsize)
    for d in dims:
        n *= max(int(d), 0)
    return n


def _bounded_ndarray(*args: Any, **kwargs: Any) -> np.ndarray:
    """np.ndarray for pickles; a direct call allocates the shape it is asked for, so only small ones pass."""
    shape = args[0] if args else kwargs.get("shape", ())
    dtype = args[1] if len(args) > 1 else kwargs.get("dtype")
    if _nbytes(shape, dtype) > _SLACK_BYTES:
        raise pickle.UnpicklingError(f"an array of shape {shape} is larger than a {TRAJ_FILE} array built this way")
    return np.ndarray(*args, **kwargs)


class _SafeUnpickler(pickle.Unpickler):
    def __init__(self, raw: bytes) -> None:
        super().__init__(io.BytesIO(raw))
        self.max_bytes = len(raw) + _SLACK_BYTES

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _ALLOWED:
            raise pickle.UnpicklingError(f"{module}.{name} is not allowed in {TRAJ_FILE}")
        found = getattr(importlib.import_module(module), name)
        if name == "ndarray":
            return _bounded_ndarray
        if name != "_reconstruct":
            return found
        limit = self.max_bytes

        # a few bytes of pickle can ask for _reconstruct(ndarray, (10**6, 10**6), ...): refused before numpy allocates it
        def bounded(subtype: Any, shape: Any, dtype: Any) -> Any:
            if subtype is _bounded_ndarray:
                subtype = np.ndarray  # the subtype numpy's pickles pass is the class find_class replaced
            if _nbytes(shape, dtype.decode("latin-1") if isinstance(dtype, bytes) else dtype) > limit:
                raise pickle.UnpicklingError(f"an array of shape {shape} is larger than the {TRAJ_FILE} holding it")
            return found(subtype, shape, dtype)

        return bounded


def _expanded_size(data: Any, limit: int) -> int:
    """The numbers ``data`` holds counting every reference: the pickle memo lets one list be referenced a
    million times for two bytes each, which np.asarray would copy into a matrix far larger than memory."""
    total = 0
    stack = [data]
    while stack:
        obj = stack.pop()
        if isinstance(obj, np.ndarray):
            total += obj.size
            if obj.dtype == object:
                stack.extend(obj.ravel().tolist())
        elif isinstance(obj, (list, tuple)):
            total += len(obj)
            stack.extend(o for o in obj if isinstance(o, (list, tuple, np.ndarray)))
        if total > limit:
            break
    return total


def load_traj_data(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(position [T, 2], yaw [T]) of one ``traj_data.pkl``; ValueError with the reason otherwise."""
    try:
        raw = path.read_bytes()
        data = _SafeUnpickler(raw).load()
    except Exception as err:  # noqa: BLE001 - truncated / hostile / not a pickle
        raise ValueError(f"does not unpickle ({type(err).__name__}: {err})") from None
    limit = len(raw) + _SLACK_BYTES
    if isinstance(data, dict):
        for key in ("position", "yaw"):
            if _expanded_size(data.get(key), limit) > limit:
                raise ValueError(
                    f"{key!r} refers to the same values over and over: it would expand to more numbers than "
                    f"the file's {len(raw)} bytes can hold (a decompression bomb, not a trajectory)"
                )
    if not isinstance(data, dict) or "position" not in data or "yaw" not in data:
        keys = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"needs keys 'position' and 'yaw', has {keys}")
    try:
        pos = np.asarray(data["position"], dtype=np.float64)
        yaw = np.asarray(data["yaw"], dtype=np.float64)
    except (TypeError, ValueError) as err:  # a dict, complex numbers, ragged lists: not numbers in rows
        raise ValueError(f"'position' and 'yaw' must be arrays of numbers ({type(err).__name__}: {err})") from None
    if pos.ndim != 2 or pos.shape[1] < 2:
        raise ValueError(f"position has shape {pos.shape}, expected [T, 2]")
    if yaw.ndim == 2 and yaw.shape[1] == 1:
        yaw = yaw[:, 0]
    if yaw.ndim != 1:
        raise ValueError(f"yaw has shape {yaw.shape}, expected [T] or [T, 1]")
    return pos[:, :2], yaw


def _frame_images(folder: Path) -> dict[int, int]:
    """Frame index -> IMAGE_SUFFIXES index of the images ``<i>.<suffix>`` in a trajectory folder."""
    found: dict[int, int] = {}
    # scandir, not iterdir + is_file: the entry's type comes with the listing, where a stat per image costs
    # seconds over a data set of hundreds of thousands of frames (a symlink is still followed, as is_file does)
    with os.scandir(folder) as entries:
        for e in entries:
            stem, suffix = os.path.splitext(e.name)
            # the name is rebuilt from (i, suffix) when the image is read, so only names that round-trip count
            if suffix not in IMAGE_SUFFIXES or not stem.isdecimal() or str(int(stem)) != stem or not e.is_file():
                continue
            rank = IMAGE_SUFFIXES.index(suffix)
            i = int(stem)
            if rank < found.get(i, len(IMAGE_SUFFIXES)):
                found[i] = rank
    return found


def _natural_key(name: str) -> list[Any]:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def _subdirs(folders: list[Path]) -> list[Path]:
    out: list[Path] = []
    for folder in folders:
        try:
            # scandir's entry types come with the listing: a trajectory's thousands of images cost no stat each
            with os.scandir(folder) as entries:
                out.extend(Path(e.path) for e in entries if e.is_dir())
        except OSError:  # an unreadable folder holds no trajectory decode could read anyway
            continue
    return out


def _path_key(root: Path) -> Callable[[Path], list[list[Any]]]:
    return lambda p: [_natural_key(part) for part in p.relative_to(root).parts]


def trajectory_dirs(root: Path) -> list[Path]:
    """The trajectory folders of a recording: those holding ``traj_data.pkl`` at the shallowest depth
    that has any (the folder itself, its sub-folders, or deeper, as a folder of several processed data
    sets is laid out: ``datasets/recon/<traj>``), in natural order of their relative paths."""
    level = [root]
    for _depth in range(MAX_DEPTH + 1):
        found = [d for d in level if (d / TRAJ_FILE).is_file()]
        if found:
            return sorted(found, key=_path_key(root))
        level = _subdirs(level)
        if not level:
            break
    return []


def deeper_trajectory_dirs(root: Path, chosen: list[Path]) -> list[Path]:
    """Folders with ``traj_data.pkl`` below the depth :func:`trajectory_dirs` read, which it leaves out."""
    depth = len(chosen[0].relative_to(root).parts) if chosen else 0
    level = [root]
    for _ in range(depth):
        level = _subdirs(level)
    out: list[Path] = []
    for _ in range(depth, MAX_DEPTH):
        level = _subdirs(level)
        if not level:
            break
        out.extend(d for d in level if (d / TRAJ_FILE).is_file())
    return sorted(out, key=_path_key(root))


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
                f"{path}: no {TRAJ_FILE} in the folder or the {MAX_DEPTH} levels below it; a NoMaD processed recording is "
                f"<traj>/0.jpg..T.jpg + <traj>/{TRAJ_FILE}"
            )
        self.period_ns = int(round(1e9 / rate_hz))
        # key -> (trajectory folder index, image index, IMAGE_SUFFIXES index), 9 bytes per frame
        self._seg = array("i")
        self._idx = array("i")
        self._suffix = array("b")
        self._table = TopicTable()

    def known_topics(self) -> TopicTable:
        return self.topics()

    def topics(self) -> TopicTable:
        if not self._table.topics:
            self._table.add(TOPIC, "processed frames", len(self._seg) or None)
        return self._table

    def scan(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        deeper = deeper_trajectory_dirs(self.path, self.dirs)
        if deeper:
            # read at one depth only: reading these too would change the frames of folders decode already
            # read before (their cached frames would disagree), so they are named instead of silently left out
            parents = sorted({str(d.parent) for d in deeper})
            self.report.count("nested_trajectories_skipped", len(deeper))
            self.report.warn(
                f"{self.path}: {len(deeper)} trajectory folders ({TRAJ_FILE}) lie deeper than the {len(self.dirs)} read "
                f"(e.g. {deeper[0]}) and are not read; list {parents[0]}"
                f"{f' (and {len(parents) - 1} more)' if len(parents) > 1 else ''} as a recording of its own"
            )
        key = 0
        first = 0  # index of this trajectory's frame 0 in the recording's time line
        unreadable = 0
        missing_total = 0
        for seg, d in enumerate(self.dirs):
            try:
                pos, yaw = load_traj_data(d / TRAJ_FILE)
            except (OSError, ValueError) as err:
                unreadable += 1
                self.report.warn(f"{d / TRAJ_FILE}: {err}; trajectory {d.name} skipped")
                continue
            n = min(len(pos), len(yaw))
            if len(pos) != len(yaw):
                self.report.count("frames_truncated", max(len(pos), len(yaw)) - n)
                self.report.warn(
                    f"{d / TRAJ_FILE}: {len(pos)} positions but {len(yaw)} yaws; the first {n} frames are used"
                )
            files = _frame_images(d)
            missing = 0
            for i in range(n):
                suffix = files.get(i)
                if suffix is None:
                    missing += 1
                    continue
                self._seg.append(seg)
                self._idx.append(i)
                self._suffix.append(suffix)
                t = (first + i) * self.period_ns
                yield ImageStamp(TOPIC, key, t, seg, (float(pos[i, 0]), float(pos[i, 1]), float(yaw[i])))
                key += 1
            first += n
            if missing:
                missing_total += missing
                self.report.count("images_missing", missing)
                self.report.warn(
                    f"{d}: {missing} of {n} images (<i>.jpg) are missing; those frames are skipped and the "
                    f"trajectory is cut there"
                )
            extra = sum(1 for i in files if i >= n)
            if extra:
                self.report.count("images_beyond_poses", extra)
                self.report.warn(f"{d}: {extra} images have no pose in {TRAJ_FILE} and were ignored")
        if unreadable:
            self.report.count("trajectories_unreadable", unreadable)
        self._table = TopicTable()
        self._table.add(TOPIC, "processed frames", key)
        if key == 0:
            raise SourceError(
                f"{self.path}: no frame to read: {len(self.dirs)} trajectory folders, {unreadable} with an unreadable "
                f"{TRAJ_FILE}, {missing_total} poses without an image; each pose i needs an image <i>.jpg (or "
                f"{', '.join(IMAGE_SUFFIXES[1:])}) next to {TRAJ_FILE} (see the warnings)"
            )

    def read_images(self, topic: str, keys: Collection[int]) -> Iterator[tuple[int, ImagePayload]]:
        for key in sorted(keys):
            seg, i = self._seg[key], self._idx[key]
            path = self.dirs[seg] / f"{i}{IMAGE_SUFFIXES[self._suffix[key]]}"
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
