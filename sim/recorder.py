"""Writes a simulated drive as a ROS 2 MCAP recording.

The files are real ROS 2 recordings (profile ``ros2``, CDR messages, ``ros2msg``
schemas with their dependencies spelled out the way ``rosbag2`` stores them),
so they go through exactly the code that real robot data goes through and
other tools (``rosbags`` conversion to ROS 1 .bag or ROS 2 .db3, Foxglove) read
them too.

Topics: JPEG ``sensor_msgs/msg/CompressedImage`` on :data:`TOPIC_IMAGE` at the
camera rate, ``nav_msgs/msg/Odometry`` on :data:`TOPIC_ODOM` at the odometry
rate (pose in the fixed frame ``odom``, twist in ``base_link``), and a
``std_msgs/msg/String`` of JSON ground truth on :data:`TOPIC_GROUND_TRUTH`
with the same stamp as each image. Header stamps equal log times.

Byte-identical output for identical inputs: times come from the timeline,
never the clock; metadata is written in sorted key order; JSON is dumped
with sorted keys; JPEG encoding is deterministic; the header names the
simulator, not the installed libraries, and chunks are stored uncompressed
(:mod:`sim.ros2_writer`), so the bytes do not move with a library release.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import cv2
import numpy as np

from sim.groundtruth import frame_record
from sim.motion import MotionConfig, Timeline, odometry_drift
from sim.ros2_writer import Ros2McapWriter
from sim.world import World

TOPIC_IMAGE = "/camera/image/compressed"
TOPIC_ODOM = "/odom"
TOPIC_GROUND_TRUTH = "/sim/ground_truth"
#: Name of the MCAP metadata record holding the platform and generation facts.
METADATA_NAME = "hyperdcm_sim"
FRAME_WORLD = "odom"
FRAME_BASE = "base_link"
FRAME_CAMERA = "camera"

_SEP = "=" * 80 + "\n"


def _bundle(main: str, deps: Mapping[str, str]) -> str:
    """A message definition followed by its dependencies, rosbag2 style."""
    text = main
    for name, body in deps.items():
        text += _SEP + f"MSG: {name}\n" + body
    return text


_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_QUAT = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"

MSGDEF_COMPRESSED_IMAGE = _bundle(
    "std_msgs/Header header\nstring format\nuint8[] data\n",
    {"std_msgs/Header": _HEADER, "builtin_interfaces/Time": _TIME},
)
MSGDEF_ODOMETRY = _bundle(
    "std_msgs/Header header\n"
    "string child_frame_id\n"
    "geometry_msgs/PoseWithCovariance pose\n"
    "geometry_msgs/TwistWithCovariance twist\n",
    {
        "std_msgs/Header": _HEADER,
        "builtin_interfaces/Time": _TIME,
        "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
        "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
        "geometry_msgs/Point": _POINT,
        "geometry_msgs/Quaternion": _QUAT,
        "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
        "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
        "geometry_msgs/Vector3": _VECTOR3,
    },
)
MSGDEF_STRING = "string data\n"


@dataclass(frozen=True)
class RecorderConfig:
    """Rates, image encoding and the recording's clock origin."""

    camera_rate_hz: float = 8.0
    odom_rate_hz: float = 20.0
    jpeg_quality: int = 90
    start_time_ns: int = 1_700_000_000 * 10**9


@dataclass(frozen=True)
class RecordingStats:
    """What one written recording contains."""

    frames: int
    odometry: int
    duration_s: float


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _times(duration_s: float, rate_hz: float, start_ns: int) -> tuple[np.ndarray, list[int]]:
    """Sample times (s, relative) and their absolute ns stamps at a fixed rate."""
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    k = np.arange(n)
    ns = [start_ns + int(round(int(i) * 1e9 / rate_hz)) for i in k]
    return k / rate_hz, ns


# covariance constants: 1 cm / ~0.6 deg standard deviation, rest zero
_POSE_COV = [0.0] * 36
_POSE_COV[0] = _POSE_COV[7] = 1e-4
_POSE_COV[14] = _POSE_COV[21] = _POSE_COV[28] = 1e6  # z, roll, pitch unobserved (planar robot)
_POSE_COV[35] = 1e-4
_TWIST_COV = [0.0] * 36
_TWIST_COV[0] = _TWIST_COV[35] = 1e-4
_TWIST_COV[7] = _TWIST_COV[14] = _TWIST_COV[21] = _TWIST_COV[28] = 1e6


