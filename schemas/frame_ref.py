"""The columns that name one frame in every per-frame artifact."""

from __future__ import annotations

import pyarrow as pa

FRAME_REF_FIELDS: list[pa.Field] = [
    pa.field("recording", pa.string(), nullable=False),
    pa.field("trajectory", pa.int32(), nullable=False),
    pa.field("frame", pa.int32(), nullable=False),
]
FRAME_REF_COLUMNS: list[str] = [f.name for f in FRAME_REF_FIELDS]
