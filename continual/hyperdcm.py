"""HyperDCM and its ablations: replay from the dynamic cluster memory.

One class, configured by geometry and embedding source (the HyperDCM paper's ablation study):

========== ================== =========== =======================================
method     embedding           geometry    what it isolates
========== ================== =========== =======================================
``hyp``    project ``ball``    poincare    HyperDCM-Hyp: scene graphs in the ball
``euc``    project ``z``       euclidean   HyperDCM-Euc: same graphs, L2 + mean
``visfeat`` visfeat ``ball``   poincare    HyperDCM-VisFeat: image features, no graph
========== ================== =========== =======================================

Each sample is represented by the embedding of its *current* frame (the
newest context frame, the observation the policy acts on). During a scene's
first epoch every training sample is offered to the memory once; each step
appends ``round(replay_ratio * batch_size)`` samples drawn uniformly from the
union of clusters. Capacity: C = ``clusters`` clusters sharing a budget of
exactly ``memory_size`` items (1280 by default, like ``tiny-er``), with the
paper's per-cluster capacity M = ``memory_size // C`` as the fair quota once
all clusters are open; quota that few or small clusters leave unused goes to
the others (:mod:`continual.cluster_memory`), so every replay method holds
min(samples offered, ``memory_size``) items after every step.
The threshold tau has one value per embedding space (their scales differ);
see :class:`continual.base.ContinualConfig` for the defaults and how they were set.
For ``poincare`` the memory uses the curvature the embedding stage projected
with (read from its entries), so distances are those of the ball the points live in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from continual.base import ContinualConfig, ContinualMethod, MethodSpec
from continual.cluster_memory import ClusterMemory, Geometry

if TYPE_CHECKING:
    from continual.hooks import StepInfo, TrainContext


@dataclass(frozen=True)
class Variant:
    stage: str
    column: str
    geometry: Geometry
    tau_field: str

    @property
    def config_fields(self) -> tuple[str, ...]:
        return ("memory_size", "replay_ratio", "clusters", self.tau_field, "karcher_iters")


class HyperDCM(ContinualMethod):
    """Replay from the dynamic cluster memory; each subclass below is one row of the table above."""

    variant: ClassVar[Variant]

    def __init__(self, config: ContinualConfig, seed: int = 0) -> None:
        super().__init__(config)
        v = self.variant
        self.embedding = (v.stage, v.column)
        self.memory: ClusterMemory | None = None
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0xDC]))

    @property
    def tau(self) -> float:
        return float(getattr(self.config, self.variant.tau_field))

    def _memory(self, ctx: TrainContext) -> ClusterMemory:
        if self.memory is None:
            c = self.config
            self.memory = ClusterMemory(
                max_clusters=c.clusters,
                capacity=c.memory_size // c.clusters,
                tau=self.tau,
                geometry=self.variant.geometry,
                curvature=ctx.embedding_curvature if self.variant.geometry == "poincare" else 1.0,
                karcher_iters=c.karcher_iters,
                budget=c.memory_size,
            )
        return self.memory

    def replay_draw(self, n: int, ctx: TrainContext) -> np.ndarray | None:
        mem = self._memory(ctx)
        return mem.sample(n, self.rng) if len(mem) else None

    def after_optimizer_step(self, step: StepInfo, ctx: TrainContext) -> None:
        if step.first_epoch:
            self._memory(ctx).insert_many(ctx.embeddings_of(step.current), step.current)

    def state_dict(self) -> dict[str, Any]:
        return {"memory": self.memory.state_dict() if self.memory else None, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any], ctx: TrainContext) -> None:
        self.rng.bit_generator.state = state["rng"]
        if state.get("memory") is not None:
            self._memory(ctx).load_state_dict(state["memory"])

    def memory_summary(self) -> dict[str, Any] | None:
        return self.memory.summary() if self.memory is not None else {"kind": "clusters", "size": 0, "clusters": [], "budget": self.config.memory_size, "offered": 0}


_VISFEAT = Variant("visfeat", "ball", "poincare", "tau_visfeat")
_EUC = Variant("project", "z", "euclidean", "tau_euc")
_HYP = Variant("project", "ball", "poincare", "tau_hyp")


class HyperDCMVisFeat(HyperDCM):
    variant = _VISFEAT
    spec = MethodSpec("visfeat", "HyperDCM-VisFeat (w/o Scene Graph)", "HyperDCM-VisFeat", _VISFEAT.config_fields, replays=True)


class HyperDCMEuc(HyperDCM):
    variant = _EUC
    spec = MethodSpec("euc", "HyperDCM-Euc (L2, Euclidean)", "HyperDCM-Euc", _EUC.config_fields, replays=True)


class HyperDCMHyp(HyperDCM):
    variant = _HYP
    spec = MethodSpec("hyp", "HyperDCM-Hyp (Poincaré, Ours)", "HyperDCM-Hyp", _HYP.config_fields, replays=True)
