"""The ``decode`` stage: one recording -> rows of the frames artifact.

Two passes over the recording (see :mod:`stages.decode.sources.base`):

1. scan: image timestamps and decoded poses only (poses are small; image
   timestamps cost 8 bytes each);
2. plan: poses into the base frame (:mod:`stages.decode.pose_frames`, the
   extrinsic from the config or :mod:`stages.decode.tf_static`), the
   plausibility check (:mod:`stages.decode.motion_check`), then
   (:mod:`stages.decode.sampling`) rate sampling, pose pairing, trajectory
   cuts, segments and the train/test split, all from timestamps; a plan
   with no frame is an error that names the reason and the setting;
3. read the kept images only, crop/resize/encode them
   (:mod:`stages.decode.imaging`) and stream record batches of
   :attr:`DecodeStage.BATCH_ROWS` rows.

Memory is one chunk/message of the recording plus a batch of output rows
(plus a reorder buffer of output rows when the file stores images out of
time order), whatever the recording's length.

A kept image that turns out to be corrupt is skipped and counted, and the
trajectory is cut there (consumers assume consecutive frames are one
sampling period apart); the pieces keep the trajectory's split.
"""

from __future__ import annotations

from array import array
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.errors import ConfigError, SourceError
from pipeline.stage import Stage, StageContext, StageReport
from schemas.frames import FRAMES
from stages.decode.config import DecodeConfig
from stages.decode.messages import CorruptImageError, OversizedImageError, UnsupportedEncodingError, wrap_angle
from stages.decode.motion_check import check_motion
from stages.decode.sampling import FramePlan, Images, Poses, clean_images, clean_poses, clock_jump, plan_frames
from stages.decode.sources.base import (
    IMAGE_TYPES,
    POSE_TYPES,
    ImageStamp,
    RecordingReader,
    TopicTable,
)
from stages.decode.split import ratio_fraction

# the readers, cv2, numpy and pyarrow are imported only when the stage runs: planning imports this module
if TYPE_CHECKING:
    import numpy as np
    import pyarrow as pa
    from stages.decode.imaging import ProcessedImage

_NO_TIME = -1
_MISSING = "(not found in the second read)"
_MAX_REASONS = 5


class DecodeStage(Stage[DecodeConfig]):
    name = "decode"
    # 2: the train/test split is seeded by the recording's content, not its file digest
    # 3: poses through decode.pose_frame; long trajectories cut into segments before the split
    # 4: a missing image of a processed folder, and frames dropped for want of a pose, cut the trajectory;
    #    clock resets and upside-down (w-first) quaternions are refused; pose jumps cut the trajectory
    # 5: clock resets seen in ROS 1 / ROS 2 bags' recorded order; LeRobot timestamps checked for their unit and
    #    video frames placed by the video's own fps; poses in cm or mm are implausible motion. A recording that
    #    decoded soundly before gives the same rows: the bump rebuilds the entries of those that did not
    version = "5"
    config_model = DecodeConfig
    inputs = ()
    output = FRAMES

    BATCH_ROWS = 256

    #: a scene that keeps less than this share of its sampled frames is named on the summary line
    MOSTLY_LOST = 0.5

    @classmethod
    def scene_summary(cls, reports: list[dict[str, Any]]) -> str | None:
        counters = [r.get("counters", {}) for r in reports]
        sampled = sum(c.get("frames_sampled", 0) for c in counters)
        written = sum(c.get("frames_written", 0) for c in counters)
        if not sampled or written >= cls.MOSTLY_LOST * sampled:
            return None
        drops = {
            name: sum(c.get(name, 0) for c in counters)
            for name in (
                "stationary_frames_dropped", "short_trajectory_frames_dropped", "images_without_pose", "corrupt_images",
                "images_missing",  # images_too_large is part of corrupt_images
            )
        }
        worst = ", ".join(f"{n} {name}" for name, n in sorted(drops.items(), key=lambda kv: -kv[1]) if n) or "no single cause counted"
        return (
            f"kept {written} of {sampled} sampled frames ({100 * written / sampled:.0f} %): {worst}; "
            f"see the entries' warnings (`hyperdcm-pipe cache show KEY`)"
        )

    def run(self, ctx: StageContext[DecodeConfig]) -> Iterator[pa.RecordBatch]:
        from stages.decode.sources import open_reader

        cfg = ctx.config
        if ctx.source is None:
            raise SourceError("decode reads a recording, but no source file was given to it")
        path = Path(ctx.source.path)
        recording = ctx.source.digest[:16]
        report = ctx.report
        with open_reader(path, cfg, report) as reader:
            report.info["format"] = reader.format
            platform = reader.platform()
            if platform is not None:  # lets the offline captioner name simulator objects, and only those
                report.info["platform"] = platform
            image_topic, pose_topic = _early_topics(reader, cfg, path)
            images, poses = _scan(reader, image_topic, pose_topic, report)
            if image_topic is None:
                image_topic, pose_topic = resolve_topics(reader.topics(), cfg, path, reader.presampled, reader)
            plan = _plan(reader, cfg, path, image_topic, pose_topic, images, poses, report)
            yield from _emit(reader, cfg, path, recording, image_topic, plan, ctx)


