"""Recordings shaped like real users' data that decode once got quietly wrong.

Each test writes the odd input itself and checks what a user relies on:
frames that are one sampling period apart within a trajectory, poses that
belong to their image, or an error that names the cause and the setting.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import SourceError
from tests.fixtures.decode_run import Decoded, decode
from tests.fixtures.recordings import (
    Scene,
    circle_scene,
    make_scene,
    write_mcap,
    write_processed,
    write_recon,
)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene()


@pytest.fixture(scope="module")
def ref(tmp_path_factory: pytest.TempPathFactory, scene: Scene) -> Decoded:
    return decode(write_mcap(tmp_path_factory.mktemp("conv") / "scene.mcap", scene))


def _runs(out: Decoded) -> list[list[int]]:
    """Row indices of each trajectory, in order."""
    runs: dict[int, list[int]] = {}
    for row, t in enumerate(out.col("trajectory")):
        runs.setdefault(t, []).append(row)
    return list(runs.values())


# --------------------------------------------------------------------------- processed folders


def test_a_missing_image_in_a_processed_folder_cuts_the_trajectory(ref: Decoded, tmp_path: Path) -> None:
    root = write_processed(tmp_path / "proc", ref.table)
    good = decode(root)
    folder = root / "scene_0"
    n = len(list(folder.glob("*.jpg")))
    gone = n // 2
    (folder / f"{gone}.jpg").unlink()
    out = decode(root)
    assert out.counters["images_missing"] == 1
    assert out.table.num_rows == good.table.num_rows - 1
    assert any("scene_0" in w and "1 of" in w and "cut there" in w for w in out.warnings)
    # frames before and after the hole are separate trajectories, and inside every trajectory
    # consecutive frames are exactly one period (processed_rate_hz) apart, as consumers assume
    period = round(1e9 / 4.0)
    t = np.array(out.col("timestamp_ns"))
    for rows in _runs(out):
        assert np.all(np.diff(t[rows]) == period)
    assert out.counters["trajectories"] == good.counters["trajectories"] + 1
    # every kept frame still carries its own pose
    pose_of = {img: (x, y) for img, x, y in zip(good.col("image"), good.col("x"), good.col("y"))}
    assert all(pose_of[img] == (x, y) for img, x, y in zip(out.col("image"), out.col("x"), out.col("y")))


def test_processed_folder_of_png_images_decodes_like_jpg(ref: Decoded, tmp_path: Path) -> None:
    jpg = write_processed(tmp_path / "jpg", ref.table)
    png = write_processed(tmp_path / "png", ref.table)
    for p in png.glob("*/*.jpg"):
        pixels = cv2.imdecode(np.frombuffer(p.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
        cv2.imwrite(str(p.with_suffix(".png")), pixels)
        p.unlink()
    a, b = decode(jpg), decode(png)
    assert b.table.num_rows == a.table.num_rows
    for c in ("x", "y", "yaw", "timestamp_ns", "trajectory", "split"):
        assert b.col(c) == a.col(c), c
    for x, y in zip(a.col("image"), b.col("image")):
        px, py = (cv2.imdecode(np.frombuffer(v, np.uint8), cv2.IMREAD_COLOR).astype(int) for v in (x, y))
        assert np.abs(px - py).mean() < 3


def test_processed_folder_without_any_image_names_what_it_looked_for(ref: Decoded, tmp_path: Path) -> None:
    root = write_processed(tmp_path / "noimg", ref.table)
    poses = 0
    for p in root.glob("*/*.jpg"):
        p.rename(p.with_suffix(".bmp"))
        poses += 1
    with pytest.raises(SourceError, match=rf"noimg: no frame to read: .* {poses} poses without an image; each pose i needs an image <i>\.jpg"):
        decode(root)


# --------------------------------------------------------------------------- RECON


def test_recon_scalar_yaw_is_a_shape_error(ref: Decoded, tmp_path: Path) -> None:
    import h5py

    path = write_recon(tmp_path / "r.h5", ref.table)
    with h5py.File(path, "a") as f:
        del f["jackal/yaw"]
        f["jackal/yaw"] = np.float64(0.5)
    with pytest.raises(SourceError, match=r"r\.h5: jackal/yaw has shape \(\), expected \[T\] or \[T, 1\]"):
        decode(path)


# --------------------------------------------------------------------------- poses


def _wxyz_in_xyzw(scene: Scene) -> np.ndarray:
    """The scene's poses with each quaternion written as (w, x, y, z) into the (x, y, z, w) fields."""
    n = len(scene.pose_t)
    full = np.zeros((n, 7))
    full[:, 0], full[:, 1] = scene.x, scene.y
    half = scene.yaw / 2
    full[:, 3], full[:, 6] = np.cos(half), np.sin(half)  # w in x, z in w (x = y = 0)
    return full


