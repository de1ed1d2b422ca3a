"""Decode of recordings laid out like the public data sets users bring (beyond the shapes the fixtures write)."""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import SourceError
from tests.fixtures.decode_run import Decoded, decode
from tests.fixtures.lerobot_dataset import CAMERA, write_lerobot_v2
from tests.fixtures.recordings import (
    IMAGE_TOPIC,
    POSE_TOPIC,
    make_scene,
    mcap_to_ros1,
    rename_ros1_topics,
    sensor_poses,
    write_mcap,
)


def _pattern(i: int) -> bytes:
    img = np.zeros((120, 160, 3), np.uint8)
    img[:, :] = (i * 7 % 255, 100, 200)
    img[10:20, (i * 3) % 150 : (i * 3) % 150 + 10] = 255
    return cv2.imencode(".jpg", img)[1].tobytes()


def _nomad_trajectory(folder: Path, n: int, x0: float, heading: float) -> np.ndarray:
    """A straight drive as GNM's processing scripts write it: float32 position (n, 2), yaw (n, 1)."""
    folder.mkdir(parents=True)
    s = np.arange(n) * 0.125
    pos = np.stack([x0 + s * np.cos(heading), s * np.sin(heading)], 1).astype(np.float32)
    yaw = np.full((n, 1), heading, np.float32)
    for i in range(n):
        (folder / f"{i}.jpg").write_bytes(_pattern(i))
    with open(folder / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": pos, "yaw": yaw}, f)
    return np.concatenate([pos, yaw], 1).astype(np.float64)


def test_a_folder_of_processed_data_sets_decodes_every_trajectory(tmp_path: Path) -> None:
    # datasets/<set>/<traj>: the layout GNM's data_splits and processing scripts leave behind
    root = tmp_path / "datasets"
    truth = {
        "recon/t2": _nomad_trajectory(root / "recon" / "t2", 40, 0.0, 0.3),
        "recon/t10": _nomad_trajectory(root / "recon" / "t10", 40, 20.0, 0.3),
        "scand/a1": _nomad_trajectory(root / "scand" / "a1", 40, 40.0, -0.2),
    }
    out = decode(root, segment_frames="off")
    assert out.report.info["format"] == "processed"
    assert out.table.num_rows == 120 and out.warnings == []
    got = np.stack([out.col("x"), out.col("y"), out.col("yaw")], 1)
    traj = np.array(out.col("trajectory"))
    # natural order of the relative paths: recon/t2, recon/t10, scand/a1, each its own trajectory
    for tr, want in zip(sorted(set(traj)), truth.values()):
        assert np.allclose(got[traj == tr], want, atol=1e-6), tr


def test_trajectories_below_the_ones_read_are_named_in_a_counted_warning(tmp_path: Path) -> None:
    root = tmp_path / "recon"
    _nomad_trajectory(root / "t1", 40, 0.0, 0.3)
    _nomad_trajectory(root / "more" / "t2", 40, 20.0, 0.3)
    out = decode(root, segment_frames="off")
    assert out.table.num_rows == 40  # the frames decode already wrote for this folder are unchanged
    assert out.counters["nested_trajectories_skipped"] == 1
    (warning,) = [w for w in out.warnings if "deeper" in w]
    assert str(root / "more" / "t2") in warning and f"list {root / 'more'} as a recording" in warning


def test_a_namespaced_ros1_bag_reads_its_mounting_from_the_namespaced_tf_static(tmp_path: Path) -> None:
    # <group ns="jackal"> records /jackal/tf_static, not /tf_static
    sc = make_scene(phases=(("move", 10.0), ("stop", 2.0), ("move", 10.0)), image_hz=15.0, pose_hz=20.0)
    mount = np.eye(4)
    mount[:3, 3] = [0.3, 0.1, 0.5]
    mcap = write_mcap(
        tmp_path / "m.mcap", sc, full_poses=sensor_poses(sc, mount), child_frame="camera_link",
        tf_static=[("base_link", "camera_link", mount)],
    )  # fmt: skip
    rename = {"/tf_static": "/jackal/tf_static", IMAGE_TOPIC: "/jackal" + IMAGE_TOPIC, POSE_TOPIC: "/jackal/odom"}
    bag = rename_ros1_topics(mcap_to_ros1(mcap, tmp_path / "plain.bag"), tmp_path / "ns.bag", rename)
    out = decode(bag, pose_pairing="nearest", pose_frame="extrinsic")
    assert np.allclose(out.report.info["extrinsic"], mount, atol=1e-9)
    ref = decode(write_mcap(tmp_path / "ref.mcap", sc), pose_pairing="nearest")
    assert out.col("timestamp_ns") == ref.col("timestamp_ns")
    for c in ("x", "y", "yaw"):
        assert np.allclose(out.col(c), ref.col(c), atol=1e-6), c


def test_two_namespaced_tf_static_topics_are_an_error_naming_both(tmp_path: Path) -> None:
    sc = make_scene(phases=(("move", 6.0),), image_hz=10.0, pose_hz=20.0)
    mount = np.eye(4)
    mcap = write_mcap(tmp_path / "m.mcap", sc, child_frame="camera_link", tf_static=[("base_link", "camera_link", mount)])
    plain = mcap_to_ros1(mcap, tmp_path / "plain.bag")
    # a second robot's static transforms beside the first
    bag = rename_ros1_topics(plain, tmp_path / "both.bag", {"/tf_static": "/r1/tf_static"}, copy={"/r1/tf_static": "/r2/tf_static"})
    with pytest.raises(SourceError) as err:
        decode(bag, pose_frame="extrinsic")
    msg = str(err.value)
    assert "/r1/tf_static" in msg and "/r2/tf_static" in msg and "decode.extrinsic" in msg and "both.bag" in msg


@pytest.fixture(scope="module")
def ref(tmp_path_factory: pytest.TempPathFactory) -> Decoded:
    # three trajectories of 29..33 frames at 4 Hz
    return decode(write_mcap(tmp_path_factory.mktemp("ref") / "scene.mcap", make_scene()), pose_pairing="nearest")


@pytest.mark.parametrize("version", ["v2.0", "v2.1"])
def test_lerobot_v2_images_in_the_table_decode_to_the_same_frames(ref: Decoded, tmp_path: Path, version: str) -> None:
    out = decode(write_lerobot_v2(tmp_path / "ds", ref.table, version=version))
    assert out.report.info["lerobot_episodes"] == 3 and out.warnings == []
    assert out.col("image") == ref.col("image")
    for c in ("trajectory", "frame"):
        assert out.col(c) == ref.col(c), c
    for c in ("x", "y", "yaw"):
        assert np.allclose(out.col(c), ref.col(c), atol=2e-6), c


def test_lerobot_v2_videos_one_per_episode_decode_each_from_its_own_start(ref: Decoded, tmp_path: Path) -> None:
    out = decode(write_lerobot_v2(tmp_path / "ds", ref.table, video=True))  # episodes over two chunks
    assert out.report.info["image_type"] == "lerobot video"
    assert out.col("trajectory") == ref.col("trajectory") and out.col("frame") == ref.col("frame")
    n = ref.table.num_rows
    for row in range(0, n, 4):  # each frame is its own episode file's frame, not another episode's
        got = cv2.imdecode(np.frombuffer(out.col("image")[row], np.uint8), cv2.IMREAD_COLOR).astype(int)
        want = cv2.imdecode(np.frombuffer(ref.col("image")[row], np.uint8), cv2.IMREAD_COLOR).astype(int)
        other = cv2.imdecode(np.frombuffer(ref.col("image")[(row + 40) % n], np.uint8), cv2.IMREAD_COLOR).astype(int)
        assert np.abs(got - want).mean() < 6 and np.abs(got - want).mean() < np.abs(got - other).mean(), row


def test_lerobot_v2_missing_episode_video_names_the_file(ref: Decoded, tmp_path: Path) -> None:
    root = write_lerobot_v2(tmp_path / "ds", ref.table, video=True)
    gone = root / "videos" / "chunk-001" / CAMERA / "episode_000002.mp4"
    gone.unlink()
    with pytest.raises(SourceError, match=rf"{gone}: missing; it holds episode 2"):
        decode(root)


def test_a_folder_of_split_bag_files_names_the_glob_that_lists_them(tmp_path: Path) -> None:
    # rosbag record --split leaves run_0.bag, run_1.bag, ...: each file is a recording, the folder is none
    folder = tmp_path / "run"
    folder.mkdir()
    sc = make_scene(phases=(("move", 4.0),), image_hz=10.0, pose_hz=20.0)
    mcap_to_ros1(write_mcap(tmp_path / "m.mcap", sc), folder / "run_0.bag")
    with pytest.raises(SourceError) as err:
        decode(folder)
    assert f'list them, e.g. "{folder}/*.bag"' in str(err.value)