# ---------------------------------------------------------------------------
# topics


def _list(infos: list) -> str:  # type: ignore[type-arg]
    return ", ".join(f"{t.topic} ({t.msgtype}" + (f", {t.count} messages)" if t.count is not None else ")") for t in infos)


def _early_topics(reader: RecordingReader, cfg: DecodeConfig, path: Path) -> tuple[str | None, str | None]:
    table = reader.known_topics()
    if table is None:
        return None, None
    return resolve_topics(table, cfg, path, reader.presampled, reader)


def resolve_topics(
    table: TopicTable, cfg: DecodeConfig, path: Path, presampled: bool, reader: RecordingReader | None = None
) -> tuple[str, str | None]:
    """(image topic, pose topic) from the config or by detection; errors list what exists."""
    if presampled:
        topics = list(table.topics)
        if not topics:
            raise SourceError(f"{path}: the recording contains no frames")
        return topics[0], None
    if not table.topics:
        raise SourceError(f"{path}: the recording contains no messages (no topics at all)")
    image = _pick(table, cfg.image_topic, IMAGE_TYPES, "image", path)
    pose = _pick(table, cfg.pose_topic, POSE_TYPES, "pose", path)
    error = getattr(reader, "channel_error", None)
    if error is not None:
        for topic in (image, pose):
            msg = error(topic)
            if msg:
                raise SourceError(f"{path}: {msg}")
    return image, pose


def _pick(table: TopicTable, wanted: str | None, types: tuple[str, ...], what: str, path: Path) -> str:
    key = f"decode.{what}_topic"
    candidates = table.of_types(types)
    if wanted is not None:
        info = table.topics.get(wanted)
        if info is None:
            hint = f"set {key} to one of: {_list(candidates)}" if candidates else f"no topic has a {what} type ({', '.join(types)})"
            raise SourceError(
                f"{path}: {what} topic {wanted!r} is not in the recording; topics in it: {table.describe()}; {hint}"
            )
        if info.msgtype not in types:
            raise ConfigError(
                f"{path}: {key} = {wanted!r} is a {info.msgtype} topic, not a {what} topic "
                f"(decode reads {', '.join(types)})"
                + (f"; {what} topics in the recording: {_list(candidates)}" if candidates else "")
            )
        return wanted
    if not candidates:
        raise SourceError(
            f"{path}: no {what} topic in the recording; decode reads {what}s from {', '.join(types)} "
            f"messages, and the recording has: {table.describe()}" + _tf_hint(table, what)
        )
    if len(candidates) > 1:
        raise ConfigError(
            f"{path}: {len(candidates)} {what} topics: {_list(candidates)}; set {key} to the one to decode"
        )
    return candidates[0].topic


def _tf_hint(table: TopicTable, what: str) -> str:
    # many robots publish odometry only as the odom -> base_link transform; say so rather than leave users guessing
    if what != "pose" or not table.of_types(("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")):
        return ""
    return (
        "; decode does not read poses from /tf: record the odometry or localisation topic itself "
        "(nav_msgs/Odometry or PoseStamped, e.g. /odom) alongside the camera"
    )


