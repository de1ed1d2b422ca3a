"""The captions artifact: one caption per frame."""

from __future__ import annotations

import pyarrow as pa

from schemas.frame_ref import FRAME_REF_FIELDS
from schemas.table import TableSchema

CAPTIONS = TableSchema(
    name="captions",
    version=1,
    arrow=pa.schema(
        [
            *FRAME_REF_FIELDS,
            # sha256 hex of the frame's JPEG bytes: identical frames share one caption
            pa.field("image_sha256", pa.string(), nullable=False),
            pa.field("caption", pa.string(), nullable=False),
            # False when the backend failed for this frame after its retries (caption is "")
            pa.field("ok", pa.bool_(), nullable=False),
        ]
    ),
    doc="One natural-language caption per frame, from the configured VLM backend.",
)
