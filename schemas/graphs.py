"""The graphs artifact: one typed scene graph per frame, built from its triples."""

from __future__ import annotations

import pyarrow as pa

from schemas.frame_ref import FRAME_REF_FIELDS
from schemas.table import TableSchema

GRAPHS = TableSchema(
    name="graphs",
    version=1,
    arrow=pa.schema(
        [
            *FRAME_REF_FIELDS,
            # normalised entity names, unique, in order of first mention; node i = nodes[i]
            pa.field("nodes", pa.list_(pa.string()), nullable=False),
            # one directed edge per kept triple: subject node -> object node
            pa.field("edge_src", pa.list_(pa.int32()), nullable=False),
            pa.field("edge_dst", pa.list_(pa.int32()), nullable=False),
            # index into the graph stage's relation list (config `relations`, then the
            # catch-all type last); the list is in the entry's report info["relations"]
            pa.field("edge_type", pa.list_(pa.int32()), nullable=False),
            pa.field("num_nodes", pa.int32(), nullable=False),
            pa.field("num_edges", pa.int32(), nullable=False),
            # edges of this frame whose predicate fell to the catch-all type
            pa.field("num_unknown", pa.int32(), nullable=False),
        ]
    ),
    doc="Per-frame scene graph: normalised entities as nodes, triples as typed directed edges.",
)
