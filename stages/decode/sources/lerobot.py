"""LeRobot datasets (the v3.0 layout, and v2.0 / v2.1) as recordings.

A dataset folder holds ``meta/info.json`` (``codebase_version`` "v3.0",
``fps``, ``features`` with each feature's dtype, shape and names, the
``data_path`` / ``video_path`` templates), per-episode metadata in
``meta/episodes/chunk-*/file-*.parquet`` and the frames in
``data/chunk-*/file-*.parquet`` (one row per frame: ``episode_index``,
``frame_index``, ``timestamp`` in seconds from the episode's start, the
vector features, and image features as ``{bytes, path}`` structs). Video
features live in ``videos/<key>/chunk-*/file-*.mp4``, several episodes per
file; an episode starts at ``videos/<key>/from_timestamp`` of the episodes
table. Versions 2.0 and 2.1 keep one episode per file instead:
``data/chunk-*/episode_*.parquet`` (the same columns) and
``videos/chunk-*/<key>/episode_*.mp4``, each video starting at the episode's
first frame; their ``meta/episodes.jsonl`` is not needed to place frames.

Episodes are reader segments (never joined), so a dataset decodes into its
episodes as trajectories. The pose is three entries of a vector feature
(``decode.lerobot``). Frames get timestamps ``episode start + timestamp``,
episodes laid end to end one frame period apart, so the rate sampling works
as on any recording.

The frame table is read column by column (never the camera column in the
scan); the second pass streams the camera column batch by batch, or the
video frame by frame, for the kept frames only.
"""

from __future__ import annotations

import json
import math
import re
import string
from array import array
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from pipeline.errors import SourceError
from pipeline.stage import StageReport
from stages.decode.config import LeRobotDecodeConfig
from stages.decode.sources.base import (
    CorruptImage,
    EncodedImage,
    ImagePayload,
    ImageStamp,
    RawImage,
    RecordingFormat,
    RecordingReader,
    ScanEvent,
    TopicTable,
)

if TYPE_CHECKING:
    from stages.decode.config import DecodeConfig


INFO = Path("meta") / "info.json"
SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
CAMERA_DTYPES = ("image", "video")
_FRAME_COLUMNS = ("episode_index", "frame_index", "timestamp")
_EPISODES_GLOB = "meta/episodes/chunk-*/file-*.parquet"
_DATA_GLOB = "data/chunk-*/file-*.parquet"
# v2.x: one Parquet file and one video per episode, each video starting at the episode's first frame
_V2_DATA_GLOB = "data/chunk-*/episode_*.parquet"
_V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
_V2_CHUNKS_SIZE = 1000
_DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


# a template field's format spec: zero-padded widths as LeRobot writes them ({file_index:03d}); a spec such
# as {chunk_index:999999999} would pad to gigabytes, and {video_key.__class__} reaches Python internals
_TEMPLATE_SPEC = re.compile(r"0?[0-9]{0,2}d?")


def _fill_template(root: Path, field: str, template: Any, values: dict[str, Any]) -> Path:
    """The file a ``meta/info.json`` path template names, refused unless it stays inside the dataset."""
    where = f"{root / INFO}: field {field!r} {template!r}"
    if not isinstance(template, str):
        raise SourceError(f"{where} is not a string; it must be a path template relative to the dataset folder")
    try:
        parts = list(string.Formatter().parse(template))
    except ValueError as err:
        raise SourceError(f"{where} cannot be filled ({err})") from None
    for _text, name, spec, conversion in parts:
        if name is None:
            continue
        if name not in values or conversion is not None or not _TEMPLATE_SPEC.fullmatch(spec or ""):
            raise SourceError(
                f"{where} cannot be filled: field {{{name}{'!' + conversion if conversion else ''}"
                f"{':' + spec if spec else ''}}}; a template uses only {', '.join('{' + k + '}' for k in values)} "
                f"with a zero-padded width such as :03d"
            )
    rel = template.format(**values)
    # a downloaded dataset must not make decode read files elsewhere on the machine
    if Path(rel).is_absolute() or ".." in Path(rel).parts or "\0" in rel:
        raise SourceError(
            f"{where} names {rel!r}, outside the dataset folder; a template is a path relative to {root}"
        )
    return root / rel


def is_lerobot_dataset(path: Path) -> bool:
    return (path / INFO).is_file()


