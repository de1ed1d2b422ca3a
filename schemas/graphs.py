"""The graphs artifact: one typed scene graph per frame, built from its triples."""

from __future__ import annotations

from schemas.frame_ref import FRAME_REF_FIELDS
from schemas.table import TableSchema, column

#: field-metadata key of ``edge_type``: a JSON list, the relation name of each edge type index
EDGE_TYPE_NAMES = "relations"

GRAPHS = TableSchema(
    name="graphs",
    # 2: scene column, field descriptions, relation names in edge_type's metadata
    version=2,
    columns=[
        *FRAME_REF_FIELDS,
        column("nodes", "list<string>", "normalised entity names, unique, in order of first mention; node i = nodes[i]"),
        column("edge_src", "list<int32>", "subject node index of each directed edge (one per kept triple)"),
        column("edge_dst", "list<int32>", "object node index of each directed edge"),
        column(
            "edge_type",
            "list<int32>",
            "relation index of each edge: the graph stage's relations, then the catch-all type last; "
            f"the names are in this field's metadata key '{EDGE_TYPE_NAMES}' (a JSON list)",
        ),
        column("num_nodes", "int32", "number of nodes"),
        column("num_edges", "int32", "number of edges"),
        column("num_unknown", "int32", "edges whose predicate fell to the catch-all type"),
    ],
    doc="Per-frame scene graph: normalised entities as nodes, triples as typed directed edges.",
)
