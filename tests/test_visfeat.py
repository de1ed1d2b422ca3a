"""The visfeat stage: EfficientNet-B0 features, determinism, weights files, shared projection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch
from pydantic import ValidationError

from pipeline.errors import ConfigError
from schemas.embeddings import VISFEAT, vectors
from schemas.frames import FRAMES
from stages.project.core import project
from stages.visfeat.stage import VisfeatConfig, VisfeatStage
from tests.test_graph import MemoryInput, run_stage


def _frames(n: int, seed: int = 0) -> pa.Table:
    import cv2

    rng = np.random.default_rng(seed)
    images = []
    for _ in range(n - 1):
        img = np.zeros((48, 64, 3), np.uint8)
        img[:] = rng.integers(0, 255, 3)
        x0, y0 = int(rng.integers(0, 32)), int(rng.integers(0, 24))
        cv2.rectangle(img, (x0, y0), (x0 + 24, y0 + 20), tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
        images.append(img)
    images.append(images[0])  # the last frame repeats the first
    rows = []
    for i, img in enumerate(images):
        ok, jpg = cv2.imencode(".jpg", img)
        assert ok
        rows.append(dict(scene="A", recording="rec", trajectory=i // 10, frame=i % 10, timestamp_ns=i, image=jpg.tobytes(), width=64,
                         height=48, orig_width=64, orig_height=48, x=0.0, y=0.0, yaw=0.0, split="train"))
    return pa.Table.from_pylist(rows, schema=FRAMES.arrow)


SMALL = dict(input_size=64, batch_size=8)


def test_visfeat_rows_projection_and_determinism() -> None:
    n = 12
    frames = MemoryInput(_frames(n))
    cfg = VisfeatConfig(**SMALL)
    table, report = run_stage(VisfeatStage(), cfg, decode=frames)
    assert table.schema.equals(VISFEAT.arrow) and table.num_rows == n
    assert table.column("frame").to_pylist() == [i % 10 for i in range(n)]
    z = vectors(table, "z")
    assert z.shape == (n, 128) and np.isfinite(z).all()
    # identical images, identical features (up to rounding: another batch, another kernel blocking)
    np.testing.assert_allclose(z[-1], z[0], rtol=1e-5, atol=1e-5)
    assert not np.allclose(z[0], z[1], atol=1e-2)
    norms = np.linalg.norm(z, axis=1)
    assert norms.min() > 1.0 and norms.max() / norms.min() < 3.0  # GroupNorm keeps every image at unit scale
    # the ball point is exactly the shared projection of z
    out = project(z, cfg)
    assert np.array_equal(vectors(table, "ball"), out["ball"])
    assert np.array_equal(table.column("radius").to_numpy(), out["radius"])
    assert not any(table.column("empty").to_pylist())
    assert report.info["z_norm"]["p50"] > 0 and "frames_per_s" in report.info
    # same config: the same bytes
    again, _ = run_stage(VisfeatStage(), cfg, decode=frames)
    assert vectors(again, "z").tobytes() == z.tobytes()
    # the raw 1280-d features (another batch size) times the seeded N(0, 1/128) matrix give z
    raw, _ = run_stage(VisfeatStage(), VisfeatConfig(input_size=64, batch_size=5, dim=None), decode=frames)
    f = vectors(raw, "z")
    assert f.shape == (n, 1280)
    proj = torch.randn(1280, 128, generator=torch.Generator().manual_seed(cfg.seed + 1)) / 128**0.5
    np.testing.assert_allclose(f @ proj.numpy(), z, rtol=1e-4, atol=1e-4)
    # another seed, other weights
    from stages.visfeat.encoder import VisualEncoder

    jpegs = frames.table.column("image").to_pylist()[:2]
    assert not np.allclose(VisualEncoder(input_size=64, seed=1).encode(jpegs), z[:2], atol=1e-2)


def test_visfeat_loads_a_weights_file(tmp_path: Path) -> None:
    from pipeline.filehash import sha256_file
    from stages.visfeat.encoder import VisualEncoder

    frames = MemoryInput(_frames(6))
    enc = VisualEncoder(input_size=64, seed=3)
    state = {f"vision_encoder.obs_encoder.{k}": v for k, v in enc.model.state_dict().items()}
    path = tmp_path / "effnet.pth"
    torch.save(state, path)
    sha = sha256_file(path)
    seeded, _ = run_stage(VisfeatStage(), VisfeatConfig(input_size=64, seed=3), decode=frames)
    # the same weights from the file (the seed now only picks the 1280 -> 128 projection)
    loaded, report = run_stage(
        VisfeatStage(),
        VisfeatConfig(input_size=64, seed=3, weights_path=str(path), weights_sha256=sha, weights_prefix="vision_encoder.obs_encoder."),
        decode=frames,
    )
    assert vectors(loaded, "z").tobytes() == vectors(seeded, "z").tobytes()
    assert "weights file" in report.info["encoder"]
    with pytest.raises(ConfigError, match="sha256"):
        run_stage(VisfeatStage(), VisfeatConfig(input_size=64, weights_path=str(path), weights_sha256="0" * 64), decode=frames)
    with pytest.raises(ConfigError, match="state dict"):  # the prefix is not stripped: nothing matches
        run_stage(VisfeatStage(), VisfeatConfig(input_size=64, weights_path=str(path), weights_sha256=sha), decode=frames)
    with pytest.raises(ValidationError, match="norm = 'batch' needs weights_path"):
        VisfeatConfig(norm="batch")  # random BatchNorm features vanish: needs a weights file
    with pytest.raises(ValidationError, match="weights_path and weights_sha256 go together"):
        VisfeatConfig(weights_path=str(path))