def _read_info(root: Path) -> dict[str, Any]:
    info_path = root / INFO
    if not info_path.is_file():
        raise SourceError(
            f"{info_path}: missing; a LeRobot dataset folder holds meta/info.json (codebase_version, fps, features)"
        )
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SourceError(f"{info_path}: not readable JSON ({err}); the dataset's metadata is damaged") from None
    except RecursionError:  # '[[[[...' nested past Python's stack: no real info.json is
        raise SourceError(f"{info_path}: JSON nested too deep to read; the dataset's metadata is damaged") from None
    if not isinstance(info, dict):
        raise SourceError(f"{info_path}: holds a {type(info).__name__}, not a JSON object")
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise SourceError(
            f"{info_path}: codebase_version {version!r}; decode reads LeRobot datasets of version "
            f"{', '.join(SUPPORTED_VERSIONS)} (convert older ones with lerobot's conversion scripts)"
        )
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise SourceError(f"{info_path}: field 'fps' is {fps!r}; it must be a positive number of frames per second")
    features = info.get("features")
    if not isinstance(features, dict) or not features:
        raise SourceError(f"{info_path}: field 'features' is missing or empty; it must map feature keys to their dtype")
    for key, feature in features.items():
        if not isinstance(feature, dict) or not isinstance(feature.get("dtype"), str):
            raise SourceError(f"{info_path}: features[{key!r}] has no 'dtype'")
    return info


def _feature_names(feature: dict[str, Any]) -> list[str] | None:
    """The names of a vector feature's entries (a list, or a dict of one list as older datasets write)."""
    names = feature.get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return names
    return None


def _pose_indices(info_path: Path, cfg: LeRobotDecodeConfig, feature: dict[str, Any]) -> list[int]:
    shape = feature.get("shape")
    width = int(shape[0]) if isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int) else None
    names = _feature_names(feature)
    out: list[int] = []
    for axis, entry in zip(("x", "y", "yaw"), cfg.pose):
        if isinstance(entry, int):
            if entry < 0 or (width is not None and entry >= width):
                raise SourceError(
                    f"{info_path}: decode.lerobot.pose gives {axis} as index {entry}, but feature "
                    f"{cfg.state_key!r} has shape {shape}"
                )
            out.append(entry)
            continue
        if names is None:
            raise SourceError(
                f"{info_path}: feature {cfg.state_key!r} has no 'names', so decode.lerobot.pose cannot name "
                f"{axis} {entry!r}; give indices instead, e.g. decode.lerobot.pose = [0, 1, 2]"
            )
        if entry not in names:
            raise SourceError(
                f"{info_path}: feature {cfg.state_key!r} has no entry named {entry!r} (for {axis}); its names are "
                f"{names}; set decode.lerobot.pose to three of them or to indices"
            )
        out.append(names.index(entry))
    return out


def _parquet_files(root: Path, pattern: str, what: str, version: str = "v3.0") -> list[Path]:
    files = sorted(root.glob(pattern))
    if not files:
        raise SourceError(f"{root}: no {pattern} ({what}); the folder is not a complete LeRobot {version} dataset")
    return files


def _v2_data_files(root: Path, version: str) -> list[Path]:
    files = sorted(root.glob(_V2_DATA_GLOB))
    if files:
        return files
    if any(root.glob(_DATA_GLOB)):
        # a v3.0 folder whose info.json was edited or mislabelled: reading it as v2 would find no frame
        raise SourceError(
            f"{root / INFO}: codebase_version {version!r}, but the frames are in {_DATA_GLOB} (the v3.0 layout), "
            f"not {_V2_DATA_GLOB}; fix codebase_version in meta/info.json"
        )
    return _parquet_files(root, _V2_DATA_GLOB, "the frame table, one file per episode", version)


def _read_table(path: Path, columns: list[str] | None, needed_by: str) -> Any:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(path)
    except (OSError, pa.ArrowException) as err:
        raise SourceError(f"{path}: not a readable Parquet file ({err}); the dataset file is damaged") from None
    if columns is not None:
        have = set(pf.schema_arrow.names)
        missing = [c for c in columns if c not in have]
        if missing:
            raise SourceError(
                f"{path}: no column {', '.join(repr(c) for c in missing)} ({needed_by}); its columns: "
                f"{', '.join(pf.schema_arrow.names)}"
            )
    try:
        return pf.read(columns=columns)
    except (OSError, pa.ArrowException) as err:
        raise SourceError(f"{path}: its data cannot be read ({err}); the dataset file is damaged") from None


