"""Damaged and unusual recordings: clear errors, and nothing readable lost.

Each test breaks a file itself (cuts it, flips bytes, drops a topic) and
checks both the message and that the valid part decodes as before.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import ConfigError, SourceError
from tests.fixtures.decode_run import Decoded, decode
from tests.fixtures.recordings import (
    IMAGE_TOPIC,
    Scene,
    make_scene,
    mcap_to_db3,
    mcap_to_ros1,
    write_mcap,
    write_processed,
    write_recon,
)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene()


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory, scene: Scene) -> tuple[Path, Decoded]:
    path = write_mcap(tmp_path_factory.mktemp("bad") / "scene.mcap", scene)
    return path, decode(path)


def _cut(src: Path, dst: Path, fraction: float = 0.5) -> int:
    data = src.read_bytes()
    n = int(len(data) * fraction)
    dst.write_bytes(data[:n])
    return n


def _assert_prefix(part: Decoded, ref: Decoded, spare: int = 3) -> int:
    """The first rows of a partial decode equal the full decode's (the last few may pair differently)."""
    n = part.table.num_rows - spare
    assert n > 20
    for c in ("image", "x", "y", "yaw", "timestamp_ns", "trajectory", "frame"):
        assert part.col(c)[:n] == ref.col(c)[:n], c
    return n


# --------------------------------------------------------------------------- truncation


def test_truncated_mcap_keeps_the_readable_half(base: tuple[Path, Decoded], tmp_path: Path) -> None:
    path, ref = base
    half = tmp_path / "half.mcap"
    size = _cut(path, half)
    out = decode(half)
    _assert_prefix(out, ref)
    assert ref.table.num_rows * 0.35 < out.table.num_rows < ref.table.num_rows * 0.65
    assert out.counters["messages_lost"] >= 1
    assert out.report.info["truncated_at_byte"] == size
    (warning,) = [w for w in out.warnings if "truncated" in w]
    assert warning.startswith("half.mcap:") and f"truncated at byte {size}" in warning
    assert "messages were recovered" in warning and "lost" in warning
    assert f"{out.report.info['last_readable_log_time_ns']} ns" in warning


