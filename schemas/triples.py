"""The triples artifact: (subject, predicate, object) triples per frame."""

from __future__ import annotations

from typing import TYPE_CHECKING

from schemas.frame_ref import FRAME_REF_FIELDS
from schemas.table import TableSchema, column

if TYPE_CHECKING:
    import pyarrow as pa


def triple_type() -> pa.StructType:
    """One (subject, predicate, object) triple."""
    import pyarrow as pa

    return pa.struct([pa.field(name, pa.string(), nullable=False) for name in ("subject", "predicate", "object")])


def triple_list_type() -> pa.ListType:
    import pyarrow as pa

    return pa.list_(triple_type())


TRIPLES = TableSchema(
    name="triples",
    # 2: scene column, field descriptions
    version=2,
    columns=[
        *FRAME_REF_FIELDS,
        column("triples", triple_list_type, "(subject, predicate, object) triples parsed from the frame's caption"),
        column("parsed", "bool", "false when the backend's output could not be parsed even after a retry"),
    ],
    doc="Scene-graph triples per frame, parsed from its caption.",
)
