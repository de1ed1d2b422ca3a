"""The frames artifact: one row per kept camera frame of a recording."""

from __future__ import annotations

import pyarrow as pa

from schemas.frame_ref import FRAME_REF_FIELDS
from schemas.table import TableSchema

FRAMES = TableSchema(
    name="frames",
    version=1,
    arrow=pa.schema(
        [
            # recording: first 16 hex digits of the recording's content digest;
            # trajectory: 0-based, in time order; frame: 0-based within the trajectory
            *FRAME_REF_FIELDS,
            pa.field("timestamp_ns", pa.int64(), nullable=False),
            # JPEG bytes after crop/resize per decode config
            pa.field("image", pa.binary(), nullable=False),
            pa.field("width", pa.int32(), nullable=False),
            pa.field("height", pa.int32(), nullable=False),
            pa.field("orig_width", pa.int32(), nullable=False),
            pa.field("orig_height", pa.int32(), nullable=False),
            # pose in the recording's fixed world (odometry) frame, metres / radians
            pa.field("x", pa.float64(), nullable=False),
            pa.field("y", pa.float64(), nullable=False),
            pa.field("yaw", pa.float64(), nullable=False),
            pa.field("split", pa.string(), nullable=False),  # "train" | "test"
        ]
    ),
    doc="Decoded, resampled frames with poses and a per-trajectory train/test split.",
)
