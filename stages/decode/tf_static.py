"""The sensor's mounting transform from a recording's ``/tf_static`` (or its one ``/<ns>/tf_static``).

Used when ``decode.pose_frame = "extrinsic"`` and no ``decode.extrinsic`` is
configured: the transform from ``decode.base_frame`` to the frame the poses
describe (``decode.pose_child_frame``, else the first pose message's
``child_frame_id``) is composed along the static transform tree, whichever
direction its edges were published in.

Reads through ``rosbags`` (ROS 1 bags, ROS 2 .db3 / bag folders and .mcap
files alike); it only looks at ``/tf_static`` and, if needed, one pose
message, so it costs little next to the image scan.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import ConfigError, SourceError
from stages.decode.pose_frames import check_rigid, rotations

TF_STATIC = "/tf_static"


def _open(path: Path) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    ros1 = path.is_file() and path.suffix == ".bag"
    reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE))
    reader.open()
    return reader


def _matrix(transform: Any) -> np.ndarray:
    t, q = transform.translation, transform.rotation
    m = np.eye(4)
    m[:3, :3] = rotations(np.array([[q.x, q.y, q.z, q.w]], dtype=np.float64))[0]
    m[:3, 3] = [t.x, t.y, t.z]
    return m


def static_topic(path: Path, topics: list[str]) -> str | None:
    """The recording's static transform topic: ``/tf_static``, else the one namespaced
    ``/<robot>/tf_static`` that multi-robot launch files (``<group ns=...>``) record."""
    if TF_STATIC in topics:
        return TF_STATIC
    namespaced = sorted({t for t in topics if t.endswith(TF_STATIC)})
    if len(namespaced) > 1:
        raise SourceError(
            f"{path}: {len(namespaced)} static transform topics ({', '.join(namespaced)}) and no {TF_STATIC}; "
            f"which robot's mounting to use is ambiguous: set decode.extrinsic to the sensor's 4x4 pose in the base frame"
        )
    return namespaced[0] if namespaced else None


def static_edges(reader: Any, topic: str | None = TF_STATIC) -> dict[tuple[str, str], np.ndarray]:
    """(parent, child) -> 4x4 pose of the child in the parent, from every message on the static transform topic."""
    conns = [c for c in reader.connections if c.topic == topic]
    edges: dict[tuple[str, str], np.ndarray] = {}
    if conns:
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            for tf in msg.transforms:
                edges[(str(tf.header.frame_id).lstrip("/"), str(tf.child_frame_id).lstrip("/"))] = _matrix(tf.transform)
    return edges


def first_child_frame(reader: Any, pose_topic: str) -> str | None:
    """``child_frame_id`` of the first message on ``pose_topic`` (Odometry has one; other types None)."""
    conns = [c for c in reader.connections if c.topic == pose_topic]
    for conn, _t, raw in reader.messages(connections=conns):
        child = getattr(reader.deserialize(raw, conn.msgtype), "child_frame_id", None)
        return str(child).lstrip("/") if child else None
    return None


def chain(edges: dict[tuple[str, str], np.ndarray], start: str, goal: str) -> np.ndarray | None:
    """Pose of ``goal`` in ``start`` along the transform tree (edges usable both ways), or None."""
    nbrs: dict[str, list[tuple[str, np.ndarray]]] = {}
    for (parent, child), m in edges.items():
        nbrs.setdefault(parent, []).append((child, m))
        nbrs.setdefault(child, []).append((parent, np.linalg.inv(m)))
    seen = {start: np.eye(4)}
    queue = deque([start])
    while queue:
        frame = queue.popleft()
        if frame == goal:
            return seen[frame]
        for nxt, m in nbrs.get(frame, []):
            if nxt not in seen:
                seen[nxt] = seen[frame] @ m
                queue.append(nxt)
    return None


def sensor_in_base(path: Path, pose_topic: str, base_frame: str, child_frame: str | None) -> np.ndarray:
    """The 4x4 pose of the posed frame in ``base_frame`` from the recording's /tf_static."""
    try:
        reader = _open(path)
    except Exception as err:  # noqa: BLE001 - rosbags raises several types
        raise SourceError(
            f"{path}: cannot read /tf_static ({type(err).__name__}: {err}); set decode.extrinsic to the "
            f"sensor's 4x4 pose in the base frame instead"
        ) from None
    try:
        topic = static_topic(path, [c.topic for c in reader.connections])
    except SourceError:
        reader.close()
        raise
    try:
        edges = static_edges(reader, topic)
        child = child_frame or first_child_frame(reader, pose_topic)
    except Exception as err:  # noqa: BLE001 - a damaged message fails inside the deserialiser
        raise SourceError(
            f"{path}: cannot read the {TF_STATIC} or {pose_topic} messages ({type(err).__name__}: {err}); "
            f"set decode.extrinsic to the sensor's 4x4 pose in the base frame instead"
        ) from None
    finally:
        reader.close()
    if child is None:
        raise ConfigError(
            f"{path}: the poses on {pose_topic} do not name their frame (no child_frame_id); "
            f"set decode.pose_child_frame to the frame they describe, or decode.extrinsic"
        )
    if not edges:
        raise SourceError(
            f"{path}: decode.pose_frame = 'extrinsic' without decode.extrinsic, and the recording has no "
            f"{TF_STATIC} messages; set decode.extrinsic to the 4x4 pose of {child!r} in {base_frame!r} (a bag "
            f"split into several files records {TF_STATIC} in its first file only; transforms on /tf are not read)"
        )
    found = chain(edges, base_frame, child)
    if found is None:
        frames = sorted({f for e in edges for f in e})
        raise SourceError(
            f"{path}: {topic} links no chain from {base_frame!r} to {child!r} (frames in it: "
            f"{', '.join(frames)}); set decode.base_frame / decode.pose_child_frame, or decode.extrinsic"
        )
    # a NaN or zero quaternion in /tf_static would otherwise surface later as "every pose is NaN"
    why = check_rigid(found, f"the {TF_STATIC} transform from {base_frame!r} to {child!r}")
    if why:
        raise SourceError(f"{path}: {why}; fix the recording's {TF_STATIC} or set decode.extrinsic")
    return found