def test_mcap_cut_at_a_record_boundary_and_inside_the_header(base: tuple[Path, Decoded], tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path, ref = base
    cut = tmp_path / "cut.mcap"
    _cut(path, cut, 0.8)
    out = decode(cut)
    _assert_prefix(out, ref)
    # cut exactly where a chunk starts: nothing is half-read, so nothing is counted lost
    with open(path, "rb") as f:
        start = make_reader(f).get_summary().chunk_indexes[3].chunk_start_offset
    clean = tmp_path / "clean.mcap"
    clean.write_bytes(path.read_bytes()[:start])
    out = decode(clean)
    _assert_prefix(out, ref)
    assert out.counters.get("messages_lost", 0) == 0
    assert any(f"ends at byte {start} without its end-of-data record" in w for w in out.warnings)
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(path.read_bytes()[:12])
    with pytest.raises(SourceError, match=r"tiny\.mcap.*no messages"):
        decode(tiny)


def test_truncated_ros1_bag_is_read_record_by_record(base: tuple[Path, Decoded], tmp_path: Path) -> None:
    path, ref = base
    bag = mcap_to_ros1(path, tmp_path / "full.bag", chunk_threshold=200_000)
    half = tmp_path / "half.bag"
    size = _cut(bag, half)
    out = decode(half)
    _assert_prefix(out, ref)
    assert any("record by record" in w for w in out.warnings)
    (warning,) = [w for w in out.warnings if "truncated at byte" in w]
    assert f"truncated at byte {size}" in warning and "later chunks" in warning
    # the estimate is in the right range: about half of the 1200 messages are gone
    assert 300 < out.counters["messages_lost"] < 900
    # an unindexed bag that does not end in .bag (rosbag record's .bag.active) reads the same
    active = tmp_path / "rec.bag.active"
    active.write_bytes(bag.read_bytes())
    assert decode(active).table.equals(ref.table)
    # a bz2 bag cut short too
    bz = mcap_to_ros1(path, tmp_path / "bz.bag", "bz2", chunk_threshold=200_000)
    _cut(bz, tmp_path / "bzhalf.bag")
    _assert_prefix(decode(tmp_path / "bzhalf.bag"), ref, spare=10)


def test_truncated_db3_recovers_rows_and_counts_the_lost(base: tuple[Path, Decoded], tmp_path: Path) -> None:
    path, ref = base
    db3 = mcap_to_db3(path, tmp_path / "bag2")
    half = tmp_path / "half.db3"
    _cut(db3, half)
    out = decode(half)
    _assert_prefix(out, ref)
    read = out.report.info["messages_read"]
    assert out.counters["messages_lost"] == 1200 - read
    assert any(f"declares 1200 messages, so {1200 - read} are lost" in w for w in out.warnings)


# --------------------------------------------------------------------------- damaged payloads


def _chunk_around(path: Path, at: int):  # type: ignore[no-untyped-def]
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    return next((c for c in chunks if c.chunk_start_offset <= at < c.chunk_start_offset + c.chunk_length), None)


def _clear_chunk_crc(path: Path, data: bytearray, at: int, missing_ok: bool = False) -> None:
    """Set the CRC of ``path``'s chunk holding byte ``at`` to 0 ("not computed") in ``data``, an edit of it."""
    chunk = _chunk_around(path, at)
    if chunk is None and missing_ok:
        return
    start = chunk.chunk_start_offset
    data[start + 9 + 24 : start + 9 + 28] = bytes(4)


def test_a_chunk_failing_its_crc_is_dropped_counted_and_warned(scene: Scene, tmp_path: Path) -> None:
    """One flipped bit inside a chunk's data: none of its messages is used, in either pass."""
    plain = write_mcap(tmp_path / "plain.mcap", scene, chunk_size=200_000, compression="none")
    data = bytearray(plain.read_bytes())
    chunk = _chunk_around(plain, len(data) // 2)
    lo, hi = chunk.message_start_time, chunk.message_end_time
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0x10
    bad = tmp_path / "crc.mcap"
    bad.write_bytes(bytes(data))
    out = decode(bad)
    assert out.counters["crc_mismatches"] == 1
    in_chunk = sum(1 for _ in _messages_in(plain, chunk))
    assert out.counters["messages_lost"] == in_chunk > 0
    assert any(
        f"the chunk at byte {chunk.chunk_start_offset} (log times {lo}..{hi} ns) fails its CRC check; "
        f"its {in_chunk} messages were dropped" in w
        for w in out.warnings
    )
    kept = out.col("timestamp_ns")
    assert not [t for t in kept if lo <= t <= hi]  # nothing from the damaged chunk
    good = decode(plain)
    outside = {t for t in good.col("timestamp_ns") if t < lo - 300_000_000 or t > hi + 300_000_000}
    assert outside <= set(kept)
    for t, img, x in zip(out.col("timestamp_ns"), out.col("image"), out.col("x")):  # both passes agree
        if t in outside:
            k = good.col("timestamp_ns").index(t)
            assert (img, x) == (good.col("image")[k], good.col("x")[k])


def _messages_in(path: Path, chunk):  # type: ignore[no-untyped-def]
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _s, _c, m in make_reader(f).iter_messages():
            if chunk.message_start_time <= m.log_time <= chunk.message_end_time:
                yield m


def test_corrupt_image_payload_is_skipped_counted_and_cuts_the_trajectory(scene: Scene, tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "plain.mcap", scene, compression="none")
    ref = decode(path)
    # damage the image of the 10th kept frame of trajectory 0
    victim_t = ref.col("timestamp_ns")[10]
    i = int(np.flatnonzero(scene.image_t == victim_t)[0])
    data = bytearray(path.read_bytes())
    at = data.find(scene.jpeg(i))
    assert at > 0
    data[at + 2 : at + 200] = bytes(198)  # wipe the JPEG header segments
    _clear_chunk_crc(path, data, at)  # a writer that computes no CRC: only the decoder can notice
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    out = decode(bad)
    assert out.counters["corrupt_images"] == 1
    assert "crc_mismatches" not in out.counters
    assert victim_t not in out.col("timestamp_ns")
    assert out.table.num_rows == ref.table.num_rows - 1
    keep = [k for k, t in enumerate(ref.col("timestamp_ns")) if t != victim_t]
    for c in ("image", "x", "y", "yaw", "timestamp_ns", "split"):
        assert out.col(c) == [ref.col(c)[k] for k in keep], c
    # the trajectory was cut at the bad frame: 0..9, then a new trajectory from the next frame
    assert out.col("trajectory")[:12] == [0] * 10 + [1, 1]
    assert out.col("frame")[9:12] == [9, 0, 1]
    assert out.counters["trajectories"] == 4
    (warning,) = [w for w in out.warnings if "were skipped" in w]
    assert "flipped.mcap" in warning and "1 images" in warning and str(victim_t) in warning


def test_raw_image_with_a_short_buffer_is_corrupt(tmp_path: Path) -> None:
    short = make_scene(phases=(("move", 3.0),), width=64, height=48)
    path = write_mcap(tmp_path / "raw.mcap", short, image_kind="raw", compression="none")
    ref = decode(path, image_width=64, image_height=48)
    # shrink the declared length of one image's data array (the last CDR field) by 100 bytes
    data = bytearray(path.read_bytes())
    from tests.fixtures.recordings import raw_bytes

    victim_t = ref.col("timestamp_ns")[4]
    i = int(np.flatnonzero(short.image_t == victim_t)[0])
    blob, _ = raw_bytes(short.image(i), "bgr8")
    at = data.find(blob)
    assert data[at - 4 : at] == len(blob).to_bytes(4, "little")
    data[at - 4 : at] = (len(blob) - 100).to_bytes(4, "little")
    _clear_chunk_crc(path, data, at)
    bad = tmp_path / "short.mcap"
    bad.write_bytes(bytes(data))
    out = decode(bad, image_width=64, image_height=48)
    assert out.counters["corrupt_images"] == 1
    assert victim_t not in out.col("timestamp_ns") and out.table.num_rows == ref.table.num_rows - 1
    (warning,) = [w for w in out.warnings if "were skipped" in w]
    assert f"{len(blob) - 100} data bytes" in warning and "64x48" in warning


def test_undecompressable_chunk_loses_exactly_its_messages(scene: Scene, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path = write_mcap(tmp_path / "z.mcap", scene, compression="zstd", chunk_size=200_000)
    ref = decode(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunk = summary.chunk_indexes[2]
    in_chunk = sum(
        1
        for m in make_reader(open(path, "rb")).iter_messages()
        if chunk.message_start_time <= m[2].log_time <= chunk.message_end_time
    )
    data = bytearray(path.read_bytes())
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[mid : mid + 64] = bytes(64)
    bad = tmp_path / "badchunk.mcap"
    bad.write_bytes(bytes(data))
    out = decode(bad)
    assert out.counters["chunks_lost"] == 1
    assert out.counters["messages_lost"] == in_chunk
    (warning,) = [w for w in out.warnings if "does not decompress" in w]
    assert f"byte {chunk.chunk_start_offset}" in warning and f"{in_chunk} messages" in warning
    # frames outside the chunk's time span are all still there
    lo, hi = chunk.message_start_time, chunk.message_end_time
    outside = [t for t in ref.col("timestamp_ns") if t < lo - 200_000_000 or t > hi + 200_000_000]
    assert set(outside) <= set(out.col("timestamp_ns"))


# --------------------------------------------------------------------------- topics


def test_missing_pose_topic_lists_the_topics(tmp_path: Path) -> None:
    short = make_scene(phases=(("move", 3.0),))
    path = write_mcap(tmp_path / "nopose.mcap", short, with_poses=False, imu_topic="/imu")
    with pytest.raises(SourceError) as err:
        decode(path)
    msg = str(err.value)
    assert "nopose.mcap" in msg and "no pose topic" in msg
    assert IMAGE_TOPIC in msg and "/imu (sensor_msgs/msg/Imu, 30 messages)" in msg and "nav_msgs/msg/Odometry" in msg
    with pytest.raises(SourceError, match=r"pose topic '/odometry' is not in the recording.*/imu"):
        decode(path, pose_topic="/odometry")
    # the same when the file has no summary (cut short): topics found by the scan are listed
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 3 // 4])
    with pytest.raises(SourceError, match=r"cut\.mcap: no pose topic.*/imu"):
        decode(tmp_path / "cut.mcap")


def test_ambiguous_topics_in_a_cut_file_ask_the_user(tmp_path: Path) -> None:
    short = make_scene(phases=(("move", 3.0),))
    path = write_mcap(tmp_path / "two.mcap", short, extra_image_topics=["/rear/compressed"])
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 3 // 4])
    with pytest.raises(ConfigError, match=r"2 image topics.*/rear/compressed.*decode.image_topic"):
        decode(tmp_path / "cut.mcap")
    assert decode(tmp_path / "cut.mcap", image_topic="/rear/compressed").table.num_rows > 5


# --------------------------------------------------------------------------- timestamps and poses


def test_out_of_order_file_is_sorted_and_counted(scene: Scene, base: tuple[Path, Decoded], tmp_path: Path) -> None:
    _, ref = base
    out = decode(write_mcap(tmp_path / "shuffled.mcap", scene, reverse_windows=7))
    assert out.counters["out_of_order_sorted"] > 500
    assert any("arrived out of time order" in w for w in out.warnings)
    assert out.table.equals(ref.table)


def test_nan_poses_are_dropped_and_counted(scene: Scene, base: tuple[Path, Decoded], tmp_path: Path) -> None:
    _, ref = base
    sc = make_scene()
    bad = list(range(40, 400, 37))
    sc.x[bad] = np.nan
    sc.yaw[bad[::2]] = np.nan
    out = decode(write_mcap(tmp_path / "nan.mcap", sc))
    assert out.counters["nan_poses_dropped"] == len(bad)
    assert any(f"{len(bad)} poses on /odom have a NaN" in w for w in out.warnings)
    assert np.all(np.isfinite(out.col("x"))) and np.all(np.isfinite(out.col("yaw")))
    assert out.col("image") == ref.col("image")
    assert np.allclose(out.col("x"), ref.col("x"), atol=0.02)  # at worst the neighbouring pose, 1/30 s away


def test_header_timestamps_out_of_order_and_unset(tmp_path: Path) -> None:
    """With timestamp_source=header, zero stamps are dropped and late stamps sorted."""
    short = make_scene(phases=(("move", 6.0),))
    path = write_mcap(tmp_path / "hdr.mcap", short, header_offset_ns=-short.image_t[0] + 1_000_000_000)
    out = decode(path, timestamp_source="header")
    assert out.table.num_rows == decode(path).table.num_rows
    zero = write_mcap(tmp_path / "zero.mcap", short, header_offset_ns=-short.image_t[0])  # first stamps are 0
    z = decode(zero, timestamp_source="header")
    assert z.counters["invalid_timestamps_dropped"] == 2  # the first image and the first pose
    assert z.table.num_rows >= out.table.num_rows - 1


def test_images_without_a_near_pose(tmp_path: Path) -> None:
    # poses for the first half only: the rest is dropped, counted and warned about
    half = make_scene(phases=(("move", 6.0),))
    half.pose_t = half.pose_t[: len(half.pose_t) // 2]
    out = decode(write_mcap(tmp_path / "halfpose.mcap", half))
    last_pose = int(half.pose_t[-1])
    t = np.array(out.col("timestamp_ns"))
    assert out.table.num_rows > 0 and t.max() <= last_pose + 100_000_000
    sampled = out.counters["frames_sampled"]
    assert out.counters["images_without_pose"] == sampled - out.table.num_rows
    assert any("no pose within max_pose_gap_s" in w for w in out.warnings)
    # 2 Hz poses, 4 Hz frames: every other frame has no pose within 0.1 s. The frames left are 0.5 s
    # apart, and joining them would pass a 2 Hz trajectory off as 4 Hz, so each is cut off alone
    short = make_scene(phases=(("move", 6.0),), pose_hz=2.0)
    path = write_mcap(tmp_path / "slowpose.mcap", short)
    with pytest.raises(SourceError, match=r"0 usable frames: .* \d+ had no pose within max_pose_gap_s=0\.1 s \(raise decode\.max_pose_gap_s"):
        decode(path)
    bridged = decode(path, max_pose_gap_s=0.5)
    assert bridged.counters.get("images_without_pose", 0) == 0
    t, traj = np.array(bridged.col("timestamp_ns")), np.array(bridged.col("trajectory"))
    steps = np.diff(t)[traj[1:] == traj[:-1]]
    assert len(steps) > 10 and np.allclose(steps, 250_000_000, atol=50_000_000)  # 4 Hz ticks on 10 Hz images
    far = make_scene(phases=(("move", 6.0),))
    far.pose_t = far.pose_t + 60_000_000_000
    with pytest.raises(SourceError, match=r"none of the \d+ sampled images .* has a pose on /odom within max_pose_gap_s"):
        decode(write_mcap(tmp_path / "far.mcap", far))


# --------------------------------------------------------------------------- empty and wrong files


def test_empty_and_unknown_files_are_errors_naming_the_file(tmp_path: Path) -> None:
    for name in ("empty.mcap", "empty.bag", "empty.db3", "empty.h5"):
        (tmp_path / name).write_bytes(b"")
        with pytest.raises(SourceError, match=rf"{name}: the recording is empty"):
            decode(tmp_path / name)
        with pytest.raises(SourceError, match=rf"{name}.*empty"):
            decode(tmp_path / name, format={"empty.mcap": "mcap", "empty.bag": "rosbag", "empty.db3": "rosbag", "empty.h5": "recon"}[name])
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(SourceError, match=r"notes\.txt: unknown recording type"):
        decode(tmp_path / "notes.txt")
    (tmp_path / "fake.mcap").write_text("hello")
    with pytest.raises(SourceError, match=r"fake\.mcap.*not a valid \.mcap"):
        decode(tmp_path / "fake.mcap")
    with pytest.raises(SourceError, match="not found"):
        decode(tmp_path / "missing.mcap")


def test_mcap_without_messages_and_without_images(tmp_path: Path) -> None:
    from mcap_ros2.writer import Writer

    p = tmp_path / "nothing.mcap"
    with open(p, "wb") as f:
        Writer(f).finish()
    with pytest.raises(SourceError, match=r"nothing\.mcap: the recording contains no messages"):
        decode(p)
    short = make_scene(phases=(("move", 3.0),))
    short.image_t = short.image_t[:0]
    with pytest.raises(SourceError, match=r"noimages\.mcap: no image topic"):
        decode(write_mcap(tmp_path / "noimages.mcap", short))


def test_processed_folder_problems(base: tuple[Path, Decoded], tmp_path: Path) -> None:
    _, ref = base
    root = write_processed(tmp_path / "proc", ref.table)
    good = decode(root)

    class Evil:
        def __reduce__(self):  # noqa: ANN204
            import os

            return (os.system, ("echo pwned > /tmp/hyperdcm_pwned",))

    (root / "scene_1" / "traj_data.pkl").write_bytes(pickle.dumps({"position": Evil(), "yaw": [0.0]}))
    (root / "scene_2" / "5.jpg").unlink()
    out = decode(root)
    assert not Path("/tmp/hyperdcm_pwned").exists()
    assert out.counters["trajectories_unreadable"] == 1 and out.counters["images_missing"] == 1
    assert any("scene_1/traj_data.pkl" in w and "not allowed" in w for w in out.warnings)
    assert any("scene_2" in w and "missing" in w for w in out.warnings)
    n0 = ref.col("trajectory").count(0)
    assert out.col("image")[:n0] == good.col("image")[:n0]  # trajectory 0 untouched
    empty = tmp_path / "emptyproc"
    empty.mkdir()
    with pytest.raises(SourceError, match=r"emptyproc.*neither a ROS 2 bag .* nor a NoMaD processed folder"):
        decode(empty)
    with pytest.raises(SourceError, match=r"emptyproc: no traj_data\.pkl"):
        decode(empty, format="processed")


def test_recon_problems(base: tuple[Path, Decoded], tmp_path: Path) -> None:
    import h5py

    _, ref = base
    path = write_recon(tmp_path / "r.h5", ref.table)
    with pytest.raises(SourceError, match=r"r\.h5: no dataset 'images/rgb_right'; datasets in the file: .*jackal/yaw"):
        decode(path, hdf5_image_key="images/rgb_right")
    with h5py.File(path, "a") as f:
        ds = f["images/rgb_left"]
        ds[3] = np.frombuffer(b"\xff\xd8\xff garbage", np.uint8)
    out = decode(path, trajectory_split="none")
    assert out.counters["corrupt_images"] == 1 and out.table.num_rows == ref.table.num_rows - 1
    assert out.col("image")[:3] == ref.col("image")[:3]
    half = tmp_path / "half.h5"
    _cut(path, half)
    with pytest.raises(SourceError, match=r"half\.h5"):
        decode(half)


def test_damaged_record_header_resyncs_to_the_next_chunk(scene: Scene, tmp_path: Path) -> None:
    """A flipped length field in the middle of a complete file: skip to the next chunk, count from the summary."""
    from mcap.reader import make_reader

    path = write_mcap(tmp_path / "z.mcap", scene, chunk_size=200_000)
    ref = decode(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunk = summary.chunk_indexes[2]
    total = summary.statistics.message_count
    data = bytearray(path.read_bytes())
    at = chunk.chunk_start_offset
    assert data[at] == 0x06
    data[at + 1 : at + 9] = (2**40).to_bytes(8, "little")  # absurd record length
    bad = tmp_path / "badlen.mcap"
    bad.write_bytes(bytes(data))
    out = decode(bad)
    assert out.counters["damaged_records"] == 1
    nxt = summary.chunk_indexes[3].chunk_start_offset
    assert any(f"record at byte {at} is damaged" in w and f"skipped up to the next chunk" in w and f"..{nxt}" in w for w in out.warnings)
    read = out.report.info["messages_read"]
    assert out.counters["messages_lost"] == total - read > 0
    assert any(f"the summary declares {total} messages" in w for w in out.warnings)
    lo, hi = chunk.message_start_time, chunk.message_end_time
    outside = [t for t in ref.col("timestamp_ns") if t < lo - 200_000_000 or t > hi + 200_000_000]
    assert set(outside) <= set(out.col("timestamp_ns"))


def test_unsupported_raw_encoding_is_an_error_naming_it(tmp_path: Path) -> None:
    short = make_scene(phases=(("move", 3.0),), width=64, height=48)
    path = write_mcap(tmp_path / "raw.mcap", short, image_kind="raw", compression="none")
    data = path.read_bytes()
    assert data.count(b"bgr8\x00") >= len(short.image_t)
    bad = tmp_path / "nv12.mcap"
    edited = bytearray(data.replace(b"bgr8\x00", b"nv12\x00"))
    for at in range(0, len(edited), 50_000):
        _clear_chunk_crc(path, edited, min(at, len(edited) - 1), missing_ok=True)
    bad.write_bytes(bytes(edited))
    with pytest.raises(SourceError, match=r"nv12\.mcap: no image on /camera/image_raw can be decoded: raw image encoding 'nv12' is not supported \(supported: rgb8, bgr8"):
        decode(bad, image_width=64, image_height=48)


def test_recon_data_from_outside_the_file_is_refused(base: tuple[Path, Decoded], tmp_path: Path) -> None:
    """External links, external raw storage, virtual datasets and absurd declared sizes never get read."""
    import h5py

    _, ref = base
    secret = tmp_path / "secret.bin"
    secret.write_bytes(np.arange(20, dtype=np.float64).tobytes())
    outside = tmp_path / "outside.h5"
    with h5py.File(outside, "w") as f:
        f.create_dataset("x", data=np.zeros((5, 2)))

    def hostile(name: str, build) -> Path:  # type: ignore[no-untyped-def]
        path = write_recon(tmp_path / f"{name}.h5", ref.table)
        with h5py.File(path, "a") as f:
            del f["jackal/position"]
            build(f)
        return path

    cases = {
        "elink": (lambda f: f.__setitem__("jackal/position", h5py.ExternalLink(str(outside), "/x")), r"'jackal/position' is an external link to .*outside\.h5:/x"),
        "extstore": (lambda f: f.create_dataset("jackal/position", (10, 2), "f8", external=[(str(secret), 0, 160)]), r"'jackal/position' keeps its raw data in external file\(s\) \(.*secret\.bin\)"),
        "virtual": (
            lambda f: f.create_virtual_dataset("jackal/position", _layout(outside)),
            r"'jackal/position' is a virtual dataset",
        ),
        "huge": (lambda f: f.create_dataset("jackal/position", (10**9, 2), "f8"), r"'jackal/position' declares shape \(1000000000, 2\) .* in a file of \d+ bytes"),
    }
    for name, (build, message) in cases.items():
        path = hostile(name, build)
        with pytest.raises(SourceError, match=rf"{name}\.h5: {message}"):
            decode(path)
    # a soft link inside the file is fine when it ends inside the file
    path = write_recon(tmp_path / "soft.h5", ref.table)
    with h5py.File(path, "a") as f:
        f.move("jackal/position", "jackal/pos_real")
        f["jackal/position"] = h5py.SoftLink("/jackal/pos_real")
    assert decode(path, trajectory_split="none").col("x") == decode(write_recon(tmp_path / "plain.h5", ref.table), trajectory_split="none").col("x")


def _layout(outside: Path):  # type: ignore[no-untyped-def]
    import h5py

    layout = h5py.VirtualLayout((5, 2), "f8")
    layout[:] = h5py.VirtualSource(str(outside), "x", (5, 2))
    return layout


def _claiming(size: tuple[int, int], kind: str, real: bytes) -> bytes:
    """``real`` (a small JPEG) or a PNG/WebP header, patched to declare ``size`` pixels."""
    import struct

    w, h = size
    if kind == "jpeg":
        data = bytearray(real)
        i = 2
        while not (0xC0 <= data[i + 1] <= 0xCF and data[i + 1] not in (0xC4, 0xC8, 0xCC)):
            i += 2 + ((data[i + 2] << 8) | data[i + 3])
        data[i + 5 : i + 9] = struct.pack(">HH", h, w)
        return bytes(data)
    if kind == "png":
        return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0) + b"\0" * 64
    return b"RIFF" + b"\0" * 4 + b"WEBPVP8X" + b"\0" * 8 + (w - 1).to_bytes(3, "little") + (h - 1).to_bytes(3, "little") + b"\0" * 64


def test_image_bombs_are_refused_from_the_header(base: tuple[Path, Decoded], tmp_path: Path) -> None:
    """A 65500x65500 JPEG header or a 20000x20000 PNG in a few KB: skipped unread, counted, warned about."""
    _, ref = base
    root = write_processed(tmp_path / "proc", ref.table)
    first = sorted((root / "scene_0").glob("*.jpg"), key=lambda p: int(p.stem))
    real = first[0].read_bytes()
    bombs = {first[3]: ((65500, 65500), "jpeg"), first[5]: ((20000, 20000), "png"), first[7]: ((16383, 16383), "webp")}
    for path, (size, kind) in bombs.items():
        path.write_bytes(_claiming(size, kind, real))
    out = decode(root, trajectory_split="none")
    assert out.counters["images_too_large"] == 3 and out.counters["corrupt_images"] == 3
    warned = [w for w in out.warnings if "more than decode.max_image_megapixels = 64" in w]
    assert {next(s for s in ("65500x65500", "20000x20000", "16383x16383") if s in w) for w in warned} == {"65500x65500", "20000x20000", "16383x16383"}
    assert out.report.info["images_decoded"] == ref.table.num_rows - 3  # none of them was decoded
    # the cap is a setting: the 160x120 frames (0.0192 MP) pass 0.02 and are all refused at 0.019
    assert decode(root, trajectory_split="none", max_image_megapixels=0.02).counters["images_too_large"] == 3
    with pytest.raises(SourceError, match=r"proc: none of the \d+ kept images .* decodes \(the image declares 160x120 pixels"):
        decode(root, trajectory_split="none", max_image_megapixels=0.019)


# --------------------------------------------------------------------------- damaged messages


def test_poses_that_do_not_deserialise_are_counted_warned_and_skipped_in_every_ros_format(
    base: tuple[Path, Decoded], scene: Scene, tmp_path: Path
) -> None:
    """One odometry message in ten cut short: the frames still decode, and the report says how many poses were lost where."""
    from tests.fixtures.recordings import POSE_TOPIC, damage_messages

    path, ref = base
    damaged = tmp_path / "damaged.mcap"
    cut = damage_messages(path, damaged, POSE_TOPIC, every=10)
    assert cut == len(range(5, len(scene.pose_t), 10)) and cut > 3
    sources = {
        "mcap": damaged,
        "db3": mcap_to_db3(damaged, tmp_path / "bag2"),
        "ros1": mcap_to_ros1(damaged, tmp_path / "scene.bag", keep_undecodable=True),
        "ros1 lz4": mcap_to_ros1(damaged, tmp_path / "lz4.bag", "lz4", keep_undecodable=True),
    }
    for name, source in sources.items():
        out = decode(source)
        assert out.counters["corrupt_poses"] == cut, name
        assert out.counters["poses_read"] == ref.counters["poses_read"] - cut, name
        warned = [w for w in out.warnings if POSE_TOPIC in w]
        assert len(warned) == 1 and f"{cut} messages on {POSE_TOPIC} do not deserialise and were skipped" in warned[0], (name, out.warnings)
        # the images are untouched and every frame still has a pose from its neighbours
        assert out.counters["images_read"] == ref.counters["images_read"], name
        assert abs(out.table.num_rows - ref.table.num_rows) <= 2, name
        assert np.allclose(out.col("x")[:20], ref.col("x")[:20], atol=0.02), name
