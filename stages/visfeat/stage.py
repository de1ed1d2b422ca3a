"""The ``visfeat`` stage (HyperDCM-VisFeat ablation): frames -> z and ball point.

z is the frame's EfficientNet-B0 feature (see :mod:`stages.visfeat.encoder`
for the encoder and where its weights come from), mapped to ``dim``; the
ball point uses the projection rule and code of the ``project`` stage
(:mod:`stages.project.core`). Rows have the same columns as ``project``'s,
so the training consumer swaps one for the other.

Per-batch contract (:mod:`pipeline.batch`): images are encoded in fixed
chunks of ``batch_size`` (keyed: float rounding) by ``process``, on any
executor; the projection runs in ``finish`` over the whole entry.
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import cache
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field, model_validator

from pipeline.batch import BatchJob, BatchResults, BatchStage, rechunk
from pipeline.errors import ConfigError
from pipeline.stage import StageContext, unkeyed
from schemas.embeddings import VISFEAT, vector_array, vectors
from schemas.frame_ref import FRAME_REF_COLUMNS, FRAME_REF_FIELDS
from stages.project.core import ProjectionConfig

if TYPE_CHECKING:
    import pyarrow as pa


class VisfeatConfig(ProjectionConfig):
    encoder: str = Field("efficientnet-b0", pattern="^efficientnet-b0$", description="Image encoder (EfficientNet-B0, efficientnet-pytorch).")
    input_size: int = Field(
        64, ge=32, le=1024,
        description="Images are resized to input_size x input_size. NoMaD feeds 96; 64 is ~2.5x faster on CPU "
        "(the demo's choice); use 96 or 224 with real weights.",
    )
    seed: int = Field(0, description="Seed of the random weights and of the 1280 -> dim projection.")
    dim: int | None = Field(128, ge=1, le=1280, description="Seeded random projection 1280 -> dim; None keeps the 1280 features.")
    norm: Literal["group", "batch"] = Field("group", description="'group': BatchNorm -> GroupNorm as in NoMaD; 'batch': keep BatchNorm (needs weights_path).")
    # the file's content is keyed through weights_sha256; where it lies is not
    weights_path: str | None = unkeyed(None, description="An efficientnet-pytorch EfficientNet-B0 state dict (.pth); None = seeded random weights.")
    weights_sha256: str | None = Field(None, description="sha256 of weights_path (required with it, so the key covers its content).")
    weights_prefix: str = Field("", description="Key prefix to strip from the state dict (e.g. NoMaD's 'vision_encoder.obs_encoder.').")
    batch_size: int = Field(32, ge=1, le=4096, description="Images per forward pass; part of the key (float rounding).")
    # the projection's fields (curvature, max_radius, eps, target_p95_radius) come from ProjectionConfig;
    # this scale suits the default random-weight features (p95 radius ~3 on the demo scenes)
    scale: float = Field(0.1, gt=0, description="z_s = scale * z before projection (a fixed constant; see the stage report).")

    @model_validator(mode="after")
    def _weights(self) -> VisfeatConfig:
        if (self.weights_path is None) != (self.weights_sha256 is None):
            raise ValueError("weights_path and weights_sha256 go together (`sha256sum FILE` gives the digest)")
        if self.norm == "batch" and self.weights_path is None:
            raise ValueError("norm = 'batch' needs weights_path: random BatchNorm features vanish; use norm = 'group'")
        return self


@cache
def result_schema() -> pa.Schema:
    """What ``process`` returns: the frame and its encoder feature."""
    import pyarrow as pa

    return pa.schema([*(c.field() for c in FRAME_REF_FIELDS), pa.field("z", pa.list_(pa.float32()), nullable=False)])


class VisfeatStage(BatchStage[VisfeatConfig]):
    name = "visfeat"
    # 2: the encoder runs on one intra-op thread (rows no longer depend on the thread count)
    version = "2"
    config_model = VisfeatConfig
    inputs = ("decode",)
    output = VISFEAT
    packages = ("torch", "efficientnet-pytorch", "opencv-python-headless", "geoopt")

    # ---- driver side --------------------------------------------------------
    def chunk_rows(self, config: VisfeatConfig, requested: int | None) -> int:
        if requested is not None and requested != config.batch_size:
            raise ConfigError(
                f"executor.ray.stages.visfeat.batch_size = {requested}: visfeat batches are fixed by "
                f"stages.visfeat.batch_size = {config.batch_size} (part of the key: float rounding); "
                "remove the executor setting or change stages.visfeat.batch_size"
            )
        return config.batch_size

    def prepare(self, ctx: StageContext[VisfeatConfig], chunk_rows: int) -> BatchJob:
        frames = ctx.inputs["decode"]
        ctx.progress.set_total(frames.num_rows)
        # encode in fixed chunks of batch_size whatever the reader's batch sizes
        batches = frames.iter_batches(columns=[*FRAME_REF_COLUMNS, "image"], batch_size=chunk_rows)
        return BatchJob(chunks=rechunk(batches, chunk_rows), result_schema=result_schema())

    def finish(self, ctx: StageContext[VisfeatConfig], job: BatchJob, results: BatchResults) -> Iterator[pa.RecordBatch]:
        import numpy as np
        import pyarrow as pa

        from stages.project.stage import ball_batches

        cfg = ctx.config
        parts: list[pa.RecordBatch] = []
        for out in results:
            parts.append(out)
            ctx.progress.advance(out.num_rows)
        table = pa.Table.from_batches(parts, schema=result_schema())
        out_dim = cfg.dim or 1280
        z = np.concatenate([vectors(p, "z") for p in parts]) if parts else np.zeros((0, out_dim), dtype=np.float32)
        ctx.report.info["frames_per_s"] = round(len(z) / results.seconds, 1) if results.seconds > 0 else None
        ctx.report.info["encoder"] = cfg.encoder + (" (weights file)" if cfg.weights_path else f" (seeded random weights, {cfg.norm} norm)")
        yield from ball_batches(ctx, table.select(FRAME_REF_COLUMNS), z, np.zeros(len(z), dtype=bool), cfg, VISFEAT, advance=False)

    # ---- worker side --------------------------------------------------------
    def setup(self, config: VisfeatConfig, params: dict[str, Any]) -> Any:
        import torch

        from stages.visfeat.encoder import VisualEncoder

        cfg = config
        with torch.random.fork_rng(devices=[]):
            return VisualEncoder(cfg.input_size, cfg.seed, cfg.dim, cfg.norm, cfg.weights_path, cfg.weights_sha256, cfg.weights_prefix)

    def process(self, state: Any, batch: pa.RecordBatch) -> pa.RecordBatch:
        import pyarrow as pa

        z = state.encode(batch.column("image").to_pylist())
        data = {c: batch.column(c) for c in FRAME_REF_COLUMNS}
        data["z"] = vector_array(z)
        return pa.RecordBatch.from_pydict(data, schema=result_schema())
