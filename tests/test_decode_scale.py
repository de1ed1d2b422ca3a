"""Decode's memory must not grow faster with the recording than its few bytes per frame of timestamps.

Users' recordings are far larger than the fixtures (a LeRobot dataset of millions of frames), so
these tests measure how the traced memory grows between two sizes of the same recording: the
difference per added frame is the growth law, whatever the constant start-up cost.
"""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.errors import StoreError
from pipeline.stage import StageReport
from stages.decode.config import LeRobotDecodeConfig
from stages.decode.sources.lerobot import LeRobotReader
from tests.fixtures.decode_run import decode

CAMERA = "observation.images.front"
FPS = 30
EPISODE = 300
STATE = 14  # a two-arm robot's joints, with x, y, yaw first

#: what the scan may keep per frame: the arrays it sorts (about 80 bytes) and the per-key index (12 bytes);
#: a Python tuple per frame (the row, its pose and their numbers) costs over 300
MAX_BYTES_PER_FRAME = 200


def _write_dataset(root: Path, frames: int, files: int, images: bool = False) -> Path:
    """A LeRobot v3.0 dataset whose table holds the bookkeeping columns and the state (the scan reads no
    image; ``images`` adds a camera column of placeholder bytes for the second pass)."""
    i = np.arange(frames)
    ep, fr = i // EPISODE, i % EPISODE
    state = np.zeros((frames, STATE), np.float32)
    state[:, 0] = fr * 0.5 / FPS
    state[:, 2] = 0.001 * fr
    per_file = -(-frames // files)
    for f, s in enumerate(range(0, frames, per_file)):
        e = min(frames, s + per_file)
        out = root / "data" / "chunk-000" / f"file-{f:03d}.parquet"
        out.parent.mkdir(parents=True, exist_ok=True)
        vec = pa.FixedSizeListArray.from_arrays(pa.array(state[s:e].ravel()), STATE).cast(pa.list_(pa.float32()))
        table = pa.table({
            "observation.state": vec,
            "timestamp": pa.array((fr[s:e] / FPS).astype(np.float32)),
            "frame_index": pa.array(fr[s:e]),
            "episode_index": pa.array(ep[s:e]),
        })  # fmt: skip
        if images:
            table = table.append_column(CAMERA, pa.array([{"bytes": b"jpeg", "path": None}] * (e - s)))
        pq.write_table(table, out)
    info = {
        "codebase_version": "v3.0",
        "fps": FPS,
        "features": {
            CAMERA: {"dtype": "image", "shape": [120, 160, 3]},
            "observation.state": {
                "dtype": "float32", "shape": [STATE], "names": ["x", "y", "yaw", *(f"j{k}" for k in range(STATE - 3))]
            },
        },
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


def _scan_peak(root: Path) -> tuple[int, int]:
    """(frames the scan yields, traced peak above the memory in use when it started), events not kept."""
    reader = LeRobotReader(root, StageReport(), LeRobotDecodeConfig())
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        n = sum(1 for _ in reader.scan(None, None))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return n, peak - base


def test_lerobot_scan_memory_grows_by_bytes_not_python_objects_per_frame(tmp_path: Path) -> None:
    small = _write_dataset(tmp_path / "small", 3_000, files=1)
    big = _write_dataset(tmp_path / "big", 12_000, files=2)
    _scan_peak(small)  # the first scan imports what it needs: not a cost of the frames
    n_small, peak_small = _scan_peak(small)
    n_big, peak_big = _scan_peak(big)
    assert (n_small, n_big) == (3_000, 12_000)
    per_frame = (peak_big - peak_small) / (n_big - n_small)
    assert per_frame < MAX_BYTES_PER_FRAME, f"the scan's memory grows by {per_frame:.0f} bytes per frame"


def test_lerobot_state_read_as_arrays_gives_each_row_its_pose_or_none() -> None:
    """Every kind of state cell a dataset can hold: the pose is the entries named by the index, and a row
    without a number at one of them has none (it is skipped and counted as frames_without_state)."""
    from stages.decode.sources.lerobot import _state_poses

    rows = [
        [1.0, 2.0, 3.0, 4.0],
        None,  # a null cell
        [1.0],  # too short for entry 2
        [1.0, None, 2.0],  # a null at a pose entry
        [5.0, 6.0, 7.0, None],  # a null elsewhere: still a pose
        [float("nan"), 1.0, 2.0],  # NaN is a number here (dropped later, counted as a NaN pose)
        [],
    ]
    index = [2, 0, 1]  # yaw first, as a dataset may order its names
    has = [True, False, False, False, True, True, False]
    poses = [(3.0, 1.0, 2.0), (7.0, 5.0, 6.0), (2.0, float("nan"), 1.0)]
    for arrow_type in (pa.list_(pa.float64()), pa.large_list(pa.float32()), pa.list_(pa.float32(), 4)):
        fixed = pa.types.is_fixed_size_list(arrow_type)
        cells = [r if r is None or len(r) == 4 else None for r in rows] if fixed else rows
        column = pa.chunked_array([pa.array(cells[:3], arrow_type), pa.array(cells[3:], arrow_type)])
        pose, got = _state_poses(column, index)
        want = [True, False, False, False, True, False, False] if fixed else has
        assert got.tolist() == want, arrow_type
        assert np.array_equal(pose[got], np.array([p for p, h in zip(poses, [0, 4, 5]) if want[h]]), equal_nan=True)
    pose, got = _state_poses(pa.array(rows, pa.list_(pa.float64())).slice(3), index)  # a slice keeps its own rows
    assert got.tolist() == has[3:] and np.array_equal(pose[got], np.array(poses[1:]), equal_nan=True)
    ints = pa.array([[2**60 + 1, 7, -3], [1, None, 2]], pa.list_(pa.int64()))
    pose, got = _state_poses(ints, [0, 1, 2])
    assert got.tolist() == [True, False]
    assert pose[0].tolist() == [float(2**60 + 1), 7.0, -3.0]  # above 2**53: rounded as float() rounds it
    pose, got = _state_poses(pa.array(["[1, 2, 3]", None]), [0, 1, 2])  # text is not a vector
    assert got.tolist() == [False, False]


# --------------------------------------------------------------------------- a damaged .db3's temporary copy


def _cut_db3(tmp_path: Path) -> Path:
    from tests.fixtures.recordings import make_scene, mcap_to_db3, write_mcap

    db3 = mcap_to_db3(write_mcap(tmp_path / "s.mcap", make_scene()), tmp_path / "bag2")
    data = db3.read_bytes()
    cut = tmp_path / "cut.db3"  # a copy interrupted half-way: rosbags cannot open it, decode reads a patched copy
    cut.write_bytes(data[: len(data) // 2])
    return cut


def _cut_db3_and_temp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """A damaged db3 and the empty temporary folder its recovered copy goes to."""
    import tempfile

    cut = _cut_db3(tmp_path)
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    return cut, temp


def test_a_damaged_db3_too_large_for_the_temporary_folder_is_refused_before_the_copy(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil
    from collections import namedtuple

    from stages.decode.sources import db3_records

    cut, temp = _cut_db3_and_temp(tmp_path, monkeypatch)
    usage = namedtuple("usage", "total used free")
    # room for half the bag: the copy would fill the disk and fail part-way
    monkeypatch.setattr(shutil, "disk_usage", lambda _p: usage(10 * cut.stat().st_size, 0, cut.stat().st_size // 2))
    with pytest.raises(StoreError, match=r"cut\.db3: reading this damaged ROS 2 bag needs a temporary copy .* set TMPDIR"):
        decode(cut)
    assert list(temp.iterdir()) == []  # nothing was written, nothing left behind
    room = cut.stat().st_size + 2 * db3_records.SPARE_BYTES
    monkeypatch.setattr(shutil, "disk_usage", lambda _p: usage(10 * room, 0, room))
    assert decode(cut).table.num_rows > 0  # with the room, the same bag is recovered as before
    assert list(temp.iterdir()) == []


def test_a_disk_that_fills_during_the_db3_copy_is_named_as_full_not_as_a_damaged_bag(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import builtins
    import errno

    from stages.decode.sources import db3_records

    cut, temp = _cut_db3_and_temp(tmp_path, monkeypatch)

    class _Full:
        def __enter__(self) -> _Full:
            return self

        def __exit__(self, *exc: object) -> None:
            pass

        def write(self, _data: bytes) -> int:
            raise OSError(errno.ENOSPC, "No space left on device")

    def fake_open(path: object, mode: str = "r", *args: object, **kwargs: object) -> object:
        return _Full() if "w" in mode else builtins.open(path, mode, *args, **kwargs)  # type: ignore[call-overload]

    monkeypatch.setattr(db3_records, "open", fake_open, raising=False)
    with pytest.raises(StoreError, match=r"No space left on device; free space there or set TMPDIR"):
        decode(cut)
    assert list(temp.iterdir()) == []


# --------------------------------------------------------------------------- a ROS 2 .db3 bag's recorded order


def _db3_messages(path: Path, n: int) -> object:
    """An SQLite file with rosbag2's topics and messages tables: ``n`` messages on two topics, interleaved
    as a camera and odometry record them (data left small: the order, not the payload, is what is read)."""
    import sqlite3
    from types import SimpleNamespace

    db = sqlite3.connect(path)
    db.execute("CREATE TABLE topics (id INTEGER PRIMARY KEY, name TEXT, type TEXT, serialization_format TEXT)")
    db.execute("CREATE TABLE messages (id INTEGER PRIMARY KEY, topic_id INTEGER, timestamp INTEGER, data BLOB)")
    db.executemany(
        "INSERT INTO topics VALUES (?, ?, ?, 'cdr')",
        [(1, "/camera", "sensor_msgs/msg/Image"), (2, "/odom", "nav_msgs/msg/Odometry")],
    )
    db.executemany(
        "INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, x'00')",
        ((1 if i % 3 == 0 else 2, 1_000_000_000 + i * 10_000_000, ) for i in range(n)),
    )
    db.commit()
    return SimpleNamespace(dbconn=db)


def test_db3_recorded_order_is_read_in_bytes_per_message_not_row_tuples(tmp_path: Path) -> None:
    from stages.decode.sources.rosbag import _part_file_order

    peaks = {}
    for n in (20_000, 80_000):
        part = _db3_messages(tmp_path / f"{n}.db3", n)
        tracemalloc.start()
        try:
            base, _ = tracemalloc.get_traced_memory()
            found = _part_file_order(part, {"/camera", "/odom"})
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        peaks[n] = peak - base
        assert found is not None
        for topic, tid in (("/camera", 1), ("/odom", 2)):
            query = "SELECT timestamp, id FROM messages WHERE topic_id = ? ORDER BY id"
            want = part.dbconn.execute(query, (tid,)).fetchall()  # type: ignore[attr-defined]
            times, ids = found[topic]
            assert times.tolist() == [t for t, _ in want] and ids.tolist() == [i for _, i in want], topic
        part.dbconn.close()  # type: ignore[attr-defined]
    per_message = (peaks[80_000] - peaks[20_000]) / 60_000
    # the two int64 columns it returns are 16 bytes a message; a row tuple with its topic name, over 200
    assert per_message < 100, f"reading the recorded order takes {per_message:.0f} bytes per message"


# --------------------------------------------------------------------------- NoMaD processed folders


def test_listing_a_processed_folder_stats_no_image(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Hundreds of trajectories of hundreds of images: a stat per image is a network round trip each on
    NFS, so the images are told from the folder listing alone."""
    import os
    import pickle

    from stages.decode.sources.processed import ProcessedReader

    trajectories, frames = 3, 40
    for t in range(trajectories):
        d = tmp_path / "ds" / f"traj_{t}"
        d.mkdir(parents=True)
        for i in range(frames):
            (d / f"{i}.jpg").write_bytes(b"\xff\xd8")
        with open(d / "traj_data.pkl", "wb") as f:
            pickle.dump({"position": np.zeros((frames, 2)), "yaw": np.zeros(frames)}, f)
    real_stat = os.stat
    images_stat: list[str] = []

    def counting_stat(path: object, *args: object, **kwargs: object) -> os.stat_result:
        if str(path).endswith(".jpg"):
            images_stat.append(str(path))
        return real_stat(path, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "stat", counting_stat)
    reader = ProcessedReader(tmp_path / "ds", StageReport(), rate_hz=4.0)
    assert sum(1 for _ in reader.scan(None, None)) == trajectories * frames
    assert images_stat == []


def test_lerobot_images_come_in_frame_order_when_later_episodes_sit_in_the_first_file(tmp_path: Path) -> None:
    """The stage holds every image that arrives before its turn; files read in name order would make it hold
    all of file-000's when that file holds the dataset's last episodes (data sets merged in another order)."""
    root = _write_dataset(tmp_path / "ds", 4 * EPISODE, files=2, images=True)
    data = root / "data" / "chunk-000"
    first, second, swap = data / "file-000.parquet", data / "file-001.parquet", data / "swap.parquet"
    first.rename(swap)
    second.rename(first)
    swap.rename(second)
    reader = LeRobotReader(root, StageReport(), LeRobotDecodeConfig())
    stamps = list(reader.scan(None, None))
    assert [s.segment for s in stamps] == sorted(s.segment for s in stamps)  # episode order, across the files
    keys = [s.key for s in stamps[::7]]
    read = [k for k, _payload in reader.read_images(CAMERA, set(keys))]
    assert read == keys