# ---------------------------------------------------------------------------
# pass 1


class _ImageColumns:
    __slots__ = ("key", "t", "segment", "pose")

    def __init__(self, with_pose: bool) -> None:
        self.key = array("q")
        self.t = array("q")
        self.segment = array("q")
        self.pose = array("d") if with_pose else None


class _PoseColumns:
    __slots__ = ("t", "pose")

    def __init__(self) -> None:
        self.t = array("q")
        self.pose = array("d")  # x, y, z, qx, qy, qz, qw per pose, as recorded

    def poses(self) -> np.ndarray:
        import numpy as np

        return np.frombuffer(self.pose, dtype=np.float64).reshape(-1, 7)


def _time(t: int | None) -> int:
    return t if t is not None and 0 <= t < 2**63 else _NO_TIME


def _scan(
    reader: RecordingReader, image_topic: str | None, pose_topic: str | None, report: StageReport
) -> tuple[dict[str, _ImageColumns], dict[str, _PoseColumns]]:
    images: dict[str, _ImageColumns] = {}
    poses: dict[str, _PoseColumns] = {}
    nan = float("nan")
    image_filter = None if image_topic is None else [image_topic]
    pose_filter = None if image_topic is None or pose_topic is None else [pose_topic]
    for ev in reader.scan(image_filter, pose_filter):
        if isinstance(ev, ImageStamp):
            cols = images.get(ev.topic)
            if cols is None:
                cols = images[ev.topic] = _ImageColumns(reader.presampled)
            cols.key.append(ev.key)
            cols.t.append(_time(ev.t_ns))
            cols.segment.append(ev.segment)
            if cols.pose is not None:
                cols.pose.extend(ev.pose if ev.pose is not None else (nan, nan, nan))
        else:
            pc = poses.get(ev.topic)
            if pc is None:
                pc = poses[ev.topic] = _PoseColumns()
            pc.t.append(_time(ev.t_ns))
            pc.pose.extend(ev[2:])
    return images, poses


# ---------------------------------------------------------------------------
# planning


