"""Recordings that decode once read silently wrong or crashed on: clock resets in ROS 1 / ROS 2 bags,
LeRobot datasets with odd timestamps, videos or state columns, poses in cm or mm, depth-codec image topics,
a .db3 named .bag, a processed folder's traj_data.pkl of the wrong shape.

Each test builds the odd recording itself and checks what a user relies on:
an error naming the file and the setting, a counted warning, or frames
identical to those of the sound recording.
"""

from __future__ import annotations

import json
import pickle
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.errors import SourceError
from tests.fixtures.decode_run import Decoded, decode
from tests.fixtures.lerobot_dataset import CAMERA, write_lerobot
from tests.fixtures.recordings import Scene, make_scene, write_mcap, write_processed


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene()


@pytest.fixture(scope="module")
def ref_mcap(tmp_path_factory: pytest.TempPathFactory, scene: Scene) -> Path:
    return write_mcap(tmp_path_factory.mktemp("hostile") / "scene.mcap", scene)


@pytest.fixture(scope="module")
def ref(ref_mcap: Path) -> Decoded:
    return decode(ref_mcap)


# --------------------------------------------------------------------------- clock resets in rosbags formats


def _in_file_order(mcap: Path) -> list[tuple[str, str, int, bytes]]:
    """(topic, type, log time, CDR) of the MCAP's messages, in their true time order (write_mcap's)."""
    from mcap.reader import make_reader

    with open(mcap, "rb") as f:
        return [(ch.topic, sc.name, m.log_time, m.data) for sc, ch, m in make_reader(f).iter_messages(log_time_order=True)]


