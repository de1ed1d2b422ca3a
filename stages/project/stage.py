"""The ``project`` stage: z from ``embed`` -> points of the Poincare ball.

The rule (fixed scale, radius clip, phi) and why it is safe in float32 are in
:mod:`stages.project.core`; it is the same code ``visfeat`` uses. The output
keeps the unscaled z (for HyperDCM-Euc) beside the ball point (HyperDCM-Hyp).
The report's info holds the distributions of |z|, |z_s|, |ball| and the
radius d_H(0, ball), a 10-bin histogram of |ball|, the clip count and the
scale that would put the 95th-percentile radius at ``target_p95_radius``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from collections.abc import Iterator

from pydantic import Field

from pipeline.errors import StageError
from pipeline.stage import Stage, StageContext
from schemas.embeddings import BALL, vector_array, vectors
from schemas.table import TableSchema
from schemas.frame_ref import FRAME_REF_COLUMNS
from stages.project.core import ProjectionConfig, project, projection_report, projection_warnings

if TYPE_CHECKING:
    import numpy as np
    import pyarrow as pa


class ProjectStageConfig(ProjectionConfig):
    # the median of the suggested scales (p95 radius 3) of the demo scenes, default graph and embed configs
    scale: float = Field(0.9, gt=0, description="z_s = scale * z before projection (a fixed constant; see the stage report).")


def ball_batches(
    ctx: StageContext, table: pa.Table, z: np.ndarray, empty: np.ndarray, cfg: ProjectionConfig, schema: TableSchema,
    advance: bool = True,
) -> Iterator[pa.RecordBatch]:
    """Project ``z`` and yield rows of ``schema`` (BALL's columns); fills the report.
    ``advance``: count the rows on ``ctx.progress`` (False when the caller already did)."""
    import numpy as np
    import pyarrow as pa

    bad = ~np.isfinite(z).all(axis=1) if z.size else np.zeros(len(z), dtype=bool)
    if bad.any():
        # NaN has no norm to clip by and inf * 0 is NaN: such rows would be stored as NaN ball points
        first = int(np.flatnonzero(bad)[0])
        raise StageError(
            f"{ctx.unit.scene}/{ctx.unit.recording}: {int(bad.sum())} of {len(z)} input embeddings are not finite "
            f"(NaN or inf; the first at row {first}), so they have no point in the ball; rebuild the embeddings with "
            "weights that give finite values (a diverged weights_path, most likely)"
        )
    out = project(z, cfg)
    # an empty frame is the centre whatever the scale: keep it exactly zero
    out["ball"][empty] = 0.0
    info = projection_report(z, out, empty, cfg)
    ctx.report.info.update(info)
    for w in projection_warnings(info, cfg, int((~empty).sum())):
        ctx.report.warn(w)
    ctx.report.count("frames", table.num_rows)
    ctx.report.count("empty", int(empty.sum()))
    ctx.report.count("clipped", int(out["clipped"].sum()))
    step = 4096
    for start in range(0, table.num_rows, step):
        sl = slice(start, start + step)
        data = {c: table.column(c).slice(start, step).combine_chunks() for c in FRAME_REF_COLUMNS}
        data.update(
            z=vector_array(z[sl]),
            ball=vector_array(out["ball"][sl]),
            ball_norm=pa.array(out["ball_norm"][sl]),
            radius=pa.array(out["radius"][sl]),
            clipped=pa.array(out["clipped"][sl]),
            empty=pa.array(empty[sl]),
        )
        yield pa.RecordBatch.from_pydict(data, schema=schema.arrow)
        if advance:
            ctx.progress.advance(len(out["ball_norm"][sl]))


class ProjectStage(Stage[ProjectStageConfig]):
    name = "project"
    version = "1"
    config_model = ProjectStageConfig
    inputs = ("embed",)
    output = BALL
    packages = ("torch", "geoopt")

    def run(self, ctx: StageContext[ProjectStageConfig]) -> Iterator[pa.RecordBatch]:
        import numpy as np

        table = ctx.inputs["embed"].read([*FRAME_REF_COLUMNS, "z", "empty"])
        ctx.progress.set_total(table.num_rows)
        z = vectors(table, "z")
        if table.num_rows == 0:
            z = np.zeros((0, 0), dtype=np.float32)
        empty = table.column("empty").to_numpy(zero_copy_only=False).astype(bool)
        yield from ball_batches(ctx, table, z, empty, ctx.config, BALL)