def _plan(
    reader: RecordingReader,
    cfg: DecodeConfig,
    path: Path,
    image_topic: str,
    pose_topic: str | None,
    images: dict[str, _ImageColumns],
    poses: dict[str, _PoseColumns],
    report: StageReport,
) -> FramePlan:
    import numpy as np

    from stages.decode.pose_frames import to_base_frame

    info = report.info
    info["image_topic"] = image_topic
    table = reader.topics()
    if image_topic in table.topics:
        info["image_type"] = table.topics[image_topic].msgtype
    cols = images.get(image_topic)
    if cols is None or len(cols.key) == 0:
        if reader.presampled:
            raise SourceError(f"{path}: the recording contains no frames")
        raise SourceError(f"{path}: image topic {image_topic} has no readable messages; topics: {table.describe()}")
    report.count("images_read", len(cols.key))
    if not reader.presampled:  # their times are frame indices, never reset
        _refuse_clock_jump(cfg, path, image_topic, _recorded_order(reader, image_topic, cols.t), "images")
    img = clean_images(
        np.frombuffer(cols.key, dtype=np.int64),
        np.frombuffer(cols.t, dtype=np.int64),
        np.frombuffer(cols.segment, dtype=np.int64),
        None if cols.pose is None else np.frombuffer(cols.pose, dtype=np.float64).reshape(-1, 3),
        report,
        what=f"images on {image_topic}",
    )
    if len(img) == 0:
        raise SourceError(f"{path}: none of the {len(cols.key)} images on {image_topic} has a usable timestamp or pose")
    pose_data = None
    if not reader.presampled:
        assert pose_topic is not None
        info["pose_topic"] = pose_topic
        if pose_topic in table.topics:
            info["pose_type"] = table.topics[pose_topic].msgtype
        pc = poses.get(pose_topic)
        if pc is None or len(pc.t) == 0:
            raise SourceError(
                f"{path}: pose topic {pose_topic} has no readable messages; topics: {table.describe()}"
            )
        report.count("poses_read", len(pc.t))
        _refuse_clock_jump(cfg, path, pose_topic, _recorded_order(reader, pose_topic, pc.t), "poses")
        raw = pc.poses()
        base = to_base_frame(raw[:, :3], raw[:, 3:], cfg.pose_frame, _extrinsic(cfg, path, pose_topic, report))
        info["pose_frame"] = cfg.pose_frame
        pose_data = clean_poses(
            np.frombuffer(pc.t, dtype=np.int64),
            base[:, 0],
            base[:, 1],
            base[:, 3],
            report,
            what=f"poses on {pose_topic}",
            z=base[:, 2],
            up=base[:, 4],
        )
        if len(pose_data) == 0:
            raise SourceError(
                f"{path}: none of the {len(pc.t)} poses on {pose_topic} is usable (each has a NaN position, a NaN or "
                f"zero quaternion, or no timestamp; see the warnings)"
            )
    _check_motion(cfg, path, img, pose_data, report)
    pairing = _pairing(cfg, pose_data, info)
    motion = cfg.motion_split_for(reader.format)
    plan = plan_frames(
        img,
        pose_data,
        rate_hz=cfg.rate_hz,
        pose_pairing=pairing,
        max_pose_gap_s=cfg.max_pose_gap_s,
        yaw_offset=cfg.yaw_offset,
        motion_split=motion,
        stop_speed_mps=cfg.stop_speed_mps,
        max_frame_gap_s=cfg.max_frame_gap_s,
        min_trajectory_frames=cfg.min_trajectory_frames,
        split_train_ratio=cfg.split_train_ratio,
        split_seed=cfg.split_seed,
        segment_frames=cfg.segment_frames,
        min_segment_frames=cfg.min_segment_frames,
        pose_jump_m=cfg.pose_jump_m,
        pose_jump_factor=cfg.pose_jump_factor,
        report=report,
    )
    sampled = report.counters.get("frames_sampled", 0)
    no_pose = report.counters.get("images_without_pose", 0)
    if pose_data is not None and sampled and no_pose == sampled:
        med = float(np.median(np.diff(pose_data.t_ns))) / 1e9 if len(pose_data) > 1 else float("nan")
        raise SourceError(
            f"{path}: none of the {sampled} sampled images on {image_topic} has a pose on {pose_topic} within "
            f"max_pose_gap_s={cfg.max_pose_gap_s} s (images at {int(img.t_ns[0])}..{int(img.t_ns[-1])} ns, poses at "
            f"{int(pose_data.t_ns[0])}..{int(pose_data.t_ns[-1])} ns, median pose interval {med:.3f} s); raise "
            f"decode.max_pose_gap_s, or check decode.pose_topic / decode.timestamp_source"
        )
    if no_pose:
        report.warn(
            f"{path.name}: {no_pose} of {sampled} sampled images have no pose within max_pose_gap_s="
            f"{cfg.max_pose_gap_s} s and were dropped"
        )
    if len(plan) == 0:
        raise SourceError(f"{path}: 0 usable frames: {_why_empty(cfg, report, motion)}")
    n_train = int(np.count_nonzero(plan.train))
    if 0.0 < cfg.split_train_ratio < 1.0 and n_train in (0, plan.n_trajectories):
        only = "train" if n_train else "test"
        report.count("recordings_in_one_split", 1)
        report.warn(
            f"{path.name}: all {plan.n_trajectories} trajectories ({len(plan)} frames) went to {only}: too few frames "
            f"to cut into segments of min_segment_frames={cfg.min_segment_frames} for both splits "
            f"(lower decode.min_segment_frames or set decode.segment_frames)"
        )
    frac = ratio_fraction(cfg.split_train_ratio)
    info["split_scheme"] = (
        f"{frac.numerator} of every {frac.denominator} trajectories train (seeded by split_seed={cfg.split_seed} "
        f"and the recording's frame timestamps)"
    )
    info["trajectory_split"] = "motion" if motion else "gaps only"
    return plan


def _recorded_order(reader: RecordingReader, topic: str, scanned: array) -> np.ndarray:
    """The topic's scanned times in the order they were recorded (readers that yield them in another order,
    rosbags' sorted by log time, say what the recorded order was)."""
    import numpy as np

    t = np.frombuffer(scanned, dtype=np.int64)
    rank = reader.recorded_order(topic)
    if rank is None or len(rank) != len(t):
        return t
    return t[np.argsort(rank, kind="stable")]


