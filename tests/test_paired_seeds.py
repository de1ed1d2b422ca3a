"""Seeds are paired across methods: seed s gives every method the same initial weights and evaluation noise.

Built on the trainer itself (no data needed to construct it): the model of
four methods at one seed, and the seed each evaluation draws its DDPM noise
from (``evaluate_cases`` is intercepted, so nothing is trained or sampled).
The sample order and goal masks come from generators seeded by (seed, stage,
epoch) in ``SequentialTrainer._train_stage`` in the same way.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch

from continual.base import ContinualConfig
from continual.registry import make_method
from policies.nomad.config import preset
from tests.conftest import TINY_POLICY
from training.config import TrainConfig
from training.run_dir import RunDir, RunSpec
from training.sample_records import SAMPLE_DTYPE

METHODS = ("none", "si", "tiny-er", "hyp")


def _policy() -> Any:
    over = {}
    for s in TINY_POLICY:
        key, value = s.split("=", 1)
        import json

        over[key.split(".", 1)[1]] = json.loads(value)
    return preset("cpu", **over)


def _trainer(tmp_path: Path, method: str, seed: int) -> Any:
    from training.trainer import SequentialTrainer

    policy, train, mcfg = _policy(), TrainConfig(epochs_per_scene=1), ContinualConfig()
    spec = RunSpec(method, ("A",), "cpu", seed, policy.to_dict(), train.to_dict(), {})
    run = RunDir(tmp_path / f"{method}-{seed}")
    run.checkpoints.mkdir(parents=True)
    return SequentialTrainer(spec, run, {}, policy, train, mcfg, make_method(method, mcfg, seed))


def test_initial_weights_depend_on_the_seed_only(tmp_path: Path) -> None:
    first = {m: _trainer(tmp_path, m, 0).model.state_dict() for m in METHODS}
    ref = first["none"]
    for m in METHODS[1:]:
        assert all(torch.equal(ref[k], first[m][k]) for k in ref), m
    other = _trainer(tmp_path, "none", 1).model.state_dict()
    assert any(not torch.equal(ref[k], other[k]) for k in ref if ref[k].is_floating_point())


def test_evaluation_noise_depends_on_the_seed_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import training.trainer as T
    from training.evaluate import SceneMetrics

    seen: dict[tuple[str, int], list[int]] = {}

    def fake_evaluate(model: Any, diffusion: Any, assembler: Any, cases: np.ndarray, delta: float, fraction: float, seed: list[int], **kw: Any) -> Any:
        seen[current] = list(seed)
        return SceneMetrics(None, None, None, None, None, None, None, 0), None

    monkeypatch.setattr(T, "evaluate_cases", fake_evaluate)
    monkeypatch.setattr(T, "preview_rows", lambda *a: [])
    for method in METHODS:
        for seed in (0, 1):
            current = (method, seed)
            tr = _trainer(tmp_path, method, seed)
            tr.test_cases = {0: np.zeros(0, dtype=SAMPLE_DTYPE)}
            tr.scenes = {0: SimpleNamespace(spacing=1.0)}
            tr._evaluate(0, SimpleNamespace(epoch_losses=[], stage_seconds=0.0, stage_steps=0, hook_seconds=0.0))
    for method in METHODS:
        assert seen[method, 0] == seen["none", 0] and seen[method, 1] == seen["none", 1]
    assert seen["none", 0] != seen["none", 1]  # seeds are independent replicates, not one noise draw repeated