class LeRobotReader(RecordingReader):
    format = "lerobot"
    presampled = True

    def __init__(self, path: Path, report: StageReport, cfg: LeRobotDecodeConfig) -> None:
        super().__init__(path, report)
        if not path.is_dir():
            raise SourceError(f"{path}: a LeRobot dataset is a folder (meta/info.json, data/, videos/)")
        self.info = _read_info(path)
        info_path = path / INFO
        features: dict[str, dict[str, Any]] = self.info["features"]
        self.fps = float(self.info["fps"])
        cameras = [k for k, f in features.items() if f["dtype"] in CAMERA_DTYPES]
        if cfg.camera_key is None:
            if len(cameras) != 1:
                raise SourceError(
                    f"{info_path}: {len(cameras)} camera features ({', '.join(cameras) or 'none'}); "
                    + ("set decode.lerobot.camera_key to the one to decode" if cameras else "decode needs an 'image' or 'video' feature")
                )
            self.camera = cameras[0]
        else:
            if cfg.camera_key not in features:
                raise SourceError(
                    f"{info_path}: no feature {cfg.camera_key!r} (decode.lerobot.camera_key); camera features: "
                    f"{', '.join(cameras) or 'none'}"
                )
            if features[cfg.camera_key]["dtype"] not in CAMERA_DTYPES:
                raise SourceError(
                    f"{info_path}: decode.lerobot.camera_key = {cfg.camera_key!r} is a {features[cfg.camera_key]['dtype']} "
                    f"feature, not a camera; camera features: {', '.join(cameras) or 'none'}"
                )
            self.camera = cfg.camera_key
        self.video = features[self.camera]["dtype"] == "video"
        state = features.get(cfg.state_key)
        if state is None:
            vectors = [k for k, f in features.items() if f["dtype"] not in CAMERA_DTYPES and f["dtype"] != "string"]
            raise SourceError(
                f"{info_path}: no feature {cfg.state_key!r} (decode.lerobot.state_key); features: {', '.join(vectors)}"
            )
        self.state_key = cfg.state_key
        self.pose_index = _pose_indices(info_path, cfg, state)
        self.version = str(self.info["codebase_version"])
        self.v2 = self.version.startswith("v2.")
        self.data_files = (
            _v2_data_files(path, self.version) if self.v2 else _parquet_files(path, _DATA_GLOB, "the frame table")
        )
        # key -> (data file, row in that file) for images in the table; (video file, frame number) for videos
        self._file = array("i")
        self._row = array("q")
        self._videos: list[Path] = []
        self._video_t = array("d")  # a video frame's time in its file (s), by self._row
        self._table = TopicTable()
        self._table.add(self.camera, f"lerobot {features[self.camera]['dtype']}")

    def known_topics(self) -> TopicTable:
        return self._table

    def topics(self) -> TopicTable:
        return self._table

    # ------------------------------------------------------------------ pass 1

    def _episode_videos(self) -> dict[int, tuple[int, float]]:
        """episode_index -> (video file number in self._videos, the episode's start in that file, s)."""
        prefix = f"videos/{self.camera}/"
        cols = ["episode_index", prefix + "chunk_index", prefix + "file_index", prefix + "from_timestamp"]
        template = self.info.get("video_path") or _DEFAULT_VIDEO_PATH
        files: dict[tuple[int, int], int] = {}
        out: dict[int, tuple[int, float]] = {}
        for meta in _parquet_files(self.path, _EPISODES_GLOB, "the episodes table, which places episodes in the videos"):
            t = _read_table(meta, cols, f"where episodes of video feature {self.camera!r} start").to_pydict()
            for ep, chunk, fidx, start in zip(*(t[c] for c in cols)):
                if not all(_finite(v) for v in (ep, chunk, fidx, start)):
                    raise SourceError(
                        f"{meta}: episode {ep} has no video position for {self.camera!r} (a null or NaN in {cols}); "
                        f"the episodes table is damaged"
                    )
                loc = (int(chunk), int(fidx))
                if loc not in files:
                    video = _fill_template(
                        self.path, "video_path", template,
                        {"video_key": self.camera, "chunk_index": loc[0], "file_index": loc[1]},
                    )  # fmt: skip
                    if not video.is_file():
                        raise SourceError(f"{video}: missing; {meta} places episode {ep} of {self.camera!r} in it")
                    files[loc] = len(self._videos)
                    self._videos.append(video)
                out[int(ep)] = (files[loc], float(start))
        return out

    def _v2_episode_video(self, ep: int) -> tuple[int, float]:
        """(video file number, start in it) of a v2.x episode: its own file, from its first frame."""
        template = self.info.get("video_path") or _V2_VIDEO_PATH
        chunks = self.info.get("chunks_size")
        chunks = chunks if isinstance(chunks, int) and not isinstance(chunks, bool) and chunks > 0 else _V2_CHUNKS_SIZE
        video = _fill_template(
            self.path, "video_path", template,
            {"video_key": self.camera, "episode_chunk": ep // chunks, "episode_index": ep},
        )  # fmt: skip
        if not video.is_file():
            raise SourceError(
                f"{video}: missing; it holds episode {ep} of {self.camera!r} (video_path in {self.path / INFO})"
            )
        self._videos.append(video)
        return len(self._videos) - 1, 0.0

    def _check_time_unit(self, ep: np.ndarray, ts: np.ndarray) -> None:
        """Refuse a ``timestamp`` column that is not in seconds: frames 1000x too far apart are each kept by
        the rate sampling (no resampling at all), and nanoseconds overflow into frames without a time.
        ``ep`` and ``ts`` are the frames' episodes and times in (episode, frame) order."""
        same = ep[1:] == ep[:-1]
        if not same.any():
            return  # one frame per episode: nothing to compare
        step = float(np.median(np.diff(ts)[same]))
        where = f"{self.path}: column 'timestamp' of {', '.join(p.name for p in self.data_files)}"
        if step <= 0:
            raise SourceError(
                f"{where} does not advance within an episode (median step {step:g}); LeRobot's timestamp is the "
                f"frame's time in seconds from its episode's start (frame_index / fps)"
            )
        ratio = step * self.fps
        for unit, scale in (("nanoseconds", 1e9), ("microseconds", 1e6), ("milliseconds", 1e3)):
            if scale / 3 <= ratio <= scale * 3:
                raise SourceError(
                    f"{where} steps by {step:g} per frame at fps {self.fps:g} (meta/info.json): {unit}, not "
                    f"seconds; LeRobot's timestamp is seconds from the episode's start: divide the column by "
                    f"{scale:g} (or fix 'fps' in meta/info.json if that is what is wrong)"
                )

    def _frame_columns(self, data: Path) -> _Frames:
        """One data file's placed frames with a usable pose, as arrays (a few dozen bytes a frame: a dataset
        of millions of frames must not become millions of Python objects); counts what it leaves out."""
        import pyarrow as pa
        import pyarrow.compute as pc

        t = _read_table(data, [*_FRAME_COLUMNS, self.state_key], "a LeRobot frame table has them")
        try:
            ep, fr, ts = (pc.cast(t.column(c), "float64").to_numpy(zero_copy_only=False) for c in _FRAME_COLUMNS)
        except (pa.ArrowException, ValueError) as err:
            raise SourceError(
                f"{data}: the columns {', '.join(_FRAME_COLUMNS)} must be numbers ({err}); the frame table is damaged"
            ) from None
        # a null (NaN here) or infinite index or time cannot place its frame: skipped and counted, not a crash
        placed = np.isfinite(ep) & np.isfinite(fr) & np.isfinite(ts)
        pose, has_pose = _state_poses(t.column(self.state_key), self.pose_index)
        del t
        keep = np.flatnonzero(placed & has_pose)
        for name, v in (("episode_index", ep), ("frame_index", fr)):
            if keep.size and float(np.abs(v[keep]).max()) >= 2.0**63:
                raise SourceError(f"{data}: column {name!r} holds values beyond 2**63; the frame table is damaged")
        return _Frames(
            np.trunc(ep[keep]).astype(np.int64),  # int(), as the episode ids and the order of frames are integers
            np.trunc(fr[keep]).astype(np.int64),
            ts[keep],
            keep.astype(np.int64),
            pose[keep],
            int(np.count_nonzero(~placed)),
            int(np.count_nonzero(placed & ~has_pose)),
        )

    def scan(self, image_topics: Collection[str] | None, pose_topics: Collection[str] | None) -> Iterator[ScanEvent]:
        videos = self._episode_videos() if self.video and not self.v2 else {}
        pieces: dict[str, list[np.ndarray]] = {name: [] for name in ("ep", "fr", "ts", "row", "pose", "file_no")}
        bad_state = 0
        no_time: dict[Path, int] = {}
        for file_no, data in enumerate(self.data_files):
            part = self._frame_columns(data)
            if part.unplaced:
                no_time[data] = part.unplaced
            bad_state += part.bad_state
            for name in ("ep", "fr", "ts", "row", "pose"):
                pieces[name].append(getattr(part, name))
            pieces["file_no"].append(np.full(len(part.ep), file_no, dtype=np.int64))
            del part
        n_rows = sum(len(e) for e in pieces["ep"])
        if bad_state:
            self.report.count("frames_without_state", bad_state)
            self.report.warn(
                f"{self.path.name}: {bad_state} frames have no {self.state_key!r} entries {self.pose_index}; they are skipped"
            )
        for data, n in no_time.items():
            self.report.count("frames_without_time", n)
            self.report.warn(
                f"{data}: {n} frames have a null or non-finite {'/'.join(_FRAME_COLUMNS)}; they are skipped"
            )
        if not n_rows and (bad_state or no_time):
            raise SourceError(
                f"{self.path}: none of the {bad_state + sum(no_time.values())} frames of "
                f"{', '.join(p.name for p in self.data_files)} can be used: "
                + (f"{bad_state} have no numeric {self.state_key!r} entries {self.pose_index} "
                   f"(decode.lerobot.state_key / pose)" if bad_state else "")
                + ("; " if bad_state and no_time else "")
                + (f"{sum(no_time.values())} have no {'/'.join(_FRAME_COLUMNS)}" if no_time else "")
            )
        if not n_rows:
            raise SourceError(f"{self.path}: the frame table ({', '.join(p.name for p in self.data_files)}) has no rows")
        # one column at a time, each file's piece let go once joined, so at most one column is held twice
        columns = {name: np.concatenate(pieces.pop(name)) for name in list(pieces)}
        # by episode, then frame; stable, so equal (episode, frame) pairs keep the files' order
        order = np.argsort(columns["fr"], kind="stable")
        order = order[np.argsort(columns["ep"][order], kind="stable")]
        for name in columns:
            columns[name] = columns[name][order]
        del order
        ep, ts, row, file_no, pose = (columns.pop(name) for name in ("ep", "ts", "row", "file_no", "pose"))
        del columns
        self._check_time_unit(ep, ts)
        period = 1.0 / self.fps
        start = 0.0
        end = 0.0
        key = 0
        bounds = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1], True])
        for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
            ep_i = int(ep[a])
            if a:
                start = end + period
            seg_ts = ts[a:b]
            t_s = start + (seg_ts - seg_ts[0])
            end = max(end, float(t_s.max()))
            if self.video:
                if self.v2 and ep_i not in videos:
                    videos[ep_i] = self._v2_episode_video(ep_i)
                if ep_i not in videos:
                    raise SourceError(f"{self.path}: episode {ep_i} is not in meta/episodes, so its video frames cannot be found")
                vfile, vstart = videos[ep_i]
                self._file.frombytes(np.full(b - a, vfile, dtype=np.intc).tobytes())
                self._row.frombytes(np.arange(len(self._video_t), len(self._video_t) + b - a, dtype=np.int64).tobytes())
                self._video_t.frombytes((vstart + seg_ts).astype(np.float64).tobytes())  # seconds into the file
            else:
                self._file.frombytes(file_no[a:b].astype(np.intc).tobytes())
                self._row.frombytes(row[a:b].tobytes())
            t_ns = np.round(t_s * 1e9).astype(np.int64).tolist()
            for t, p in zip(t_ns, pose[a:b].tolist()):
                yield ImageStamp(self.camera, key, t, ep_i, (p[0], p[1], p[2]))
                key += 1
        self.report.info["lerobot_episodes"] = len(bounds) - 1
        self._table = TopicTable()
        self._table.add(self.camera, f"lerobot {'video' if self.video else 'image'}", key)

    # ------------------------------------------------------------------ pass 2

    def read_images(self, topic: str, keys: Collection[int]) -> Iterator[tuple[int, ImagePayload]]:
        wanted: dict[int, dict[int, int]] = {}  # file -> row (or video frame) -> key
        for k in keys:
            wanted.setdefault(self._file[k], {})[self._row[k]] = k
        # files in the order of the first frame each holds: the stage buffers what arrives ahead of its turn, and
        # a dataset whose later episodes sit in its first file (datasets merged in another order) would have it
        # hold most of the recording's images
        for file_no in sorted(wanted, key=lambda f: (min(wanted[f].values()), f)):
            if self.video:
                yield from self._video_frames(self._videos[file_no], [(self._video_t[i], k) for i, k in wanted[file_no].items()])
            else:
                yield from self._table_images(self.data_files[file_no], wanted[file_no])

    def _table_images(self, data: Path, rows: dict[int, int]) -> Iterator[tuple[int, ImagePayload]]:
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            batches = pq.ParquetFile(data).iter_batches(columns=[self.camera], batch_size=256)
            offset = 0
            for batch in batches:
                hits = [r for r in range(offset, offset + batch.num_rows) if r in rows]
                if hits:
                    column = batch.column(0)
                    for r in hits:
                        yield rows[r], self._image_cell(data, r, column[r - offset].as_py())
                offset += batch.num_rows
        except (OSError, pa.ArrowException) as err:
            raise SourceError(f"{data}: column {self.camera!r} cannot be read ({err}); the dataset file is damaged") from None

    def _image_cell(self, data: Path, row: int, cell: Any) -> ImagePayload:
        """An HF ``Image`` cell: ``{bytes, path}``, the bytes inline or a file relative to the dataset."""
        if isinstance(cell, (bytes, bytearray)):
            return EncodedImage(bytes(cell), "")
        if not isinstance(cell, dict):
            return CorruptImage(f"{data} row {row}: {self.camera!r} is {type(cell).__name__}, not an image {{bytes, path}}")
        if cell.get("bytes"):
            return EncodedImage(cell["bytes"], "")
        rel = cell.get("path")
        if rel:
            file = (self.path / rel).resolve()
            if not file.is_relative_to(self.path.resolve()):
                return CorruptImage(f"{data} row {row}: image path {rel!r} points outside the dataset")
            try:
                return EncodedImage(file.read_bytes(), "")
            except OSError as err:
                return CorruptImage(f"{data} row {row}: image file {file} cannot be read ({err.strerror})")
        return CorruptImage(f"{data} row {row}: {self.camera!r} has neither bytes nor a path")

    def _video_fps(self, video: Path, cap: Any) -> float:
        """The frame rate the video was encoded at (frames are placed by it, as LeRobot places them by their
        time); the dataset's fps where the container does not say, with a counted warning where they differ."""
        import cv2

        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if not math.isfinite(fps) or fps <= 0:
            return self.fps
        if abs(fps / self.fps - 1.0) > 0.01:
            self.report.count("video_fps_mismatches", 1)
            self.report.warn(
                f"{video}: encoded at {fps:g} fps, but meta/info.json says fps {self.fps:g}; frames are taken at "
                f"the table's timestamps by the video's own rate"
            )
            return fps
        return self.fps

    def _video_frames(self, video: Path, times: list[tuple[float, int]]) -> Iterator[tuple[int, ImagePayload]]:
        import cv2

        cap = cv2.VideoCapture(str(video))
        if not cap.isOpened():
            raise SourceError(f"{video}: opencv cannot open the video; the file is damaged or its codec is not built in")
        try:
            fps = self._video_fps(video, cap)
            frames: dict[int, list[int]] = {}
            for t_s, k in times:
                frames.setdefault(int(round(t_s * fps)), []).append(k)
            todo = sorted(frames)
            pos = 0
            for n in todo:
                # sequential grabs, never seeks: seeking in inter-coded streams lands on key frames only
                while pos < n and cap.grab():
                    pos += 1
                ok, img = cap.read() if pos == n else (False, None)
                if (not ok or img is None) and pos == 0:
                    raise SourceError(_no_frame_decodes(video, cap))
                if not ok or img is None:
                    # one reason for all of them (one warning, not one per frame): the video is shorter than the table
                    lost = CorruptImage(f"{video}: the video ends at frame {pos}, before frames the table places in it")
                    for k in frames[n]:
                        yield k, lost
                    continue
                pos += 1
                img = np.ascontiguousarray(img)
                h, w = img.shape[:2]
                raw = RawImage(w, h, "bgr8", w * 3, False, img.tobytes())
                for k in frames[n]:
                    yield k, raw
        finally:
            cap.release()


