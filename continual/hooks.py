"""What the sequential trainer hands a continual-learning method's hooks.

:class:`TrainContext` is the method's view of the run (the model, the loss,
the data of the scenes seen so far); :class:`StepInfo` describes the
optimiser step that just ran. The hooks themselves are declared by
:class:`continual.base.ContinualMethod`; the trainer (:mod:`training.trainer`)
builds these objects, so the methods depend on this module and not on the
trainer.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from training.samples import SceneFrames, draw_train_samples

if TYPE_CHECKING:
    import torch

    from policies.nomad.batch import NomadBatch
    from policies.nomad.config import NomadConfig
    from policies.nomad.diffusion import LossOutput, NomadDiffusion
    from policies.nomad.model import NomadPolicy
    from training.data import BatchAssembler

#: tag of the random stream behind :meth:`TrainContext.scene_batches`; the
#: trainer's per-epoch streams take the tags below it (see training.trainer)
SCENE_BATCHES_STREAM = 5


@dataclass
class StepInfo:
    """What ``after_optimizer_step`` learns about the step that just ran."""

    current: np.ndarray  # SAMPLE_DTYPE: the current scene's samples of this batch
    replay: np.ndarray | None  # the replayed samples appended to it
    epoch: int
    first_epoch: bool
    global_step: int
    loss: float  # data-parallel: rank 0's share of the batch loss (see policies.nomad.diffusion.BatchShard)


@dataclass
class TrainContext:
    """What methods may use: the model, the loss, the data of the scenes seen so far."""

    model: NomadPolicy
    diffusion: NomadDiffusion
    assembler: BatchAssembler
    policy: NomadConfig
    stage: int
    scene_names: list[str]
    scenes: dict[int, SceneFrames]
    embeddings: dict[int, np.ndarray]
    embedding_curvature: float
    generator: torch.Generator
    seed: int
    batch_size: int

    def policy_loss(self, batch: NomadBatch) -> LossOutput:
        return self.diffusion.loss(self.model, batch, self.generator)

    def scene_batches(self, n_batches: int) -> Iterator[NomadBatch]:
        """Up to ``n_batches`` batches of the current scene's training samples (seeded, fixed)."""
        scene = self.scenes[self.stage]
        rng = np.random.default_rng([self.seed, self.stage, SCENE_BATCHES_STREAM])
        samples = draw_train_samples(scene, self.policy, rng)
        samples = samples[rng.permutation(len(samples))]
        for b in range(min(n_batches, math.ceil(len(samples) / self.batch_size))):
            part = samples[b * self.batch_size : (b + 1) * self.batch_size]
            yield self.assembler.assemble(part, rng.random(len(part)) < self.policy.goal_mask_prob)

    def embeddings_of(self, samples: np.ndarray) -> np.ndarray:
        """(N, D) float64 embedding of each sample's current frame."""
        out: np.ndarray | None = None
        for s in np.unique(samples["scene"]):
            sel = samples["scene"] == s
            scene = self.scenes[int(s)]
            assert scene.anchors is not None
            emb = self.embeddings[int(s)][scene.anchors["train"].rows[samples["anchor"][sel]]]
            if out is None:
                out = np.zeros((len(samples), emb.shape[1]))
            out[sel] = emb
        return out if out is not None else np.zeros((0, 0))
