"""The frames artifact: one row per kept camera frame of a recording."""

from __future__ import annotations

from schemas.frame_ref import FRAME_REF_FIELDS
from schemas.table import TableSchema, column

FRAMES = TableSchema(
    name="frames",
    # 2: scene column, field descriptions and units
    version=2,
    columns=[
        *FRAME_REF_FIELDS,
        column("timestamp_ns", "int64", "the frame's capture time in the recording's clock", "ns"),
        column("image", "binary", "JPEG bytes after the decode stage's crop and resize", "image/jpeg"),
        column("width", "int32", "width of the stored image", "px"),
        column("height", "int32", "height of the stored image", "px"),
        column("orig_width", "int32", "width of the image in the recording", "px"),
        column("orig_height", "int32", "height of the image in the recording", "px"),
        column("x", "float64", "robot position in the recording's fixed world (odometry) frame", "m"),
        column("y", "float64", "robot position in the recording's fixed world (odometry) frame", "m"),
        column("yaw", "float64", "robot heading in the world frame, counter-clockwise from +x, in (-pi, pi]", "rad"),
        column("split", "string", "per-trajectory split: train or test"),
    ],
    doc="Decoded, resampled frames with poses and a per-trajectory train/test split.",
)