def test_quaternions_in_wxyz_order_are_refused(tmp_path: Path) -> None:
    # headings stay near 0, so the path alone looks plausible: only the orientation gives it away
    sc = circle_scene(10.0, 30.0, seconds=12.0, w=0.05)
    assert np.abs(sc.yaw).max() < 1.0
    full = _wxyz_in_xyzw(sc)
    path = write_mcap(tmp_path / "wxyz.mcap", sc, full_poses=full)
    with pytest.raises(SourceError, match=r"wxyz\.mcap: implausible motion: 100 % of the poses have the base tilted more than 60 degrees.*\(w, x, y, z\) order"):
        decode(path)
    kept = decode(path, motion_check="warn")
    assert kept.counters["implausible_motion"] == 1
    assert any("tilted more than 60 degrees" in w for w in kept.warnings)
    # the same poses with the quaternion in its fields' order decode to the true yaw
    right = full.copy()
    right[:, 3], right[:, 5], right[:, 6] = 0.0, full[:, 6], full[:, 3]
    ok = decode(write_mcap(tmp_path / "xyzw.mcap", sc, full_poses=right))
    t = np.array(ok.col("timestamp_ns"))
    assert np.allclose(ok.col("yaw"), np.interp(t, sc.pose_t, sc.yaw), atol=1e-6)


def test_zero_quaternions_are_dropped_and_said_so(scene: Scene, ref: Decoded, tmp_path: Path) -> None:
    n = len(scene.pose_t)
    full = np.zeros((n, 7))
    full[:, 0], full[:, 1] = scene.x, scene.y
    full[:, 5], full[:, 6] = np.sin(scene.yaw / 2), np.cos(scene.yaw / 2)
    bad = list(range(10, n, 41))
    full[bad, 3:] = 0.0
    out = decode(write_mcap(tmp_path / "zq.mcap", scene, full_poses=full))
    assert out.counters["nan_poses_dropped"] == len(bad)
    assert any(f"{len(bad)} poses on /odom" in w and "zero quaternion" in w for w in out.warnings)
    full[:, 3:] = 0.0
    with pytest.raises(SourceError, match=rf"none of the {n} poses on /odom is usable \(.*zero quaternion"):
        decode(write_mcap(tmp_path / "allzero.mcap", scene, full_poses=full))


def test_tf_only_recording_says_tf_is_not_read(tmp_path: Path) -> None:
    short = make_scene(phases=(("move", 3.0),))
    path = write_mcap(tmp_path / "tfonly.mcap", short, with_poses=False, tf_static=[("base_link", "camera", np.eye(4))])
    with pytest.raises(SourceError, match=r"tfonly\.mcap: no pose topic .*decode does not read poses from /tf: record the odometry"):
        decode(path)


# --------------------------------------------------------------------------- clocks


def _reset_after(start_ns: int, after_s: float, back_s: float):  # type: ignore[no-untyped-def]
    cut = start_ns + int(after_s * 1e9)
    return lambda t: t - int(back_s * 1e9) if t > cut else t


def test_a_clock_reset_is_refused_not_interleaved(scene: Scene, ref: Decoded, tmp_path: Path) -> None:
    reset = _reset_after(int(scene.pose_t[0]), 10.0, 5.013)
    # from the last image before the reset to the first after it: the reset less one image interval
    back = f"{5.013 - float(np.median(np.diff(scene.image_t))) / 1e9:.3f}"
    logged = write_mcap(tmp_path / "logreset.mcap", scene, log_clock=reset)
    with pytest.raises(SourceError, match=rf"logreset\.mcap: the log times of the images on /camera/image_raw/compressed jump back by {back} s .*timestamp_source = \"header\""):
        decode(logged)
    # the header stamps kept true time: reading them decodes the recording as if nothing happened
    by_header = decode(logged, timestamp_source="header")
    assert by_header.col("image") == ref.col("image") and by_header.col("x") == ref.col("x")
    stamped = write_mcap(tmp_path / "hdrreset.mcap", scene, header_clock=reset)
    with pytest.raises(SourceError, match=rf"the header stamps of the images .* jump back by {back} s .*timestamp_source = \"log\""):
        decode(stamped, timestamp_source="header")
    assert decode(stamped).col("image") == ref.col("image")