def _refuse_clock_jump(cfg: DecodeConfig, path: Path, topic: str, t_ns: np.ndarray, what: str) -> None:
    found = clock_jump(t_ns)
    if found is None:
        return
    at, back = found
    other = "header" if cfg.timestamp_source == "log" else "log"
    clock = "log times" if cfg.timestamp_source == "log" else "header stamps"
    raise SourceError(
        f"{path}: the {clock} of the {what} on {topic} jump back by {back / 1e9:.3f} s at message {at} of the topic (to "
        f"{int(t_ns[at])} ns): the clock was reset (a restarted simulation, a bag replayed in a loop with sim time, "
        f"a system clock set back), so two stretches of the recording share the same times and their images and "
        f"poses cannot be paired; cut the recording at the jump into two files, or try "
        f"decode.timestamp_source = \"{other}\" if that clock did not jump"
    )


def _extrinsic(cfg: DecodeConfig, path: Path, pose_topic: str, report: StageReport) -> np.ndarray | None:
    """The sensor's 4x4 pose in the base frame for pose_frame = 'extrinsic' (config, else /tf_static)."""
    import numpy as np

    if cfg.pose_frame != "extrinsic":
        return None
    if cfg.extrinsic is not None:
        report.info["extrinsic_source"] = "decode.extrinsic"
        return np.asarray(cfg.extrinsic, dtype=np.float64)
    from stages.decode.tf_static import sensor_in_base

    found = sensor_in_base(path, pose_topic, cfg.base_frame, cfg.pose_child_frame)
    report.info["extrinsic_source"] = "/tf_static"
    report.info["extrinsic"] = found.round(9).tolist()
    return found


def _check_motion(cfg: DecodeConfig, path: Path, img: Images, poses: Poses | None, report: StageReport) -> None:
    if cfg.motion_check == "off":
        return
    if poses is not None:
        finding = check_motion(
            poses.t_ns, poses.x, poses.y, wrap_angle(poses.yaw + cfg.yaw_offset), poses.z, cfg.stop_speed_mps, True,
            up=poses.up,
        )
    else:
        assert img.pose is not None
        p = img.pose
        finding = check_motion(img.t_ns, p[:, 0], p[:, 1], wrap_angle(p[:, 2] + cfg.yaw_offset), None, cfg.stop_speed_mps, False)
    if finding is None:
        return
    if cfg.motion_check == "error":
        raise SourceError(f"{path}: implausible motion: {finding.message}")
    report.count("implausible_motion", 1)
    report.warn(f"{path.name}: implausible motion: {finding.message}")


def _pairing(cfg: DecodeConfig, poses: Poses | None, info: dict[str, Any]) -> str:
    """'nearest' or 'interpolate'; 'auto' interpolates sparse poses (and says so in the manifest)."""
    import numpy as np

    if cfg.pose_pairing != "auto" or poses is None:
        return "nearest" if cfg.pose_pairing == "auto" else cfg.pose_pairing
    interval = float(np.median(np.diff(poses.t_ns))) / 1e9 if len(poses) > 1 else 0.0
    chosen = "interpolate" if interval > cfg.sparse_pose_interval_s else "nearest"
    info["pose_pairing"] = f"{chosen} (auto: median pose interval {interval * 1e3:.1f} ms)"
    return chosen


def _why_empty(cfg: DecodeConfig, report: StageReport, motion: bool) -> str:
    """The reason a recording kept no frame, and the setting to try."""
    c = report.counters
    sampled = c.get("frames_sampled", 0)
    stationary = c.get("stationary_frames_dropped", 0)
    short = c.get("short_trajectory_frames_dropped", 0)
    parts = [f"of {sampled} sampled frames"]
    if stationary:
        parts.append(
            f"{stationary} were stationary or moving backwards"
            + (" (the motion split; decode.trajectory_split = \"none\" keeps them, and decode.pose_frame sets the "
               "pose convention)" if motion else "")
        )
    if short:
        parts.append(
            f"{short} lay in trajectories shorter than min_trajectory_frames={cfg.min_trajectory_frames} "
            f"(lower decode.min_trajectory_frames; the recording may simply be too short)"
        )
    no_pose = c.get("images_without_pose", 0)
    if no_pose:
        parts.append(
            f"{no_pose} had no pose within max_pose_gap_s={cfg.max_pose_gap_s} s (raise decode.max_pose_gap_s for "
            f"sparse poses; interpolation bridges it)"
        )
    if c.get("implausible_motion"):
        parts.append("and the motion check found implausible motion (see the warning; decode.pose_frame)")
    return ", ".join(parts) if len(parts) > 1 else f"{parts[0]}, none was kept"


