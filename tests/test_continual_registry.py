"""Method names, the settings each reads, and the HyperDCM variants' wiring."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from continual.base import ContinualConfig
from continual.registry import make_method, method_names
from pipeline.errors import ConfigError
from training.sample_records import SAMPLE_DTYPE


def test_all_nine_methods_and_a_helpful_error() -> None:
    assert method_names() == ["none", "ewc", "si", "lwf", "tiny-er", "visfeat", "euc", "hyp", "joint"]
    with pytest.raises(ConfigError, match="choose one of: none, ewc, si, lwf, tiny-er, visfeat, euc, hyp, joint"):
        make_method("der", ContinualConfig(), 0)


def test_replay_methods_share_capacity_and_ratio() -> None:
    cfg = ContinualConfig()
    for name in ("tiny-er", "visfeat", "euc", "hyp"):
        m = make_method(name, cfg, 0)
        assert m.uses_replay and {"memory_size", "replay_ratio"} <= set(m.config_fields)
    for name in ("none", "ewc", "si", "lwf", "joint"):
        assert not make_method(name, cfg, 0).uses_replay
    assert cfg.memory_size == 1280 and cfg.memory_size // cfg.clusters * cfg.clusters == 1280


def test_run_ids_only_see_the_settings_a_method_reads() -> None:
    a, b = ContinualConfig(), ContinualConfig(ewc_lambda=5.0)
    none = make_method("none", a, 0)
    assert a.for_method(none.config_fields) == b.for_method(none.config_fields) == {}
    ewc = make_method("ewc", a, 0)
    assert a.for_method(ewc.config_fields) != b.for_method(ewc.config_fields)
    with pytest.raises(ConfigError, match="unknown method setting"):
        a.replace(tau=1.0)


@pytest.mark.parametrize(
    "name, stage, column, geometry, tau",
    [("hyp", "project", "ball", "poincare", "tau_hyp"), ("euc", "project", "z", "euclidean", "tau_euc"), ("visfeat", "visfeat", "ball", "poincare", "tau_visfeat")],
)
def test_hyperdcm_variants(name: str, stage: str, column: str, geometry: str, tau: str) -> None:
    cfg = ContinualConfig(memory_size=40, clusters=4)
    m = make_method(name, cfg, 0)
    assert m.embedding == (stage, column) and tau in m.config_fields
    # a context with one scene of 10 anchors whose embeddings are row / 100 along axis 0
    emb = np.zeros((30, 3))
    emb[:, 0] = np.arange(30) / 100.0
    scene = SimpleNamespace(anchors={"train": SimpleNamespace(rows=np.arange(10, 20))})
    ctx = SimpleNamespace(
        embedding_curvature=1.0,
        embeddings_of=lambda s: emb[scene.anchors["train"].rows[s["anchor"]]],
    )
    cur = np.zeros(10, dtype=SAMPLE_DTYPE)
    cur["anchor"] = np.arange(10)
    m.after_optimizer_step(SimpleNamespace(current=cur, first_epoch=True), ctx)  # type: ignore[arg-type]
    m.after_optimizer_step(SimpleNamespace(current=cur, first_epoch=False), ctx)  # type: ignore[arg-type]
    mem = m.memory
    assert mem is not None and mem.geometry == geometry and mem.capacity == 10 and mem.tau == getattr(cfg, tau)
    assert len(mem) == 10  # inserted once, in the first epoch only
    refs, stored = mem.stored()
    np.testing.assert_allclose(stored[:, 0], (refs["anchor"] + 10) / 100.0)  # each sample's current frame
    draw = m.replay_draw(4, ctx)  # type: ignore[arg-type]
    assert draw is not None and len(draw) == 4 and len(set(draw["anchor"].tolist())) == 4
    # state round trip (memory and replay generator)
    other = make_method(name, cfg, 0)
    other.load_state_dict(m.state_dict(), ctx)  # type: ignore[arg-type]
    np.testing.assert_array_equal(other.replay_draw(4, ctx), m.replay_draw(4, ctx))  # type: ignore[arg-type]


def test_joint_trains_on_every_scene_seen_so_far() -> None:
    joint = make_method("joint", ContinualConfig(), 0)
    none = make_method("none", ContinualConfig(), 0)
    ctx = SimpleNamespace(stage=3)
    assert joint.training_scenes(ctx) == [0, 1, 2, 3]  # type: ignore[arg-type]
    assert none.training_scenes(ctx) == [3]  # type: ignore[arg-type]
