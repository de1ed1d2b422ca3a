"""Embedding artifacts: Euclidean graph embeddings and their Poincare-ball points.

Vector columns are written as ``fixed_size_list<float32, D>``; D is fixed
*per entry* by the producing stage's config (``dim``), which is part of the
entry key, so the class-level schema declares them ``list<float32>`` and the
store's writer fixes D from the entry's rows (:meth:`TableSchema.resolved`).
Read them as an (N, D) array with :func:`vectors`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from schemas.frame_ref import FRAME_REF_FIELDS
from schemas.table import Column, TableSchema, column, vector_column

if TYPE_CHECKING:
    import numpy as np
    import pyarrow as pa

EMBEDDINGS = TableSchema(
    name="embeddings",
    # 2: scene column, z as fixed_size_list<float32, D>, field descriptions
    version=2,
    columns=[
        *FRAME_REF_FIELDS,
        vector_column("z", "R-GCN graph embedding in R^D, global mean pool over nodes; zeros for an empty graph"),
        column("empty", "bool", "true when the frame's graph had no nodes (z is then the zero vector)"),
        column("num_nodes", "int32", "nodes of the frame's scene graph"),
        column("num_edges", "int32", "edges of the frame's scene graph"),
    ],
    doc="Per-frame scene-graph embedding z in R^D from a fixed, seeded R-GCN.",
)

_BALL_FIELDS: list[Column] = [
    *FRAME_REF_FIELDS,
    vector_column("z", "the Euclidean embedding as its producer wrote it, unscaled (HyperDCM-Euc uses it)"),
    vector_column(
        "ball", "phi(scale * z), a point of the Poincare ball of curvature c (computed in float64, stored float32)"
    ),
    column("ball_norm", "float64", "Euclidean norm |ball| of the stored float32 point; < 1/sqrt(c)"),
    column("radius", "float64", "hyperbolic distance d_H(0, ball) = (2/sqrt c) artanh(sqrt c |ball|)", "1 (curvature units)"),
    column("clipped", "bool", "the scaled z was longer than max_radius/2 and was shortened to it before projection"),
    column("empty", "bool", "no content to embed (empty scene graph); z and ball are zero vectors"),
]

BALL = TableSchema(
    name="ball_embeddings",
    # 2: scene column, z and ball as fixed_size_list<float32, D>, field descriptions
    version=2,
    columns=_BALL_FIELDS,
    doc="Per-frame scene-graph embedding: z and its Poincare-ball point phi(scale * z).",
)

VISFEAT = TableSchema(
    name="visfeat_embeddings",
    # 2: scene column, z and ball as fixed_size_list<float32, D>, field descriptions
    version=2,
    columns=_BALL_FIELDS,
    doc="Per-frame visual embedding (image encoder) and its Poincare-ball point, same projection as BALL.",
)


def vectors(table: pa.Table | pa.RecordBatch, column: str) -> np.ndarray:
    """The vector column ``column`` (fixed-size or plain list<float32>) as a float32 (N, D) array."""
    import numpy as np
    import pyarrow as pa

    col = table.column(column)
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
    n = len(col)
    if pa.types.is_fixed_size_list(col.type):
        width = col.type.list_size
        flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32, copy=False)
        return flat.reshape(n, width)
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
    import pyarrow as pa

    values = np.ascontiguousarray(values, dtype=np.float32)
    n, d = values.shape
    offsets = pa.array(np.arange(0, (n + 1) * d, d, dtype=np.int32) if n else np.zeros(1, np.int32))
    return pa.ListArray.from_arrays(offsets, pa.array(values.reshape(-1)))