def test_a_late_message_is_not_a_clock_reset(scene: Scene, ref: Decoded, tmp_path: Path) -> None:
    # runs of 13 messages written backwards: up to a third of a second late, sorted into place as before
    late = write_mcap(tmp_path / "late.mcap", scene, reverse_windows=13)
    out = decode(late)
    assert out.counters["out_of_order_sorted"] > 0
    assert out.table.equals(ref.table)


# --------------------------------------------------------------------------- pose jumps


def test_a_localiser_jump_cuts_the_trajectory_and_is_counted(scene: Scene, ref: Decoded, tmp_path: Path) -> None:
    # a relocalisation while the robot drives (the second move phase, 12 s in): every later pose sits 2 m to
    # the side. It comes between two poses with no image between them, so no frame gets a pose interpolated
    # across the jump (such a frame would make two jumps, into it and out of it)
    t_img = scene.image_t
    k = next(
        k for k in range(int(np.searchsorted(scene.pose_t, scene.pose_t[0] + 14_000_000_000)), len(scene.pose_t))
        if not np.any((t_img > scene.pose_t[k - 1]) & (t_img < scene.pose_t[k]))
    )
    n = len(scene.pose_t)
    full = np.zeros((n, 7))
    full[:, 0], full[:, 1] = scene.x, scene.y
    full[:, 5], full[:, 6] = np.sin(scene.yaw / 2), np.cos(scene.yaw / 2)
    full[k:, 1] += 2.0
    out = decode(write_mcap(tmp_path / "jump.mcap", scene, full_poses=full))
    assert "pose_jumps" not in ref.counters
    assert out.counters["pose_jumps"] == 1
    assert any("1 pose jumps" in w and "up to 2.0" in w for w in out.warnings)
    # no trajectory holds the jump: within each, consecutive frames are as far apart as the reference's are
    x, y = np.array(out.col("x")), np.array(out.col("y"))
    longest_ref = float(np.hypot(np.diff(ref.col("x")), np.diff(ref.col("y"))).max())
    for rows in _runs(out):
        assert np.hypot(np.diff(x[rows]), np.diff(y[rows])).max(initial=0.0) <= longest_ref + 1e-9
    assert out.counters["trajectories"] == ref.counters["trajectories"] + 1
    # a large factor turns the cut off: the jump is then inside a trajectory, as before
    assert "pose_jumps" not in decode(tmp_path / "jump.mcap", pose_jump_factor=1e6).counters


def test_driving_slowly_then_fast_is_not_a_jump() -> None:
    from stages.decode.sampling import pose_jumps

    # 4 Hz: 0.1 m/s for 10 s, then at once 4 m/s: 1 m steps, 40x the slow ones and over the 0.5 m floor
    steps = np.r_[np.full(40, 0.025), np.full(40, 1.0)]
    x = np.r_[0.0, np.cumsum(steps)]
    assert not pose_jumps(x, np.zeros_like(x), 0.5, 5.0).any()
    # the fast stretch with one teleport of 6 m: that one step, and only it
    x2 = np.r_[0.0, np.cumsum(np.r_[np.full(40, 1.0), 6.0, np.full(40, 1.0)])]
    assert np.flatnonzero(pose_jumps(x2, np.zeros_like(x2), 0.5, 5.0)).tolist() == [40]


def test_processed_folder_length_mismatches_are_counted(ref: Decoded, tmp_path: Path) -> None:
    import pickle

    root = write_processed(tmp_path / "proc", ref.table)
    good = decode(root)
    folder = root / "scene_0"
    data = pickle.loads((folder / "traj_data.pkl").read_bytes())
    n = len(data["yaw"])
    cut = 3  # three yaws lost: the last three positions have no heading, so their frames go
    data["yaw"] = data["yaw"][: n - cut]
    (folder / "traj_data.pkl").write_bytes(pickle.dumps(data))
    out = decode(root)
    assert out.counters["frames_truncated"] == cut
    # those frames' images are now beyond the poses, counted as such
    assert out.counters["images_beyond_poses"] == cut
    assert out.table.num_rows == good.table.num_rows - cut