# ---------------------------------------------------------------------------
# pass 2


class _Writer:
    """Rows -> record batches; trajectory pieces shorter than min_frames are held back, then dropped."""

    def __init__(self, scene: str, recording: str, min_frames: int, batch_rows: int, report: StageReport) -> None:
        self.scene = scene
        self.recording = recording
        self.min_frames = min_frames
        self.batch_rows = batch_rows
        self.report = report
        self.cols: dict[str, list] = {name: [] for name in FRAMES.column_names}  # type: ignore[type-arg]
        self.piece: list[tuple] = []  # type: ignore[type-arg]
        self.piece_id: int | None = None
        self.piece_len = 0
        self.next_id = 0
        self.written = 0
        self.trajectories: dict[int, str] = {}

    def add(self, t_ns: int, img: ProcessedImage, x: float, y: float, yaw: float, split: str) -> Iterator[pa.RecordBatch]:
        row = (t_ns, img, x, y, yaw, split)
        if self.piece_id is None:
            self.piece.append(row)
            if len(self.piece) >= self.min_frames:
                self.piece_id = self.next_id
                self.next_id += 1
                self.trajectories[self.piece_id] = split
                held, self.piece = self.piece, []
                for r in held:
                    self._row(r)
        else:
            self._row(row)
        if len(self.cols["frame"]) >= self.batch_rows:
            yield self.batch()

    def _row(self, r: tuple) -> None:  # type: ignore[type-arg]
        t_ns, img, x, y, yaw, split = r
        c = self.cols
        c["scene"].append(self.scene)
        c["recording"].append(self.recording)
        c["trajectory"].append(self.piece_id)
        c["frame"].append(self.piece_len)
        c["timestamp_ns"].append(t_ns)
        c["image"].append(img.jpeg)
        c["width"].append(img.width)
        c["height"].append(img.height)
        c["orig_width"].append(img.orig_width)
        c["orig_height"].append(img.orig_height)
        c["x"].append(x)
        c["y"].append(y)
        c["yaw"].append(yaw)
        c["split"].append(split)
        self.piece_len += 1
        self.written += 1

    def end_piece(self) -> None:
        if self.piece_id is None and self.piece:
            self.report.count("short_trajectory_frames_dropped", len(self.piece))
        self.piece = []
        self.piece_id = None
        self.piece_len = 0

    def batch(self) -> pa.RecordBatch:
        import pyarrow as pa

        arrays = [pa.array(self.cols[f.name], type=f.type) for f in FRAMES.arrow]
        for v in self.cols.values():
            v.clear()
        return pa.RecordBatch.from_arrays(arrays, schema=FRAMES.arrow)

    def pending_rows(self) -> int:
        return len(self.cols["frame"])


