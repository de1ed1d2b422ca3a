"""Every reader decodes the same scene to the same frames; features of the stage."""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest

from tests.fixtures.decode_run import Decoded, decode
from tests.fixtures.recordings import (
    IMAGE_TOPIC,
    Scene,
    make_scene,
    mcap_to_db3,
    mcap_to_ros1,
    quaternion,
    write_mcap,
    write_processed,
    write_recon,
)

#: what decode says of the reference scene's 10 Hz camera sampled at 4 Hz
UNEVEN_10HZ = (
    "decode: the camera runs at 10 Hz, which is not a multiple of rate_hz = 4: the frames kept are 0.2-0.3 s apart "
    "instead of 0.25 s, so steps and waypoint labels are uneven; set decode.rate_hz to a divisor of the camera's rate "
    "(5 or 3.333)"
)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene()


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory, scene: Scene) -> tuple[Path, Decoded]:
    path = write_mcap(tmp_path_factory.mktemp("base") / "scene.mcap", scene)
    return path, decode(path, pose_pairing="nearest")  # the reference checks nearest pairing pose by pose


def _pose_close(a: Decoded, b: Decoded) -> None:
    for c in ("x", "y", "yaw"):
        assert np.allclose(a.col(c), b.col(c), atol=1e-6, rtol=0), c


# --------------------------------------------------------------------------- the reference


def test_mcap_reference_frames(base: tuple[Path, Decoded], scene: Scene) -> None:
    path, ref = base
    t = ref.table
    # move 8 s, stop 4 s, move 8 s, reverse 3 s, move 7 s at 4 Hz -> three trajectories
    assert ref.counters["trajectories"] == 3 and sorted(set(ref.col("trajectory"))) == [0, 1, 2]
    lengths = [ref.col("trajectory").count(k) for k in range(3)]
    assert all(abs(n - e) <= 2 for n, e in zip(lengths, (33, 33, 29))), lengths
    assert ref.counters["images_read"] == len(scene.image_t) and ref.counters["poses_read"] == len(scene.pose_t)
    assert ref.counters["stationary_frames_dropped"] > 20
    # frames run 0..n-1 per trajectory, timestamps strictly increase, ~4 Hz
    for k in range(3):
        rows = [i for i, v in enumerate(ref.col("trajectory")) if v == k]
        assert [ref.col("frame")[i] for i in rows] == list(range(len(rows)))
    ts = np.array(ref.col("timestamp_ns"))
    assert np.all(np.diff(ts) > 0)
    within = np.diff(ts)[np.diff(ts) < 1e9]
    assert np.allclose(within, 250e6, atol=51e6)
    # each frame is the image logged nearest its tick, with the nearest pose
    img_index = {int(v): i for i, v in enumerate(scene.image_t)}
    for row in range(0, t.num_rows, 7):
        i = img_index[ref.col("timestamp_ns")[row]]
        k = int(np.argmin(np.abs(scene.pose_t - scene.image_t[i])))
        assert ref.col("x")[row] == pytest.approx(scene.x[k], abs=1e-12)
        assert ref.col("yaw")[row] == pytest.approx(scene.yaw[k], abs=1e-12)
        pix = cv2.imdecode(np.frombuffer(ref.col("image")[row], np.uint8), cv2.IMREAD_COLOR)
        want = cv2.resize(scene.image(i), (160, 120), interpolation=cv2.INTER_AREA)
        assert pix.shape == (120, 160, 3) and np.abs(pix.astype(int) - want).mean() < 6
    assert set(ref.col("width")) == {160} and set(ref.col("orig_width")) == {320} and set(ref.col("orig_height")) == {240}
    assert set(ref.col("recording")) == {"0123456789abcdef"}
    splits = {k: ref.col("split")[ref.col("trajectory").index(k)] for k in range(3)}
    assert all(ref.col("split")[i] == splits[v] for i, v in enumerate(ref.col("trajectory")))
    # only kept images were decoded, in batches of at most 256 rows
    assert ref.report.info["images_decoded"] == t.num_rows
    assert ref.progress.total == t.num_rows and ref.progress.advanced == t.num_rows
    # the scene's 10 Hz camera is no multiple of rate_hz 4: the frames above lie 0.2 and 0.3 s apart, and decode says so
    assert ref.warnings == [UNEVEN_10HZ] and ref.counters["uneven_sampling"] == 1