def _bags_with_log_clock(mcap: Path, out: Path, log_clock: Callable[[int], int], storage: str = "sqlite3") -> tuple[Path, Path]:
    """A ROS 2 bag (a .db3, or the folder of an MCAP-storage bag) and a ROS 1 .bag of the MCAP's messages,
    written in their true order (as a recorder writes them as they arrive) with the log time
    ``log_clock(true time)``; headers keep the true time."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ros2, ros1 = get_typestore(Stores.ROS2_HUMBLE), get_typestore(Stores.ROS1_NOETIC)
    msgs = _in_file_order(mcap)
    folder = out / f"{storage}bag"
    shutil.rmtree(folder, ignore_errors=True)
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(folder, version=9, storage_plugin=plugin) as w2:
        conns: dict[str, object] = {}
        for topic, msgtype, t, data in msgs:
            if topic not in conns:
                conns[topic] = w2.add_connection(topic, msgtype, typestore=ros2)
            w2.write(conns[topic], log_clock(t), data)
    bag = out / f"{storage}.bag"
    w1 = Writer1(bag)
    with w1:
        conns = {}
        for topic, msgtype, t, data in msgs:
            if topic not in conns:
                conns[topic] = w1.add_connection(topic, msgtype, typestore=ros1)
            w1.write(conns[topic], log_clock(t), ros2.cdr_to_ros1(data, msgtype))
    return (next(folder.glob("*.db3")) if storage == "sqlite3" else folder), bag


def test_a_log_clock_reset_in_a_ros1_or_ros2_bag_is_refused_not_interleaved(
    scene: Scene, ref_mcap: Path, ref: Decoded, tmp_path: Path
) -> None:
    # 10 s in, the log clock goes back 5 s (a bag recorded with sim time across a restarted simulation).
    # rosbags hands the messages over sorted by log time, which interleaved the two stretches: decode used to
    # pair images with poses of the other stretch and report nothing but a pose jump.
    cut = int(scene.pose_t[0]) + 10_000_000_000
    back_ns = 5_013_000_000
    reset = lambda t: t - back_ns if t > cut else t  # noqa: E731
    db3, bag = _bags_with_log_clock(ref_mcap, tmp_path, reset)
    mcap_bag, _ = _bags_with_log_clock(ref_mcap, tmp_path, reset, storage="mcap")  # ROS 2's default since Iron
    back = f"{(back_ns - float(np.median(np.diff(scene.image_t)))) / 1e9:.3f}"
    for path in (db3, db3.parent, mcap_bag, bag):
        with pytest.raises(
            SourceError,
            match=rf"{path.name}: the log times of the images on /camera/image_raw/compressed jump back by {back} s "
            rf".*timestamp_source = \"header\"",
        ):
            decode(path)
        # the advice holds: the header stamps kept true time, and read in the recorded order they decode the
        # recording exactly as the sound one (they used to be refused, seen in log-time order)
        by_header = decode(path, timestamp_source="header")
        assert by_header.col("image") == ref.col("image") and by_header.col("x") == ref.col("x")


def test_sound_ros1_and_ros2_bags_pass_the_clock_check_in_recorded_order(ref_mcap: Path, ref: Decoded, tmp_path: Path) -> None:
    db3, bag = _bags_with_log_clock(ref_mcap, tmp_path, lambda t: t)
    mcap_bag, _ = _bags_with_log_clock(ref_mcap, tmp_path, lambda t: t, storage="mcap")
    for path in (db3, mcap_bag, bag):
        out = decode(path)
        assert out.col("image") == ref.col("image")
        # the recorded order was read (nothing in the manifest says the check fell back to the read order)
        assert "clock_reset_check" not in out.report.info


def test_a_bag_whose_recorded_order_cannot_be_read_warns_that_the_clock_check_did_not_run(
    ref_mcap: Path, ref: Decoded, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from stages.decode.sources.rosbag import RosbagReader

    db3, _ = _bags_with_log_clock(ref_mcap, tmp_path, lambda t: t)

    def unreadable(self: RosbagReader, conns: list[object]) -> None:  # a rosbags release whose internals moved
        raise AttributeError("'Reader' object has no attribute 'storage'")

    monkeypatch.setattr(RosbagReader, "_ros2_positions", unreadable)
    out = decode(db3)
    assert out.col("image") == ref.col("image")  # the frames are the same, the check alone is missing
    assert out.counters["clock_check_skipped"] == 1
    assert any("a reset log clock would go unnoticed" in w and "timestamp_source" in w for w in out.warnings)


# --------------------------------------------------------------------------- LeRobot datasets


@pytest.fixture(scope="module")
def lerobot_ref(tmp_path_factory: pytest.TempPathFactory, scene: Scene) -> Decoded:
    return decode(write_mcap(tmp_path_factory.mktemp("lr") / "scene.mcap", scene), pose_pairing="nearest")


def _rewrite_frames(root: Path, column: str, values: list[object], type_: object) -> None:
    data = next((root / "data").rglob("*.parquet"))
    t = pq.read_table(data)
    pq.write_table(t.set_column(t.schema.get_field_index(column), column, pa.array(values, type_)), data)


def test_lerobot_timestamps_in_milli_or_nanoseconds_are_refused(lerobot_ref: Decoded, tmp_path: Path) -> None:
    # ms used to decode "fine" with every frame kept whatever rate_hz (frames 250 s apart) and 1000x timestamps;
    # ns overflowed into frames "without a usable timestamp", 57 of 95 dropped with a misleading warning
    for unit, scale, type_ in (("milliseconds", 1e3, pa.float64()), ("nanoseconds", 1e9, pa.int64())):
        root = write_lerobot(tmp_path / unit, lerobot_ref.table)
        ts = [j / 4 for j in _frame_indices(root)]
        _rewrite_frames(root, "timestamp", [int(t * scale) if type_ == pa.int64() else t * scale for t in ts], type_)
        with pytest.raises(SourceError, match=rf"{unit}: column 'timestamp' of file-000\.parquet steps by .* {unit}, not seconds"):
            decode(root)
    root = write_lerobot(tmp_path / "zero", lerobot_ref.table)
    _rewrite_frames(root, "timestamp", [0.0] * lerobot_ref.table.num_rows, pa.float32())
    with pytest.raises(SourceError, match=r"zero: column 'timestamp' .* does not advance within an episode"):
        decode(root)


def _frame_indices(root: Path) -> list[int]:
    return pq.read_table(next((root / "data").rglob("*.parquet")), columns=["frame_index"]).column(0).to_pylist()


def test_lerobot_null_or_nan_times_are_skipped_and_counted_not_a_crash(lerobot_ref: Decoded, tmp_path: Path) -> None:
    n = lerobot_ref.table.num_rows
    for column, bad, type_ in (
        ("timestamp", None, pa.float32()),
        ("timestamp", float("nan"), pa.float32()),
        ("episode_index", None, pa.int64()),
    ):
        root = write_lerobot(tmp_path / f"{column}-{bad}", lerobot_ref.table)
        values = pq.read_table(next((root / "data").rglob("*.parquet")), columns=[column]).column(0).to_pylist()
        values[5] = bad
        _rewrite_frames(root, column, values, type_)
        out = decode(root)  # used to be a ValueError traceback: cannot convert float NaN to integer
        assert out.counters["frames_without_time"] == 1
        assert out.counters["images_read"] == n - 1
        assert any("file-000.parquet: 1 frames have a null or non-finite" in w for w in out.warnings)


def _episodes_video_column(root: Path, suffix: str, values: list[object]) -> None:
    meta = next((root / "meta" / "episodes").rglob("*.parquet"))
    t = pq.read_table(meta)
    col = f"videos/{CAMERA}/{suffix}"
    pq.write_table(t.set_column(t.schema.get_field_index(col), col, pa.array(values)), meta)


def test_lerobot_video_frames_are_placed_by_the_videos_own_fps(lerobot_ref: Decoded, tmp_path: Path) -> None:
    good = decode(write_lerobot(tmp_path / "good", lerobot_ref.table, video=True))
    # info.json claims 8 fps; the video (and the table's timestamps) are 4 fps. Frame n used to be taken as
    # round(t * 8): every other frame of the video, the wrong image for each pose, and the second half
    # "corrupt" past the video's end
    root = write_lerobot(tmp_path / "claims8", lerobot_ref.table, video=True)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["fps"] = 8
    (root / "meta" / "info.json").write_text(json.dumps(info))
    out = decode(root)
    assert out.counters["video_fps_mismatches"] == 1
    assert any("encoded at 4 fps, but meta/info.json says fps 8" in w for w in out.warnings)
    assert "corrupt_images" not in out.counters
    got = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_GRAYSCALE).astype(int) for b in out.col("image")]
    want = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_GRAYSCALE).astype(int) for b in good.col("image")]
    assert len(got) == len(want) and all(np.abs(g - w).mean() < 1 for g, w in zip(got, want))
    # a null or NaN start of an episode in its video was a ValueError traceback
    _episodes_video_column(root, "from_timestamp", [float("nan")] + [0.0] * 2)
    with pytest.raises(SourceError, match=r"file-000\.parquet: episode 0 has no video position .*null or NaN"):
        decode(root)


def test_a_lerobot_video_shorter_than_the_table_is_one_counted_warning(lerobot_ref: Decoded, tmp_path: Path) -> None:
    root = write_lerobot(tmp_path / "short", lerobot_ref.table, video=True)
    video = next((root / "videos").rglob("*.mp4"))
    cap = cv2.VideoCapture(str(video))
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1])
    cap.release()
    h, w = frames[0].shape[:2]
    out_video = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 4, (w, h))
    for f in frames[:60]:
        out_video.write(f)
    out_video.release()
    out = decode(root)
    lost = len(frames) - 60
    assert out.counters["corrupt_images"] == lost and out.table.num_rows == len(frames) - lost
    # one line for the lot (it was one line per frame, each naming its own frame number)
    skipped = [w for w in out.warnings if "were skipped" in w]
    assert len(skipped) == 1 and f"{lost} images" in skipped[0] and "the video ends at frame 60" in skipped[0]


# --------------------------------------------------------------------------- odometry in other units


@pytest.mark.parametrize("unit, scale", [("centimetres", 100.0), ("millimetres", 1000.0)])
def test_poses_in_centimetres_or_millimetres_are_implausible_motion(
    scene: Scene, ref: Decoded, tmp_path: Path, unit: str, scale: float
) -> None:
    # they used to decode without a word: the same frames, positions (and so every action label) 100x or
    # 1000x too long
    n = len(scene.pose_t)
    full = np.zeros((n, 7))
    full[:, 0], full[:, 1] = scene.x * scale, scene.y * scale
    full[:, 5], full[:, 6] = np.sin(scene.yaw / 2), np.cos(scene.yaw / 2)
    path = write_mcap(tmp_path / f"{unit}.mcap", scene, full_poses=full)
    speed = f"{0.5 * scale:.0f}"  # the scene drives at 0.5 m/s
    with pytest.raises(
        SourceError, match=rf"{unit}\.mcap: implausible motion: the poses move at a median {speed} m/s .*not in metres"
    ):
        decode(path)
    kept = decode(path, motion_check="warn")
    assert kept.counters["implausible_motion"] == 1 and kept.col("image") == ref.col("image")


# --------------------------------------------------------------------------- image encodings


class _CompressedDepthScene(Scene):
    """Writes image_transport's compressedDepth payload: a 12-byte header (format, depth quantisation), then PNG."""

    def png(self, i: int) -> bytes:
        return b"\x00" * 12 + super().png(i)