class _Frames(NamedTuple):
    """The frames of one data file that have a time and a pose, in the file's order."""

    ep: np.ndarray  # int64
    fr: np.ndarray  # int64
    ts: np.ndarray  # float64, s from the episode's start
    row: np.ndarray  # int64, row in the file
    pose: np.ndarray  # float64 [n, 3]
    unplaced: int  # rows without a finite episode, frame or time
    bad_state: int  # placed rows whose state has no number at one of the pose entries


def _state_poses(column: Any, index: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(poses [n, 3] float64, mask of rows that have one) from a state column: the entries ``index`` of each
    row's vector. Lists of numbers are read as arrays; any other type goes row by row, where a cell that is
    null, text, too short or holds a null at one of the entries has no pose."""
    import pyarrow as pa
    import pyarrow.compute as pc

    n = len(column)
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if pa.types.is_fixed_size_list(arr.type):
        arr = arr.cast(pa.list_(arr.type.value_type))
    numeric = (pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type)) and (
        pa.types.is_integer(arr.type.value_type) or pa.types.is_float32(arr.type.value_type) or pa.types.is_float64(arr.type.value_type)
    )
    if not numeric:
        return _state_poses_by_row(arr.to_pylist(), index)
    offsets = arr.offsets.to_numpy(zero_copy_only=False).astype(np.int64)
    values = arr.values
    valid_values = ~np.asarray(values.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    # numpy's conversion, not Arrow's cast: an integer above 2**53 rounds to the nearest float as float() does
    numbers = np.asarray(pc.fill_null(values, 0).to_numpy(zero_copy_only=False)).astype(np.float64)
    lengths = offsets[1:] - offsets[:-1]
    has = ~np.asarray(arr.is_null().to_numpy(zero_copy_only=False), dtype=bool) & (lengths > max(index))
    pose = np.full((n, 3), np.nan)
    rows = np.flatnonzero(has)
    for axis, i in enumerate(index):
        at = offsets[rows] + i
        ok = valid_values[at]
        pose[rows, axis] = numbers[at]
        has[rows[~ok]] = False
    return pose, has


def _state_poses_by_row(state: list[Any], index: list[int]) -> tuple[np.ndarray, np.ndarray]:
    pose = np.full((len(state), 3), np.nan)
    has = np.zeros(len(state), dtype=bool)
    for r, vec in enumerate(state):
        try:
            if isinstance(vec, (str, bytes)):  # its characters would index as entries: "123"[0] is 1.0
                raise TypeError("a string, not a vector")
            pose[r] = tuple(float(vec[i]) for i in index)
        except (TypeError, IndexError, ValueError):
            continue
        has[r] = True
    return pose, has


def _no_frame_decodes(video: Path, cap: Any) -> str:
    """Why a video that opens gives not one frame: most often a codec this opencv build lacks (LeRobot
    writes AV1 by default, which needs an FFmpeg built with dav1d or libaom), else a damaged stream."""
    import cv2

    code = int(cap.get(cv2.CAP_PROP_FOURCC))
    fourcc = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)).strip("\0 ") if code > 0 else "unknown"
    return (
        f"{video}: opencv opens the video (codec {fourcc!r}) but decodes no frame from it: this opencv build "
        "cannot decode that codec, or the stream is damaged. Re-encode it to H.264 (ffmpeg -i IN -c:v libx264 "
        "-pix_fmt yuv420p OUT) or MPEG-4 Part 2 (-c:v mpeg4 -q:v 2), or install an opencv whose FFmpeg decodes it"
    )


def _finite(v: Any) -> bool:
    """A cell that is a finite number (not a null, NaN or a string)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _open(path: Path, config: DecodeConfig, report: StageReport) -> LeRobotReader:
    return LeRobotReader(path, report, config.lerobot)


FORMAT = RecordingFormat(
    "LeRobot dataset folders", _open, lambda path, head: head is None and is_lerobot_dataset(path),
    folder=f"a LeRobot dataset ({INFO})",
)  # fmt: skip
