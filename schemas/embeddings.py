"""Embedding artifacts: Euclidean graph embeddings and their Poincare-ball points.

Vector columns are ``list<float32>`` whose length D is fixed *per entry* by
the producing stage's config (``dim``), which is part of the entry key; every
row of an entry has exactly D values. (Arrow's ``fixed_size_list`` would need
D in the class-level schema; parquet stores both the same way.) Read them as
an (N, D) array with :func:`vectors`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pyarrow as pa

from schemas.frame_ref import FRAME_REF_FIELDS
from schemas.table import TableSchema

if TYPE_CHECKING:
    import numpy as np

VECTOR = pa.list_(pa.float32())

EMBEDDINGS = TableSchema(
    name="embeddings",
    version=1,
    arrow=pa.schema(
        [
            *FRAME_REF_FIELDS,
            # R-GCN graph embedding, global mean pool over nodes; zeros for an empty graph
            pa.field("z", VECTOR, nullable=False),
            # True when the frame's graph had no nodes (z is then the zero vector)
            pa.field("empty", pa.bool_(), nullable=False),
            pa.field("num_nodes", pa.int32(), nullable=False),
            pa.field("num_edges", pa.int32(), nullable=False),
        ]
    ),
    doc="Per-frame scene-graph embedding z in R^D from a fixed, seeded R-GCN.",
)

_BALL_FIELDS: list[pa.Field] = [
    *FRAME_REF_FIELDS,
    # the Euclidean embedding as its producer wrote it, unscaled (HyperDCM-Euc uses it)
    pa.field("z", VECTOR, nullable=False),
    # phi(scale * z) in the Poincare ball of curvature c, computed in float64, stored float32
    pa.field("ball", VECTOR, nullable=False),
    # |ball| (float64 norm of the stored float32 vector) and d_H(0, ball) = (2/sqrt c) artanh(sqrt c |ball|)
    pa.field("ball_norm", pa.float64(), nullable=False),
    pa.field("radius", pa.float64(), nullable=False),
    # the scaled z was longer than max_radius/2 and was shortened to it before projection
    pa.field("clipped", pa.bool_(), nullable=False),
    # no content to embed (empty scene graph); z and ball are zero vectors
    pa.field("empty", pa.bool_(), nullable=False),
]

BALL = TableSchema(
    name="ball_embeddings",
    version=1,
    arrow=pa.schema(_BALL_FIELDS),
    doc="Per-frame scene-graph embedding: z and its Poincare-ball point phi(scale * z).",
)

VISFEAT = TableSchema(
    name="visfeat_embeddings",
    version=1,
    arrow=pa.schema(_BALL_FIELDS),
    doc="Per-frame visual embedding (image encoder) and its Poincare-ball point, same projection as BALL.",
)


def vectors(table: pa.Table | pa.RecordBatch, column: str) -> np.ndarray:
    """The list<float32> column ``column`` as a float32 (N, D) array (D from its rows)."""
    import numpy as np

    col = table.column(column)
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
    n = len(col)
    if n == 0:
        return np.zeros((0, 0), dtype=np.float32)
    flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32, copy=False)
    if flat.size % n:
        raise ValueError(f"column {column!r}: rows have different lengths")
    out = flat.reshape(n, flat.size // n)
    lengths = np.diff(col.offsets.to_numpy())
    if not (lengths == out.shape[1]).all():
        raise ValueError(f"column {column!r}: rows have different lengths")
    return out


def vector_array(values: np.ndarray) -> pa.ListArray:
    """A float32 (N, D) array as a list<float32> Arrow column, without copying row by row."""
    import numpy as np

    values = np.ascontiguousarray(values, dtype=np.float32)
    n, d = values.shape
    offsets = pa.array(np.arange(0, (n + 1) * d, d, dtype=np.int32) if n else np.zeros(1, np.int32))
    return pa.ListArray.from_arrays(offsets, pa.array(values.reshape(-1)))
