"""Equal effective budgets: every replay method holds min(samples offered, capacity) after each stage.

The methods are driven through the trainer's hooks with uneven synthetic
streams (one tight cluster, then a big and a small one, then a handful of
samples far from everything), the case that left cluster memories below
capacity before the budget was shared. The occupancy columns the trainer
writes come from the same summary (training.trainer.memory_occupancy).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from continual.base import ContinualConfig
from continual.registry import make_method
from training.sample_records import SAMPLE_DTYPE
from training.trainer import memory_occupancy

#: (scene, samples, centre along axis 0, spread): scene 1 is 20 near 0.3 and 5 near -0.3
STREAM = [(0, [(30, 0.0)]), (1, [(20, 0.3), (5, -0.3)]), (2, [(3, 0.6)])]
CAPACITY, CLUSTERS, BATCH = 40, 4, 8


def _scene_embeddings(rng: np.random.Generator) -> dict[int, np.ndarray]:
    out = {}
    for scene, parts in STREAM:
        rows = [np.array([c, 0.0, 0.0]) + rng.normal(scale=0.01, size=(n, 3)) for n, c in parts]
        out[scene] = np.concatenate(rows)
    return out


@pytest.mark.parametrize("name", ["tiny-er", "visfeat", "euc", "hyp"])
def test_occupancy_is_min_seen_capacity_after_every_stage(name: str) -> None:
    cfg = ContinualConfig(memory_size=CAPACITY, clusters=CLUSTERS, tau_hyp=0.2, tau_euc=0.2, tau_visfeat=0.2)
    method = make_method(name, cfg, 0)
    emb = _scene_embeddings(np.random.default_rng(0))
    ctx = SimpleNamespace(
        embedding_curvature=1.0,
        embeddings_of=lambda s: np.concatenate([emb[int(sc)][a][None] for sc, a in zip(s["scene"], s["anchor"])]),
    )
    seen = 0
    for stage, (scene, _parts) in enumerate(STREAM):
        ctx.stage = stage
        n = len(emb[scene])
        samples = np.zeros(n, dtype=SAMPLE_DTYPE)
        samples["scene"], samples["anchor"] = scene, np.arange(n)
        order = np.random.default_rng(stage).permutation(n)
        method.begin_scene(ctx)  # type: ignore[arg-type]
        for epoch in range(2):  # the second epoch revisits the same samples: not offered again
            for k in range(0, n, BATCH):
                cur = samples[order[k : k + BATCH]]
                method.after_optimizer_step(SimpleNamespace(current=cur, replay=None, first_epoch=epoch == 0), ctx)  # type: ignore[arg-type]
        method.end_scene(ctx)  # type: ignore[arg-type]
        seen += n
        occ = memory_occupancy(method.memory_summary())
        assert occ["memory_size"] == min(seen, CAPACITY), (name, stage, occ)
        assert occ["memory_offered"] == seen and occ["memory_capacity"] == CAPACITY
        assert sum(occ["memory_clusters"]) == occ["memory_size"]
        drawn = method.replay_draw(CAPACITY + 5, ctx)  # type: ignore[arg-type]
        assert drawn is not None and len(drawn) == occ["memory_size"]
    if name != "tiny-er":
        # the far-away scene C opened its own cluster and kept all 3 of its samples
        # (below the fair quota 40 // clusters), taking slots from the fullest cluster
        clusters = method.memory_summary()["clusters"]
        assert any(c["scenes"] == {"2": 3} for c in clusters), clusters
        assert len(clusters) == CLUSTERS


def test_no_memory_no_occupancy() -> None:
    assert memory_occupancy(None) == {"memory_size": 0, "memory_capacity": None, "memory_offered": None, "memory_clusters": None}