# --------------------------------------------------------------------------- cross-format


def test_ros2_db3_and_ros1_bag_give_identical_frames(base: tuple[Path, Decoded], tmp_path: Path) -> None:
    path, ref = base
    db3 = mcap_to_db3(path, tmp_path / "bag2")
    for source in (db3, db3.parent, mcap_to_ros1(path, tmp_path / "scene.bag"), mcap_to_ros1(path, tmp_path / "lz4.bag", "lz4")):
        out = decode(source, pose_pairing="nearest")
        assert out.report.info["format"] == "rosbag"
        assert out.table.equals(ref.table), source
        assert out.warnings == [UNEVEN_10HZ]


def test_processed_folder_and_recon_hdf5_give_the_same_frames(base: tuple[Path, Decoded], tmp_path: Path) -> None:
    _, ref = base
    proc = decode(write_processed(tmp_path / "processed", ref.table))
    assert proc.report.info["format"] == "processed"
    assert proc.col("image") == ref.col("image")  # JPEGs at output size pass through unchanged
    _pose_close(proc, ref)
    for c in ("trajectory", "frame", "width", "height"):
        assert proc.col(c) == ref.col(c), c
    # the folder's timestamps are made up (i / processed_rate_hz): other content, so its
    # own split draw, with the same exact 3-of-5 counts and one split per trajectory
    for counter in ("train_trajectories", "test_trajectories"):
        assert proc.counters[counter] == ref.counters[counter]
    assert len(set(zip(proc.col("trajectory"), proc.col("split")))) == len(set(proc.col("trajectory")))
    assert set(proc.col("orig_width")) == {160}  # the folder's images are the source now
    assert np.all(np.diff(proc.col("timestamp_ns")) == 250_000_000)  # i / processed_rate_hz
    # yaw stored as [T, 1] works the same
    proc2 = decode(write_processed(tmp_path / "processed2", ref.table, yaw_2d=True))
    assert proc2.col("yaw") == proc.col("yaw")

    recon = decode(write_recon(tmp_path / "recon.h5", ref.table), trajectory_split="none")
    assert recon.report.info["format"] == "recon"
    assert recon.col("image") == ref.col("image")
    _pose_close(recon, ref)


