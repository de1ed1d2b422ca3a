"""Unit tests of decode's pieces: config, messages, imaging, sampling, split."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from pipeline.stage import StageReport
from stages.decode.config import DecodeConfig
from stages.decode.imaging import ImageProcessor, crop_box
from stages.decode.messages import (
    CorruptImageError,
    UnsupportedEncodingError,
    cdr_header_stamp,
    cdr_pose,
    checked_yaw,
    jpeg_info,
    raw_to_bgr,
    wrap_angle,
    yaw_from_quaternion,
)
from stages.decode.sampling import (
    Poses,
    clean_images,
    clean_poses,
    cut_trajectories,
    pair_poses,
    sample_at_rate,
)
from stages.decode.sources.base import EncodedImage, RawImage
from stages.decode.split import assign_splits, ratio_fraction
from tests.fixtures.recordings import quaternion, raw_bytes

# --------------------------------------------------------------------------- config


def test_config_defaults_and_validation() -> None:
    cfg = DecodeConfig()
    assert (cfg.rate_hz, cfg.image_width, cfg.image_height, cfg.split_train_ratio) == (4.0, 160, 120, 0.6)
    assert cfg.crop_aspect == pytest.approx(4 / 3)
    assert DecodeConfig(crop_aspect="16:9").crop_aspect == pytest.approx(16 / 9)
    assert DecodeConfig(crop_aspect=None).crop_aspect is None
    for bad in (
        {"split_train_ratio": 1.5},
        {"rate_hz": 0},
        {"jpeg_quality": 0},
        {"crop_aspect": "wide"},
        {"image_topic": " "},
        {"unknown_key": 1},
        {"format": "avi"},
        {"rate_hz": 4.0, "max_frame_gap_s": 0.1},
        {"yaw_offset": float("nan")},
    ):
        with pytest.raises(ValidationError, match=next(reversed(bad))):  # the error names the (last) field given
            DecodeConfig(**bad)
    assert DecodeConfig().motion_split_for("mcap") and not DecodeConfig().motion_split_for("processed")
    assert not DecodeConfig(trajectory_split="none").motion_split_for("mcap")


@pytest.mark.parametrize(
    ("settings", "names"),
    [
        ({"segment_frames": 4, "min_trajectory_frames": 8}, ("segment_frames=4", "min_trajectory_frames=8")),
        ({"min_trajectory_frames": 40}, ("min_segment_frames=32", "min_trajectory_frames=40")),  # 'auto'
    ],
)
def test_segments_shorter_than_the_shortest_trajectory_kept_are_a_config_error(settings: dict, names: tuple[str, str]) -> None:
    from pipeline.config import format_validation_error

    with pytest.raises(ValidationError) as info:
        DecodeConfig(**settings)
    message = format_validation_error(info.value, "hyperdcm.toml", "stages.decode")  # what ConfigError says
    assert message.startswith("hyperdcm.toml: 'stages.decode': ") and all(n in message for n in names)
    assert "raise " in message and "or lower min_trajectory_frames" in message


def test_segments_as_long_as_the_shortest_trajectory_kept_are_accepted() -> None:
    cfg = DecodeConfig(segment_frames=8, min_trajectory_frames=8)
    assert (cfg.segment_frames, cfg.min_trajectory_frames) == (8, 8)
    assert DecodeConfig(segment_frames="off", min_trajectory_frames=100).min_trajectory_frames == 100
    assert DecodeConfig(min_segment_frames=40, min_trajectory_frames=40).min_segment_frames == 40


# --------------------------------------------------------------------------- messages


@pytest.mark.parametrize("yaw", [0.0, 0.3, -1.2, 3.0, -3.1])
def test_yaw_from_quaternion(yaw: float) -> None:
    q = quaternion(yaw)
    assert yaw_from_quaternion(q["x"], q["y"], q["z"], q["w"]) == pytest.approx(yaw, abs=1e-12)
    # non-unit quaternions are normalised, zero/NaN ones give NaN (and are dropped upstream)
    assert checked_yaw(2 * q["x"], 2 * q["y"], 2 * q["z"], 2 * q["w"]) == pytest.approx(yaw, abs=1e-12)
    assert math.isnan(checked_yaw(0, 0, 0, 0)) and math.isnan(checked_yaw(0, 0, float("nan"), 1))


def test_wrap_angle() -> None:
    out = wrap_angle(np.array([0.0, math.pi + 0.1, -math.pi - 0.1, 7.0]))
    assert np.allclose(out, [0.0, -math.pi + 0.1, math.pi - 0.1, 7.0 - 2 * math.pi])


@pytest.mark.parametrize("msgtype", ["nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped"])
def test_cdr_pose_fast_path_matches_the_schema_decoder(msgtype: str) -> None:
    from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
    from rosbags.typesys import Stores, get_typestore

    from stages.decode.messages import pose_from_message
    from tests.fixtures.recordings import _pose_msg

    text = get_typestore(Stores.ROS2_HUMBLE).generate_msgdef(msgtype, ros_version=2)[0]
    kind = {"nav_msgs/msg/Odometry": "odometry", "geometry_msgs/msg/PoseStamped": "pose_stamped"}.get(msgtype, "pose_cov")
    msg = _pose_msg(kind, 1_700_000_000_123_456_789, 1.25, -3.5, 0.7)
    msg["header"]["frame_id"] = "a_frame_name_of_odd_length"
    data = serialize_dynamic(msgtype, text)[msgtype](msg)
    slow = pose_from_message(msgtype, generate_dynamic(msgtype, text)[msgtype](data))
    fast = cdr_pose(msgtype, data)
    assert fast == pytest.approx(slow) and fast[7] == 1_700_000_000_123_456_789
    assert fast[:3] == pytest.approx((1.25, -3.5, 0.0))
    assert checked_yaw(*fast[3:7]) == pytest.approx(0.7)
    assert cdr_header_stamp(data) == 1_700_000_000_123_456_789
    with pytest.raises(ValueError, match="CDR message too short"):
        cdr_pose(msgtype, data[:30])


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16"])
@pytest.mark.parametrize("pad", [0, 5])
def test_raw_encodings_to_bgr(encoding: str, pad: int) -> None:
    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 255, (7, 9, 3), dtype=np.uint8)
    data, step = raw_bytes(bgr, encoding, pad)
    img = RawImage(width=9, height=7, encoding=encoding, step=step, is_bigendian=False, data=data)
    out = raw_to_bgr(img)
    expected = bgr if encoding not in ("mono8", "mono16") else cv2.cvtColor(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    assert out.shape == (7, 9, 3) and out.dtype == np.uint8
    assert np.array_equal(out, expected)
    # a crop box is applied before conversion
    assert np.array_equal(raw_to_bgr(img, crop=(2, 1, 4, 3)), expected[1:4, 2:6])


def test_raw_big_endian_mono16_and_bad_buffers() -> None:
    vals = np.array([[0, 257, 65535]], dtype=">u2")
    img = RawImage(3, 1, "mono16", 6, True, vals.tobytes())
    assert raw_to_bgr(img)[0, :, 0].tolist() == [0, 1, 255]
    with pytest.raises(CorruptImageError, match="needs"):
        raw_to_bgr(RawImage(3, 2, "rgb8", 9, False, b"\0" * 10))
    with pytest.raises(CorruptImageError, match="step"):
        raw_to_bgr(RawImage(3, 2, "rgb8", 4, False, b"\0" * 100))
    with pytest.raises(UnsupportedEncodingError, match="nv21"):
        raw_to_bgr(RawImage(3, 2, "nv21", 6, False, b"\0" * 100))
    with pytest.raises(CorruptImageError, match="odd width"):  # yuv422 packs pixel pairs
        raw_to_bgr(RawImage(3, 2, "yuv422", 6, False, b"\0" * 100))


def test_jpeg_info_reads_the_sof() -> None:
    ok, buf = cv2.imencode(".jpg", np.zeros((37, 53, 3), np.uint8))
    assert jpeg_info(buf.tobytes()) == (53, 37, 3)
    ok, buf = cv2.imencode(".jpg", np.zeros((10, 20), np.uint8))
    assert jpeg_info(buf.tobytes()) == (20, 10, 1)
    assert jpeg_info(b"\xff\xd8\xff\xe0garbage") is None


# --------------------------------------------------------------------------- imaging


def test_crop_box_centres_to_aspect() -> None:
    assert crop_box(640, 480, 4 / 3) == (0, 0, 640, 480)
    assert crop_box(1280, 720, 4 / 3) == (160, 0, 960, 720)
    assert crop_box(480, 640, 4 / 3) == (0, 140, 480, 360)
    assert crop_box(100, 50, None) == (0, 0, 100, 50)


def _jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), 95])
    return buf.tobytes()


def test_processor_crop_resize_passthrough_and_corrupt() -> None:
    h, w = 360, 640  # 16:9 -> centre crop 480x360 -> 160x120
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :80] = (0, 0, 255)  # left band is cropped away
    img[:, 80:560] = (0, 255, 0)
    img[:, 560:] = (255, 0, 0)
    for fast in (True, False):
        proc = ImageProcessor(DecodeConfig(fast_jpeg_downscale=fast))
        out = proc.process(EncodedImage(_jpeg(img), "jpeg"))
        assert (out.width, out.height, out.orig_width, out.orig_height) == (160, 120, 640, 360)
        pix = cv2.imdecode(np.frombuffer(out.jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert pix.shape == (120, 160, 3)
        assert np.abs(pix[10:-10, 10:-10].astype(int) - (0, 255, 0)).max() < 20  # only green is left
    # already the output size: bytes kept as they are
    small = _jpeg(cv2.resize(img[:, 80:560], (160, 120)))
    proc = ImageProcessor(DecodeConfig())
    assert proc.process(EncodedImage(small, "jpeg")).jpeg == small
    assert ImageProcessor(DecodeConfig(jpeg_passthrough=False)).process(EncodedImage(small, "jpeg")).jpeg != small
    # damaged payloads
    broken = bytearray(small)
    broken[2:40] = b"\x00" * 38
    for bad in (b"", bytes(broken), b"not an image at all"):
        with pytest.raises(CorruptImageError):
            proc.process(EncodedImage(bad, "jpeg"))


def test_processor_png_and_mono() -> None:
    gray = np.tile(np.arange(0, 256, 2, dtype=np.uint8), (96, 1))  # 128x96
    ok, png = cv2.imencode(".png", gray)
    out = ImageProcessor(DecodeConfig(image_width=64, image_height=48)).process(EncodedImage(png.tobytes(), "png"))
    pix = cv2.imdecode(np.frombuffer(out.jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
    assert pix.shape == (48, 64, 3)  # stored 3-channel
    expected = cv2.resize(cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), (64, 48), interpolation=cv2.INTER_AREA)
    assert np.abs(pix.astype(int) - expected).mean() < 3


# --------------------------------------------------------------------------- sampling


def test_sample_at_rate_keeps_the_image_nearest_each_tick() -> None:
    t = (np.arange(0, 3000, 66.666) * 1e6).astype(np.int64)  # 15 Hz for 3 s
    kept = sample_at_rate(t, 250_000_000)
    assert len(kept) == 13  # ticks 0, 250, ..., 3000 ms (the last image, at 2999.97 ms, is nearest to 3000)
    ticks = np.arange(13) * 250_000_000
    assert np.abs(t[kept] - ticks).max() <= 33_400_000
    # slower images than the rate: all kept, none twice
    slow = (np.arange(10) * 500e6).astype(np.int64)
    assert sample_at_rate(slow, 250_000_000).tolist() == list(range(10))
    # a bogus far-future timestamp does not allocate ticks
    assert len(sample_at_rate(np.array([0, 10**18], dtype=np.int64), 250_000_000)) == 2


def test_pair_poses_nearest_interpolate_and_gap() -> None:
    poses = Poses(np.array([0, 100, 200, 1000], dtype=np.int64) * 1_000_000, np.array([0.0, 1.0, 2.0, 10.0]), np.zeros(4), np.array([3.0, -3.0, -2.9, 0.0]))
    t = np.array([40, 60, 150, 600], dtype=np.int64) * 1_000_000
    near, ok = pair_poses(t, poses, "nearest", 100_000_000)
    assert ok.tolist() == [True, True, True, False]
    assert near[:3, 0].tolist() == [0.0, 1.0, 1.0]
    interp, ok = pair_poses(t, poses, "interpolate", 100_000_000)
    assert ok.tolist() == [True, True, True, False]
    assert interp[:3, 0] == pytest.approx([0.4, 0.6, 1.5])
    # yaw goes the short way round through +-pi
    mid = wrap_angle(3.0 + 0.4 * wrap_angle(-3.0 - 3.0))
    assert interp[0, 2] == pytest.approx(float(mid))


def test_clean_counts_nan_out_of_order_and_duplicates() -> None:
    rep = StageReport()
    p = clean_poses(
        np.array([30, 10, 20, 20, -1, 40], dtype=np.int64),
        np.array([3.0, 1.0, 2.0, 2.5, 0.0, np.nan]),
        np.zeros(6),
        np.zeros(6),
        rep,
    )
    assert p.t_ns.tolist() == [10, 20, 30] and p.x.tolist() == [1.0, 2.0, 3.0]
    assert rep.counters == {
        "invalid_timestamps_dropped": 1,
        "nan_poses_dropped": 1,
        "out_of_order_sorted": 3,  # 10, 20, 20 all arrived after 30
        "duplicate_timestamps_dropped": 1,
    }
    rep = StageReport()
    im = clean_images(np.arange(3), np.array([5, 3, 4], dtype=np.int64), np.zeros(3), None, rep)
    assert im.key.tolist() == [1, 2, 0] and rep.counters == {"out_of_order_sorted": 2}


def test_cut_trajectories_at_stops_reversals_and_gaps() -> None:
    # 4 Hz frames: forward 5 steps, stop 3 steps, forward 4, backwards 2, forward 3, then a 5 s gap, forward 3
    steps = [0.1] * 5 + [0.0] * 3 + [0.1] * 4 + [-0.1] * 2 + [0.1] * 3
    x = np.concatenate([[0.0], np.cumsum(steps)])
    t = np.arange(len(x), dtype=np.int64) * 250_000_000
    x = np.concatenate([x, x[-1] + 0.1 * np.arange(1, 4)])
    t = np.concatenate([t, t[-1] + 5_000_000_000 + np.arange(3) * 250_000_000])
    rep = StageReport()
    traj = cut_trajectories(t, x, np.zeros_like(x), np.zeros_like(x), np.zeros_like(t), motion=True, stop_speed_mps=0.01, max_gap_ns=375_000_000, min_frames=2, report=rep)
    runs = [traj[traj == k].size for k in range(traj.max() + 1)]
    assert runs == [6, 5, 4, 3]
    assert rep.counters["stationary_frames_dropped"] == 3  # two stopped frames + the one between the reversal steps
    # without motion splitting only the gap cuts
    traj = cut_trajectories(t, x, np.zeros_like(x), np.zeros_like(x), np.zeros_like(t), motion=False, stop_speed_mps=0.01, max_gap_ns=375_000_000, min_frames=2, report=StageReport())
    assert [traj[traj == k].size for k in range(traj.max() + 1)] == [len(steps) + 1, 3]


# --------------------------------------------------------------------------- split


def test_split_exact_per_block_seeded_and_per_recording() -> None:
    a = assign_splits(50, 0.6, 0, "aaaaaaaaaaaaaaaa")
    assert a.sum() == 30
    assert all(a[i : i + 5].sum() == 3 for i in range(0, 50, 5))
    assert np.array_equal(a, assign_splits(50, 0.6, 0, "aaaaaaaaaaaaaaaa"))
    assert not np.array_equal(a, assign_splits(50, 0.6, 1, "aaaaaaaaaaaaaaaa"))
    assert not np.array_equal(a, assign_splits(50, 0.6, 0, "bbbbbbbbbbbbbbbb"))
    # a prefix of blocks does not depend on what follows
    assert np.array_equal(assign_splits(10, 0.6, 0, "aaaaaaaaaaaaaaaa"), a[:10])
    assert ratio_fraction(0.75).denominator == 4 and assign_splits(8, 0.75, 3, "x").sum() == 6
    assert assign_splits(7, 0.0, 0, "x").sum() == 0 and assign_splits(7, 1.0, 0, "x").sum() == 7
    # one-trajectory recordings: about 60 % train over many recordings, not all or none
    singles = [assign_splits(1, 0.6, 0, f"{i:016x}")[0] for i in range(400)]
    assert 0.5 < np.mean(singles) < 0.7
