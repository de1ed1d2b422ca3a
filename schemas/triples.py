"""The triples artifact: (subject, predicate, object) triples per frame."""

from __future__ import annotations

import pyarrow as pa

from schemas.frame_ref import FRAME_REF_FIELDS
from schemas.table import TableSchema

TRIPLE = pa.struct(
    [
        pa.field("subject", pa.string(), nullable=False),
        pa.field("predicate", pa.string(), nullable=False),
        pa.field("object", pa.string(), nullable=False),
    ]
)

TRIPLES = TableSchema(
    name="triples",
    version=1,
    arrow=pa.schema(
        [
            *FRAME_REF_FIELDS,
            pa.field("triples", pa.list_(TRIPLE), nullable=False),
            # False when the backend's output could not be parsed even after a retry
            pa.field("parsed", pa.bool_(), nullable=False),
        ]
    ),
    doc="Scene-graph triples per frame, parsed from its caption.",
)