def test_a_compressed_depth_topic_names_the_colour_camera_setting(tmp_path: Path) -> None:
    import dataclasses

    short = make_scene(phases=(("move", 4.0),))
    depth = _CompressedDepthScene(**{f.name: getattr(short, f.name) for f in dataclasses.fields(short)})
    path = write_mcap(tmp_path / "depth.mcap", depth, image_format="16UC1; compressedDepth png")
    # it used to say "data is not JPEG, PNG or WebP ... the image data is damaged"
    with pytest.raises(
        SourceError,
        match=r"depth\.mcap: no image on /camera/image_raw/compressed can be decoded: .*compresseddepth png.*"
        r"depth-camera codec, not a camera image; set decode.image_topic",
    ):
        decode(path)


def test_lerobot_state_stored_as_text_is_an_error_naming_the_setting(lerobot_ref: Decoded, tmp_path: Path) -> None:
    # "123" used to give the pose (1, 2, 3), one character an entry; "[0.1, ...]" failed every row and ended in
    # "the frame table has no rows"
    for name, text in (("digits", lambda v: "123"), ("json", lambda v: json.dumps(v))):
        root = write_lerobot(tmp_path / name, lerobot_ref.table)
        data = next((root / "data").rglob("*.parquet"))
        values = [text(v) for v in pq.read_table(data, columns=["observation.state"]).column(0).to_pylist()]
        _rewrite_frames(root, "observation.state", values, pa.string())
        with pytest.raises(
            SourceError,
            match=rf"{name}: none of the {len(values)} frames of file-000\.parquet can be used: {len(values)} have no "
            r"numeric 'observation\.state' entries \[0, 1, 2\] \(decode\.lerobot\.state_key / pose\)",
        ):
            decode(root)


