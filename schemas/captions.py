"""The captions artifact: one caption per frame."""

from __future__ import annotations

from schemas.frame_ref import FRAME_REF_FIELDS
from schemas.table import TableSchema, column

CAPTIONS = TableSchema(
    name="captions",
    # 2: scene column, field descriptions
    version=2,
    columns=[
        *FRAME_REF_FIELDS,
        column("image_sha256", "string", "sha256 hex of the frame's JPEG bytes; identical frames share one caption"),
        column("caption", "string", "natural-language caption from the configured VLM backend"),
        column("ok", "bool", "false when the backend failed for this frame after its retries (caption is empty)"),
    ],
    doc="One natural-language caption per frame, from the configured VLM backend.",
)