def _emit(
    reader: RecordingReader,
    cfg: DecodeConfig,
    path: Path,
    recording: str,
    image_topic: str,
    plan: FramePlan,
    ctx: StageContext[DecodeConfig],
) -> Iterator[pa.RecordBatch]:
    from stages.decode.imaging import ImageProcessor

    report = ctx.report
    n = len(plan)
    ctx.progress.set_total(n)
    writer = _Writer(ctx.unit.scene, recording, cfg.min_trajectory_frames, DecodeStage.BATCH_ROWS, report)
    processor = ImageProcessor(cfg)
    position = {int(k): i for i, k in enumerate(plan.key)}
    pending: dict[int, ProcessedImage | str] = {}
    failures: dict[str, list[int]] = {}
    unsupported: set[str] = set()
    nxt = 0
    current_traj = -1
    split_of = ["train" if t else "test" for t in plan.train]

    def handle(p: int, res: ProcessedImage | str) -> Iterator[pa.RecordBatch]:
        nonlocal current_traj
        traj = int(plan.trajectory[p])
        if traj != current_traj:
            writer.end_piece()
            current_traj = traj
        if isinstance(res, str):
            if res is not _MISSING:
                failures.setdefault(res, []).append(int(plan.t_ns[p]))
            writer.end_piece()
        else:
            yield from writer.add(int(plan.t_ns[p]), res, float(plan.x[p]), float(plan.y[p]), float(plan.yaw[p]), split_of[traj])
        ctx.progress.advance(1)

    if n:
        for key, payload in reader.read_images(image_topic, set(position)):
            p = position.get(key)
            if p is None or p < nxt or p in pending:
                continue
            try:
                res: ProcessedImage | str = processor.process(payload)
            except UnsupportedEncodingError as err:
                unsupported.add(str(err))
                res = str(err)
            except OversizedImageError as err:
                report.count("images_too_large", 1)  # also in corrupt_images, with its own warning line
                res = str(err)
            except CorruptImageError as err:
                res = str(err)
            pending[p] = res
            while nxt in pending:
                yield from handle(nxt, pending.pop(nxt))
                nxt += 1
        missing = 0
        while nxt < n:
            res = pending.pop(nxt, None)
            if res is None:
                missing += 1
                res = _MISSING
            yield from handle(nxt, res)
            nxt += 1
        writer.end_piece()
        if missing:
            report.count("images_missing", missing)
            report.warn(
                f"{path.name}: {missing} kept images were not found when the file was read again "
                f"(did it change while decoding?); their trajectories were cut there"
            )
    if writer.pending_rows():
        yield writer.batch()

    corrupt = sum(len(v) for v in failures.values())
    if corrupt:
        report.count("corrupt_images", corrupt)
        ranked = sorted(failures.items(), key=lambda kv: -len(kv[1]))
        for reason, times in ranked[:_MAX_REASONS]:
            shown = ", ".join(str(t) for t in times[:3]) + (", ..." if len(times) > 3 else "")
            report.warn(
                f"{path.name}: {len(times)} images on {image_topic} were skipped: {reason} (timestamps {shown} ns); "
                f"their trajectories were cut there"
            )
        rest = sum(len(t) for _, t in ranked[_MAX_REASONS:])
        if rest:
            report.warn(f"{path.name}: {rest} more images on {image_topic} were skipped for other reasons")
    report.count("frames_written", writer.written)
    train = sum(1 for s in writer.trajectories.values() if s == "train")
    report.count("trajectories", len(writer.trajectories))
    report.count("train_trajectories", train)
    report.count("test_trajectories", len(writer.trajectories) - train)
    report.info["images_decoded"] = processor.decoded
    if processor.depth_encoded:
        # depth in millimetres scaled as 16-bit grey is nearly black: a policy would see almost nothing
        report.count("depth_encoded_images", processor.depth_encoded)
        report.warn(
            f"{path.name}: {processor.depth_encoded} images on {image_topic} are 16UC1, the encoding ROS uses for "
            f"depth images; they were decoded as grey scaled over 0..65535 (depth in mm comes out nearly black). "
            f"If {image_topic} is a depth camera, set decode.image_topic to the colour camera"
        )
    if writer.written == 0 and corrupt and corrupt >= n:
        if unsupported:
            raise SourceError(f"{path}: no image on {image_topic} can be decoded: {sorted(unsupported)[0]}")
        raise SourceError(
            f"{path}: none of the {n} kept images on {image_topic} decodes ({next(iter(failures))}); "
            f"the image data is damaged or in a format decode does not read"
        )
    if writer.written == 0:
        raise SourceError(
            f"{path}: 0 usable frames: of {n} planned frames on {image_topic}, {corrupt} did not decode, "
            f"{report.counters.get('images_missing', 0)} were missing on the second read, and the pieces between "
            f"them are shorter than min_trajectory_frames={cfg.min_trajectory_frames} "
            f"(lower decode.min_trajectory_frames, or check the recording)"
        )
