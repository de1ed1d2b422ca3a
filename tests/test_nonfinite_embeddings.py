"""Non-finite numbers between embed and project: refused with a one-line error, never stored as ball points."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.errors import ConfigError, StageError
from schemas.embeddings import vector_array, vectors
from stages.embed.config import EmbedConfig
from stages.embed.distmult import pretrain, save_weights
from stages.embed.stage import EmbedStage
from stages.project.stage import ProjectStage, ProjectStageConfig
from tests.test_embed import _graph_input
from tests.test_graph import MemoryInput, run_stage

FACTS = [("lamp", "on", "table"), ("chair", "left of", "table"), ("tree", "behind", "bench")]
CFG = EmbedConfig(dim=16, hidden_dim=16, num_layers=1)


def _embedded() -> MemoryInput:
    table, report = run_stage(EmbedStage(), CFG, graph=_graph_input([FACTS, FACTS[:1], []]))
    return MemoryInput(table, report.as_dict())


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_project_refuses_embeddings_that_are_not_finite(bad: float) -> None:
    e = _embedded()
    z = vectors(e.table, "z").copy()
    z[1, 3] = bad  # NaN has no norm to clip by, and inf * 0 is NaN: both were stored as NaN ball points
    table = e.table.set_column(e.table.schema.get_field_index("z"), "z", vector_array(z))
    with pytest.raises(StageError, match=r"A/rec: 1 of 3 input embeddings are not finite \(NaN or inf; the first at row 1\)"):
        run_stage(ProjectStage(), ProjectStageConfig(), embed=MemoryInput(table, e.stats))


def test_huge_but_finite_embeddings_are_clipped_and_the_suggested_scale_stays_positive() -> None:
    e = _embedded()
    z = vectors(e.table, "z") * np.float32(1e30)
    table = e.table.set_column(e.table.schema.get_field_index("z"), "z", vector_array(z))
    out, report = run_stage(ProjectStage(), ProjectStageConfig(), embed=MemoryInput(table, e.stats))
    ball = vectors(out, "ball")
    assert np.isfinite(ball).all() and (np.linalg.norm(ball, axis=1) < 1.0).all()
    assert report.counters["clipped"] == int((~out.column("empty").to_numpy(zero_copy_only=False)).sum())
    assert report.info["suggested_scale"] > 0  # six decimals rounded it to 0.0, which is no valid scale


def test_a_weights_file_that_gives_nan_is_a_config_error_naming_it(tmp_path: Path) -> None:
    g = _graph_input([FACTS] * 4)
    rel = g.stats["info"]["relations"]
    payload = pretrain([g.table], rel, CFG, epochs=1, seed=1)
    payload["state_dict"] = {k: torch.full_like(v, float("nan")) for k, v in payload["state_dict"].items()}
    path = tmp_path / "nan.pt"
    sha = save_weights(payload, path)
    cfg = CFG.model_copy(update={"weights_path": str(path), "weights_sha256": sha})
    with pytest.raises(ConfigError, match=r"stages\.embed\.weights_path: .*nan\.pt gives non-finite z .* lower --lr"):
        run_stage(EmbedStage(), cfg, graph=g)


def test_pretraining_that_diverges_or_has_nothing_to_corrupt_writes_no_file() -> None:
    g = _graph_input([FACTS] * 4)
    rel = g.stats["info"]["relations"]
    with pytest.raises(ConfigError, match=r"embed pretrain: training diverged .* lower --lr"):
        pretrain([g.table], rel, CFG, epochs=3, lr=1e30, seed=1)
    # one-node graphs (a self-loop: two trees) have no other node to corrupt an edge with
    loops = _graph_input([[("tree", "left of", "tree")]] * 4)
    assert all(n == 1 for n in loops.table.column("num_nodes").to_pylist())
    with pytest.raises(ConfigError, match=r"no graph with an edge between two nodes"):
        pretrain([loops.table], rel, CFG, epochs=1, seed=1)