def test_raw_image_encodings_decode_alike(scene: Scene, tmp_path: Path) -> None:
    short = make_scene(phases=(("move", 4.0),), width=160, height=120)
    outs = {}
    for enc in ("bgr8", "rgb8", "rgba8", "bgra8", "mono8", "mono16"):
        p = write_mcap(tmp_path / f"{enc}.mcap", short, image_kind="raw", encoding=enc, row_pad=3 if enc == "rgb8" else 0)
        outs[enc] = decode(p, jpeg_quality=95)
        assert outs[enc].report.info["image_type"] == "sensor_msgs/msg/Image"
        assert outs[enc].table.num_rows == 17
    for enc in ("rgb8", "rgba8", "bgra8"):
        assert outs[enc].col("image") == outs["bgr8"].col("image"), enc
    assert outs["mono16"].col("image") == outs["mono8"].col("image")
    assert "depth_encoded_images" not in outs["mono16"].counters
    # 16UC1 is what ROS names depth images: decoded as mono16 would be, and said so, counted per image
    depth = decode(write_mcap(tmp_path / "depth.mcap", short, image_kind="raw", encoding="16UC1"), jpeg_quality=95)
    assert depth.col("image") == outs["mono16"].col("image")
    assert depth.counters["depth_encoded_images"] == depth.report.info["images_decoded"] == depth.table.num_rows
    assert any("16UC1" in w and "set decode.image_topic to the colour camera" in w for w in depth.warnings)
    # pixels: the raw path sees the exact source image
    img_index = {int(v): i for i, v in enumerate(short.image_t)}
    for row in (0, 8, 16):
        i = img_index[outs["bgr8"].col("timestamp_ns")[row]]
        pix = cv2.imdecode(np.frombuffer(outs["bgr8"].col("image")[row], np.uint8), cv2.IMREAD_COLOR)
        assert np.abs(pix.astype(int) - short.image(i)).mean() < 3
        gray = cv2.imdecode(np.frombuffer(outs["mono8"].col("image")[row], np.uint8), cv2.IMREAD_COLOR)
        want = cv2.cvtColor(cv2.cvtColor(short.image(i), cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
        assert np.abs(gray.astype(int) - want).mean() < 3


def test_packed_yuv422_from_usb_cameras_decodes_to_the_colours(tmp_path: Path) -> None:
    """usb_cam / v4l2_camera publish "yuv422" (UYVY) and "yuv422_yuy2" (YUYV); they were unsupported encodings."""
    short = make_scene(phases=(("move", 4.0),), width=160, height=120)
    bgr = decode(write_mcap(tmp_path / "bgr8.mcap", short, image_kind="raw", encoding="bgr8"), jpeg_quality=95)
    pixels = lambda out: [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR).astype(int) for b in out.col("image")]  # noqa: E731
    want = pixels(bgr)
    for enc in ("yuv422", "uyvy", "yuv422_yuy2", "yuyv"):
        out = decode(write_mcap(tmp_path / f"{enc}.mcap", short, image_kind="raw", encoding=enc), jpeg_quality=95)
        assert out.col("timestamp_ns") == bgr.col("timestamp_ns"), enc
        got = pixels(out)
        # chroma shared by each pixel pair and 8-bit Y'CbCr: a few levels; UYVY read as YUYV is off by ~12
        assert max(np.abs(g - w).mean() for g, w in zip(got, want)) < 4, enc
    from stages.decode.messages import CorruptImageError, raw_to_bgr
    from stages.decode.sources.base import RawImage

    with pytest.raises(CorruptImageError, match="packs pixels in pairs, but the image is 161 pixels wide"):
        raw_to_bgr(RawImage(161, 2, "yuv422", 322, False, bytes(644)))


def test_png_and_pose_message_types(tmp_path: Path) -> None:
    short = make_scene(phases=(("move", 4.0),))
    ref = decode(write_mcap(tmp_path / "odom.mcap", short))
    png = decode(write_mcap(tmp_path / "png.mcap", short, image_format="png"))
    assert png.table.num_rows == ref.table.num_rows
    for a, b in zip(png.col("image"), ref.col("image")):
        pa_, pb = (cv2.imdecode(np.frombuffer(x, np.uint8), cv2.IMREAD_COLOR).astype(int) for x in (a, b))
        assert np.abs(pa_ - pb).mean() < 4
    for kind in ("pose_stamped", "pose_cov"):
        out = decode(write_mcap(tmp_path / f"{kind}.mcap", short, pose_type=kind, pose_topic="/pose"))
        assert out.report.info["pose_topic"] == "/pose"
        assert out.col("image") == ref.col("image")
        _pose_close(out, ref)


def test_interpolated_poses_header_timestamps_and_yaw_offset(scene: Scene, tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "s.mcap", scene, header_offset_ns=5_000_000)
    out = decode(path, pose_pairing="interpolate")
    t = np.array(out.col("timestamp_ns"))
    assert np.allclose(out.col("x"), np.interp(t, scene.pose_t, scene.x), atol=1e-9)
    assert np.allclose(out.col("yaw"), np.interp(t, scene.pose_t, scene.yaw), atol=1e-9)
    hdr = decode(path, timestamp_source="header")
    assert np.array_equal(np.array(hdr.col("timestamp_ns")), np.array(decode(path).col("timestamp_ns")) + 5_000_000)
    plain = decode(path, trajectory_split="none")
    # turned around, the robot drives backwards: the motion check would stop decode, so it only warns here
    off = decode(path, yaw_offset=math.pi, trajectory_split="none", motion_check="warn")
    assert any("implausible motion" in w and "backwards" in w for w in off.warnings)
    assert off.col("timestamp_ns") == plain.col("timestamp_ns")
    turned = np.angle(np.exp(1j * (np.array(plain.col("yaw")) + math.pi)))
    assert np.allclose(np.exp(1j * np.array(off.col("yaw"))), np.exp(1j * turned), atol=1e-12)
    assert all(-math.pi <= v < math.pi for v in off.col("yaw"))
    # the offset heading is the one "forward" is judged by: turned around, only the reversal moves forward
    moving = decode(path, yaw_offset=math.pi, motion_check="off")
    assert moving.counters["trajectories"] == 1
    assert 10 <= moving.table.num_rows <= 14  # the 3 s reversal at 4 Hz


def test_topic_detection_and_choice(scene: Scene, tmp_path: Path) -> None:
    from pipeline.errors import ConfigError

    short = make_scene(phases=(("move", 3.0),))
    path = write_mcap(tmp_path / "two.mcap", short, extra_image_topics=["/rear/compressed"], extra_pose_topics=["/gps_pose"])
    with pytest.raises(ConfigError) as err:
        decode(path)
    msg = str(err.value)
    assert "two.mcap" in msg and IMAGE_TOPIC in msg and "/rear/compressed" in msg and "decode.image_topic" in msg
    with pytest.raises(ConfigError, match=r"/odom.*/gps_pose|/gps_pose.*/odom"):
        decode(path, image_topic="/rear/compressed")
    out = decode(path, image_topic="/rear/compressed", pose_topic="/gps_pose")
    assert out.report.info["image_topic"] == "/rear/compressed" and out.table.num_rows == 13
    with pytest.raises(ConfigError, match="not a image topic|is a nav_msgs/msg/Odometry topic"):
        decode(path, image_topic="/odom", pose_topic="/odom")


def test_batches_stream_in_bounded_sizes_and_only_kept_images_are_decoded(tmp_path: Path) -> None:
    long = make_scene(phases=(("move", 40.0),), width=160, height=120)
    path = write_mcap(tmp_path / "long.mcap", long)
    out = decode(path, rate_hz=None, segment_frames="off")
    assert out.table.num_rows == len(long.image_t) == 400
    assert [b.num_rows for b in out.batches] == [256, 144]
    assert out.col("trajectory") == [0] * 400 and out.col("frame") == list(range(400))
    sampled = decode(path)
    assert sampled.table.num_rows == 161 and sampled.report.info["images_decoded"] == 161


def test_split_is_exact_per_block_of_trajectories(tmp_path: Path) -> None:
    phases = []
    for _ in range(10):
        phases += [("move", 2.0), ("stop", 1.0)]
    sc = make_scene(phases=phases, image_hz=8.0, width=64, height=48)
    path = write_mcap(tmp_path / "many.mcap", sc)
    out = decode(path, image_width=64, image_height=48)
    assert out.counters["trajectories"] == 10
    assert out.counters["train_trajectories"] == 6 and out.counters["test_trajectories"] == 4
    first = {k: out.col("split")[out.col("trajectory").index(k)] for k in range(10)}
    assert [first[k] for k in range(5)].count("train") == 3
    again = decode(path, image_width=64, image_height=48)
    assert again.col("split") == out.col("split")
    other = decode(path, image_width=64, image_height=48, split_seed=7)
    assert other.counters["train_trajectories"] == 6
    ratio = decode(path, image_width=64, image_height=48, split_train_ratio=0.8)
    assert ratio.counters["train_trajectories"] == 8


def _foxglove_mcap(path: Path, sc: Scene, replace_image: dict[int, bytes] | None = None) -> Path:
    """``sc`` as Foxglove JSON messages; ``replace_image`` {frame index: message bytes} writes those instead."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        img_s = w.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
        pose_s = w.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        img_c = w.register_channel("/cam", "json", img_s)
        pose_c = w.register_channel("/pose", "json", pose_s)
        events = [(int(t), 0, i) for i, t in enumerate(sc.image_t)] + [(int(t), 1, k) for k, t in enumerate(sc.pose_t)]
        for t, kind, i in sorted(events):
            ts = {"sec": t // 10**9, "nsec": t % 10**9}
            if kind == 0:
                msg = {"timestamp": ts, "frame_id": "cam", "format": "jpeg", "data": base64.b64encode(sc.jpeg(i)).decode()}
                data = (replace_image or {}).get(i, json.dumps(msg).encode())
                w.add_message(img_c, log_time=t, data=data, publish_time=t)
            else:
                msg = {
                    "timestamp": ts,
                    "frame_id": "odom",
                    "pose": {"position": {"x": sc.x[i], "y": sc.y[i], "z": 0.0}, "orientation": quaternion(float(sc.yaw[i]))},
                }
                w.add_message(pose_c, log_time=t, data=json.dumps(msg).encode(), publish_time=t)
        w.finish()
    return path


def test_foxglove_json_mcap(tmp_path: Path) -> None:
    short = make_scene(phases=(("move", 4.0),))
    ref = decode(write_mcap(tmp_path / "ros.mcap", short))
    fox = decode(_foxglove_mcap(tmp_path / "fox.mcap", short))
    assert fox.report.info["image_type"] == "foxglove.CompressedImage"
    assert fox.col("image") == ref.col("image")
    _pose_close(fox, ref)
    assert fox.col("timestamp_ns") == ref.col("timestamp_ns")


def test_output_schema_is_the_frames_schema(base: tuple[Path, Decoded]) -> None:
    from schemas.frames import FRAMES
    from stages.decode import DecodeStage

    assert DecodeStage.output is FRAMES and DecodeStage.inputs == () and DecodeStage.name == "decode"
    assert base[1].table.schema.equals(FRAMES.arrow)
    assert isinstance(base[1].batches[0], pa.RecordBatch)


def test_sim_recording_decodes_alike_in_every_bag_format(tmp_path: Path) -> None:
    """A simulator recording (when ``sim`` is available): one trajectory per driven leg, in all formats."""
    generate = pytest.importorskip("sim.generate")
    from sim.config import SimConfig
    from sim.recorder import read_metadata

    cfg = SimConfig(recordings_per_scene=1, trajectories_per_scene=3, leg_min_s=4.0, leg_max_s=6.0, workers=1)
    path = generate.generate_dataset(tmp_path / "sim", scenes="A", seed=0, config=cfg)["A"][0]
    ref = decode(path)
    legs = json.loads(read_metadata(path)["legs_ns_json"])
    assert ref.counters["trajectories"] == len(legs) == 3
    for k, (start, end) in enumerate(legs):
        ts = [t for t, tr in zip(ref.col("timestamp_ns"), ref.col("trajectory")) if tr == k]
        assert start - 300_000_000 <= min(ts) and max(ts) <= end + 300_000_000, k
    assert decode(mcap_to_db3(path, tmp_path / "simbag")).table.equals(ref.table)
    assert decode(mcap_to_ros1(path, tmp_path / "sim.bag")).table.equals(ref.table)
    proc = decode(write_processed(tmp_path / "simproc", ref.table))
    assert proc.col("image") == ref.col("image") and proc.col("trajectory") == ref.col("trajectory")
    _pose_close(proc, ref)