def test_a_db3_named_like_a_ros1_bag_says_to_rename_it(ref_mcap: Path, tmp_path: Path) -> None:
    db3, _ = _bags_with_log_clock(ref_mcap, tmp_path, lambda t: t)
    renamed = tmp_path / "run.bag"
    renamed.write_bytes(db3.read_bytes())
    # it used to say "not a ROS 1 bag ... and not a ROS 2 .db3 file; set decode.format", which cannot help
    with pytest.raises(SourceError, match=r"run\.bag: an SQLite file \(a ROS 2 \.db3 bag\) whose name ends in '\.bag'; rename it to end in \.db3"):
        decode(renamed)


# --------------------------------------------------------------------------- NoMaD processed folders


def test_a_processed_trajectory_whose_positions_are_not_numbers_is_skipped_with_a_warning(
    ref: Decoded, tmp_path: Path
) -> None:
    root = write_processed(tmp_path / "proc", ref.table)
    folders = sorted(p for p in root.iterdir() if p.is_dir())
    good = decode(root)
    bad = folders[0] / "traj_data.pkl"
    n = len(pickle.loads(bad.read_bytes())["yaw"])
    # a dict of columns (another tool's layout) is allowed by the unpickler; it was a TypeError traceback
    bad.write_bytes(pickle.dumps({"position": {"x": [0.0] * n, "y": [0.0] * n}, "yaw": [0.0] * n}))
    assert len(folders) > 1  # one trajectory folder each
    out = decode(root)
    assert out.counters["trajectories_unreadable"] == 1 and out.table.num_rows < good.table.num_rows
    assert any("traj_data.pkl: 'position' and 'yaw' must be arrays of numbers" in w for w in out.warnings)


def test_a_foxglove_image_nested_too_deep_to_parse_is_a_counted_bad_frame(tmp_path: Path) -> None:
    """JSON nested 100 000 deep makes the parser recurse out of its stack: that frame is corrupt, not a crash."""
    from tests.test_decode_formats import _foxglove_mcap

    short = make_scene(phases=(("move", 4.0),))
    ref = decode(_foxglove_mcap(tmp_path / "fox.mcap", short))
    deep = b'{"timestamp": ' + b"[" * 100_000 + b"]" * 100_000 + b', "data": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    poisoned = range(0, len(short.image_t), 3)
    deep_mcap = _foxglove_mcap(tmp_path / "deep.mcap", short, replace_image={i: deep for i in poisoned})
    out = decode(deep_mcap)
    assert out.counters["corrupt_images"] >= 1  # the sampler decodes only the images it keeps
    assert out.table.num_rows == ref.table.num_rows - out.counters["corrupt_images"]
    # the header clock parses every image message while it reads the file: those have no time, counted
    out = decode(deep_mcap, timestamp_source="header")
    assert out.counters["invalid_timestamps_dropped"] == len(poisoned)
    assert out.table.num_rows > 0


def test_a_lerobot_video_opencv_opens_but_cannot_decode_names_its_codec(
    lerobot_ref: Decoded, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """LeRobot's default AV1: an opencv without an AV1 decoder opens the file and reads no frame. That was
    "the video ends at frame 0" for every frame (a truncated file, it seemed), then 0 frames."""
    root = write_lerobot(tmp_path / "av1", lerobot_ref.table, video=True)
    real_capture = cv2.VideoCapture

    class OpensButDecodesNothing:
        def __init__(self, path: str) -> None:
            self.real = real_capture(path)

        def isOpened(self) -> bool:  # noqa: N802 - opencv's name
            return True

        def get(self, prop: int) -> float:
            return float(cv2.VideoWriter_fourcc(*"av01")) if prop == cv2.CAP_PROP_FOURCC else self.real.get(prop)

        def grab(self) -> bool:
            return False

        def read(self) -> tuple[bool, None]:
            return False, None

        def release(self) -> None:
            self.real.release()

    monkeypatch.setattr(cv2, "VideoCapture", OpensButDecodesNothing)
    with pytest.raises(SourceError, match=r"file-000\.mp4: opencv opens the video \(codec 'av01'\) but decodes no frame .*libx264"):
        decode(root)
