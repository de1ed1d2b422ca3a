"""The project stage: phi against its closed form, the clip, the report, float32 safety."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest
from pydantic import ValidationError

from hyperbolic import float32_safe_norm
from schemas.embeddings import BALL, EMBEDDINGS, vector_array, vectors
from stages.project.core import ProjectionConfig
from stages.project.stage import ProjectStageConfig, ProjectStage
from tests.test_graph import MemoryInput, run_stage


def _embed_input(z: np.ndarray, empty: list[bool] | None = None) -> MemoryInput:
    n = len(z)
    empty = empty or [False] * n
    t = pa.Table.from_pydict(
        {
            "scene": ["A"] * n,
            "recording": ["rec"] * n,
            "trajectory": [0] * n,
            "frame": list(range(n)),
            "z": vector_array(z),
            "empty": empty,
            "num_nodes": [0 if e else 3 for e in empty],
            "num_edges": [0 if e else 2 for e in empty],
        },
        schema=EMBEDDINGS.arrow,
    )
    return MemoryInput(t)


def _phi(z: np.ndarray, c: float, eps: float) -> np.ndarray:
    n = np.linalg.norm(z, axis=-1, keepdims=True)
    return np.tanh(math.sqrt(c) * n) * z / (math.sqrt(c) * (n + eps))


@pytest.mark.parametrize("c,scale", [(1.0, 0.6), (0.5, 0.2), (2.0, 1.0)])
def test_projection_matches_the_closed_form(c: float, scale: float) -> None:
    rng = np.random.default_rng(0)
    z = (rng.normal(size=(50, 16)) * rng.uniform(0.01, 0.3, size=(50, 1))).astype(np.float32)
    cfg = ProjectStageConfig(curvature=c, scale=scale)
    table, report = run_stage(ProjectStage(), cfg, embed=_embed_input(z))
    assert table.schema.equals(BALL.arrow)
    ball = vectors(table, "ball").astype(np.float64)
    want = _phi(scale * z.astype(np.float64), c, cfg.eps)
    np.testing.assert_allclose(ball, want, rtol=2e-6, atol=1e-8)  # float32 storage
    assert np.array_equal(vectors(table, "z"), z)  # z is kept as it came, unscaled
    norm = table.column("ball_norm").to_numpy()
    np.testing.assert_allclose(norm, np.linalg.norm(ball, axis=1), rtol=1e-12)
    # radius = d_H(0, ball) by the arcosh formula in float64, and = 2 * scale * |z| (eps ~ 0)
    r_formula = np.arccosh(1 + 2 * c * norm**2 / (1 - c * norm**2)) / math.sqrt(c)
    np.testing.assert_allclose(table.column("radius").to_numpy(), r_formula, rtol=1e-7)
    n = scale * np.linalg.norm(z.astype(np.float64), axis=1)
    exact = 2 / math.sqrt(c) * np.arctanh(np.tanh(math.sqrt(c) * n) * n / (n + cfg.eps))
    np.testing.assert_allclose(r_formula, exact, rtol=1e-6)
    np.testing.assert_allclose(r_formula, 2 * n, rtol=cfg.eps / n.min() + 1e-6)
    assert not any(table.column("clipped").to_pylist())
    assert report.info["curvature"] == c and report.counters["clipped"] == 0


def test_pairwise_distances_of_stored_points_follow_the_arcosh_formula() -> None:
    rng = np.random.default_rng(3)
    z = rng.normal(size=(20, 128)).astype(np.float32) * 0.2
    table, _ = run_stage(ProjectStage(), ProjectStageConfig(curvature=1.0, scale=0.6), embed=_embed_input(z))
    x = vectors(table, "ball").astype(np.float64)
    from hyperbolic import PoincareBall

    d = PoincareBall(1.0).pairwise_dist(x).numpy()
    for i, j in [(0, 1), (3, 17), (5, 5), (19, 2)]:
        num = 2 * np.sum((x[i] - x[j]) ** 2)
        den = (1 - np.sum(x[i] ** 2)) * (1 - np.sum(x[j] ** 2))
        assert d[i, j] == pytest.approx(math.acosh(1 + num / den), rel=1e-9, abs=1e-12)


def test_long_embeddings_are_clipped_to_max_radius_and_stay_float32_safe() -> None:
    z = np.zeros((4, 8), dtype=np.float32)
    z[0, 0] = 100.0  # raw: tanh(60) == 1.0 in float32, the point would sit on the boundary
    z[1, :] = 0.1
    z[3, 3] = 4.0
    cfg = ProjectStageConfig(scale=0.6)  # max_radius None = 5 / sqrt(c)
    table, report = run_stage(ProjectStage(), cfg, embed=_embed_input(z, [False, False, True, False]))
    rows = table.to_pylist()
    assert [r["clipped"] for r in rows] == [True, False, False, False]
    assert rows[0]["radius"] == pytest.approx(5.0, rel=1e-5)
    assert rows[0]["ball_norm"] == pytest.approx(math.tanh(2.5), rel=1e-6)
    assert rows[0]["ball_norm"] < float32_safe_norm(1.0) - 0.009
    assert rows[3]["radius"] == pytest.approx(2 * 0.6 * 4.0, rel=1e-5)
    # the empty frame: the centre, flagged
    assert rows[2]["empty"] and rows[2]["ball_norm"] == 0.0 and not any(rows[2]["ball"])
    assert report.counters["empty"] == 1 and report.info["clipped"] == 1
    assert any("clipped" in w for w in report.warnings)  # 1 of 3 > 5%
    with pytest.raises(ValidationError):
        ProjectionConfig(max_radius=6.3)  # reaches the float32 saturation radius (6.21)
    with pytest.raises(ValidationError):
        ProjectionConfig(curvature=4.0, max_radius=3.2)
    assert ProjectionConfig(curvature=4.0).radius_cap == 2.5


def test_report_describes_the_norms_and_suggests_a_scale() -> None:
    rng = np.random.default_rng(1)
    z = rng.normal(size=(400, 32)).astype(np.float32) * rng.uniform(0.05, 0.5, size=(400, 1)).astype(np.float32)
    _, report = run_stage(ProjectStage(), ProjectStageConfig(scale=0.02), embed=_embed_input(z))
    info = report.info
    zn = np.linalg.norm(z.astype(np.float64), axis=1)
    assert info["z_norm"]["p95"] == pytest.approx(np.percentile(zn, 95), rel=1e-5)
    assert info["radius"]["p50"] == pytest.approx(2 * 0.02 * np.median(zn), rel=1e-3)
    assert sum(info["ball_norm_histogram"]["counts"]) == 400
    assert any("near the centre" in w for w in report.warnings)  # p95 radius < 0.2
    # the suggested scale puts the p95 radius where the config asks for it
    again, rep2 = run_stage(ProjectStage(), ProjectStageConfig(scale=info["suggested_scale"], target_p95_radius=3.0), embed=_embed_input(z))
    assert rep2.info["radius"]["p95"] == pytest.approx(3.0, rel=1e-3)
    assert not rep2.warnings
