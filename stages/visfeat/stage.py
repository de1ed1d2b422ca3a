"""The ``visfeat`` stage (HyperDCM-VisFeat ablation): frames -> z and ball point.

z is the frame's EfficientNet-B0 feature (see :mod:`stages.visfeat.encoder`
for the encoder and where its weights come from), mapped to ``dim``; the
ball point uses the projection rule and code of the ``project`` stage
(:mod:`stages.project.core`). Rows have the same columns as ``project``'s,
so the training consumer swaps one for the other.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pyarrow as pa
from typing import Literal

from pydantic import Field, model_validator

from pipeline.stage import Stage, StageContext, unkeyed
from schemas.embeddings import VISFEAT
from schemas.frame_ref import FRAME_REF_COLUMNS
from stages.project.core import ProjectionConfig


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


class VisfeatStage(Stage[VisfeatConfig]):
    name = "visfeat"
    version = "1"
    config_model = VisfeatConfig
    inputs = ("decode",)
    output = VISFEAT
    packages = ("torch", "efficientnet-pytorch", "opencv-python-headless", "geoopt")

    def run(self, ctx: StageContext[VisfeatConfig]) -> Iterator[pa.RecordBatch]:
        import torch

        from stages.project.stage import ball_batches
        from stages.visfeat.encoder import VisualEncoder

        cfg = ctx.config
        frames = ctx.inputs["decode"]
        with torch.random.fork_rng(devices=[]):
            encoder = VisualEncoder(cfg.input_size, cfg.seed, cfg.dim, cfg.norm, cfg.weights_path, cfg.weights_sha256, cfg.weights_prefix)
        ctx.progress.set_total(frames.num_rows)
        feats: list[np.ndarray] = []
        seconds = 0.0
        pending: list[bytes] = []
        ref_parts: list[pa.RecordBatch] = []
        for batch in frames.iter_batches(columns=[*FRAME_REF_COLUMNS, "image"], batch_size=cfg.batch_size):
            ref_parts.append(batch.select(FRAME_REF_COLUMNS))
            pending += batch.column("image").to_pylist()
            # encode in fixed chunks of batch_size whatever the reader's batch sizes
            while len(pending) >= cfg.batch_size:
                t0 = time.perf_counter()
                feats.append(encoder.encode(pending[: cfg.batch_size]))
                seconds += time.perf_counter() - t0
                pending = pending[cfg.batch_size :]
                ctx.progress.advance(cfg.batch_size)
        if pending:
            t0 = time.perf_counter()
            feats.append(encoder.encode(pending))
            seconds += time.perf_counter() - t0
            ctx.progress.advance(len(pending))
        refs = pa.Table.from_batches(ref_parts) if ref_parts else pa.schema([f for f in VISFEAT.arrow if f.name in FRAME_REF_COLUMNS]).empty_table()
        z = np.concatenate(feats) if feats else np.zeros((0, encoder.out_dim), dtype=np.float32)
        ctx.report.info["frames_per_s"] = round(len(z) / seconds, 1) if seconds > 0 else None
        ctx.report.info["encoder"] = cfg.encoder + (" (weights file)" if cfg.weights_path else f" (seeded random weights, {cfg.norm} norm)")
        yield from ball_batches(ctx, refs, z, np.zeros(len(z), dtype=bool), cfg, VISFEAT, advance=False)