def write_recording(
    out: BinaryIO,
    world: World,
    timeline: Timeline,
    config: RecorderConfig,
    motion: MotionConfig,
    metadata: Mapping[str, str],
    noise_rng: np.random.Generator,
    on_frame: Callable[[int, int], None] | None = None,
    library: str = "hyperdcm-pipe sim",
) -> RecordingStats:
    """Render and write one recording to the binary stream ``out``.

    ``library`` is the MCAP header's writer name (the simulator and its version).

    ``metadata`` goes into the MCAP metadata record :data:`METADATA_NAME`
    (keys sorted). ``on_frame(done, total)`` reports camera-frame progress.
    """
    start = config.start_time_ns
    cam_t, cam_ns = _times(timeline.duration, config.camera_rate_hz, start)
    odo_t, odo_ns = _times(timeline.duration, config.odom_rate_hz, start)
    cam = timeline.sample(cam_t)
    odo = timeline.sample(odo_t)
    ddx, ddy, ddyaw = odometry_drift(timeline, odo_t, motion, noise_rng)

    # one merged, time-ordered stream; at equal stamps: odometry, image, ground truth
    events: list[tuple[int, int, int]] = [(ns, 0, i) for i, ns in enumerate(odo_ns)]
    events += [(ns, 1, i) for i, ns in enumerate(cam_ns)]
    events.sort()
    params = [int(cv2.IMWRITE_JPEG_QUALITY), int(config.jpeg_quality)]

    w = Ros2McapWriter(out, library=library)
    s_img = w.register_msgdef("sensor_msgs/msg/CompressedImage", MSGDEF_COMPRESSED_IMAGE)
    s_odo = w.register_msgdef("nav_msgs/msg/Odometry", MSGDEF_ODOMETRY)
    s_str = w.register_msgdef("std_msgs/msg/String", MSGDEF_STRING)
    seq = {TOPIC_IMAGE: 0, TOPIC_ODOM: 0, TOPIC_GROUND_TRUTH: 0}
    n_cam = len(cam_ns)
    for ns, kind, i in events:
        if kind == 0:
            x = float(odo["x"][i] + ddx[i])
            y = float(odo["y"][i] + ddy[i])
            yaw = float(odo["yaw"][i] + ddyaw[i] + motion.odom_yaw_offset_rad)
            msg: dict[str, Any] = {
                "header": {"stamp": _stamp(ns), "frame_id": FRAME_WORLD},
                "child_frame_id": FRAME_BASE,
                "pose": {
                    "pose": {
                        "position": {"x": x, "y": y, "z": 0.0},
                        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
                    },
                    "covariance": _POSE_COV,
                },
                "twist": {
                    "twist": {
                        "linear": {"x": float(odo["v"][i]), "y": 0.0, "z": 0.0},
                        "angular": {"x": 0.0, "y": 0.0, "z": float(odo["w"][i])},
                    },
                    "covariance": _TWIST_COV,
                },
            }
            w.write_message(TOPIC_ODOM, s_odo, msg, log_time=ns, publish_time=ns, sequence=seq[TOPIC_ODOM])
            seq[TOPIC_ODOM] += 1
            continue
        x, y, yaw = float(cam["x"][i]), float(cam["y"][i]), float(cam["yaw"][i])
        obs = world.observe(x, y, yaw)
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(obs.image, cv2.COLOR_RGB2BGR), params)
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        img_msg = {"header": {"stamp": _stamp(ns), "frame_id": FRAME_CAMERA}, "format": "jpeg", "data": jpg.tobytes()}
        w.write_message(TOPIC_IMAGE, s_img, img_msg, log_time=ns, publish_time=ns, sequence=seq[TOPIC_IMAGE])
        seq[TOPIC_IMAGE] += 1
        gt = frame_record(world, obs, x, y, yaw, i, ns)
        gt["leg"] = int(cam["leg"][i])
        text = json.dumps(gt, sort_keys=True, separators=(",", ":"))
        w.write_message(TOPIC_GROUND_TRUTH, s_str, {"data": text}, log_time=ns, publish_time=ns, sequence=seq[TOPIC_GROUND_TRUTH])
        seq[TOPIC_GROUND_TRUTH] += 1
        if on_frame is not None:
            on_frame(i + 1, n_cam)
    w.add_metadata(METADATA_NAME, {k: str(metadata[k]) for k in sorted(metadata)})
    w.finish()
    return RecordingStats(frames=n_cam, odometry=len(odo_ns), duration_s=timeline.duration)


def read_metadata(path: Path) -> dict[str, str] | None:
    """The :data:`METADATA_NAME` record of an MCAP file; None if unreadable or absent."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            for m in make_reader(f).iter_metadata():
                if m.name == METADATA_NAME:
                    return dict(m.metadata)
    except Exception:  # a truncated or foreign file: the caller regenerates it
        return None
    return None
