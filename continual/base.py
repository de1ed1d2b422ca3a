"""The protocol every continual-learning method implements, and the settings they share.

The sequential trainer (:mod:`training.trainer`) owns the loop; a method only
reacts to it through these hooks, in this order::

    begin_scene(ctx)                      once per stage, before its first step
    training_scenes(ctx) -> [i, ...]      which scenes' samples the stage trains on
    per step:
        replay_draw(n, ctx) -> samples    memory samples appended to the current batch
        extra_loss(out, batch, ctx)       added to the policy loss (regularisers, distillation)
        before_optimizer_step(ctx)        after backward, before clipping and the update (SI)
        after_optimizer_step(step, ctx)   after the update (SI path integral, memory insertion)
    end_scene(ctx)                        after the stage's last step (Fisher, importance, teacher)
    state_dict() / load_state_dict()      everything needed to resume bit-identically

In data-parallel training (:mod:`training.distributed`) every hook except
``extra_loss`` runs on rank 0 only, so memories, the SI path integral and the
EWC Fisher live there; ``replay_draw``'s samples are broadcast to every
rank, and after ``end_scene`` rank 0's ``state_dict()`` is loaded into the
other ranks' method objects, which only serve ``extra_loss``. A penalty on
the parameters (EWC, SI) is therefore computed identically on every rank and
keeps its scale under gradient averaging; a loss over the batch (LwF) must be
each rank's share of the global mean (``out.shard``, see
:class:`policies.nomad.diffusion.BatchShard`).

Memories see the current scene's stream through ``after_optimizer_step``:
during a stage's first epoch every training sample of the scene passes
exactly once (``step.first_epoch``), which is the single-pass stream the
reservoir and the cluster memory are defined on; later epochs revisit the
same samples and are not inserted again.

:class:`ContinualConfig` holds every method's strength in one flat table so
``--set method.ewc_lambda=...`` works the same for all of them; each method
reads only its own fields, and only the fields a method reads enter its run
id (:meth:`ContinualConfig.for_method`).
"""

from __future__ import annotations

from abc import ABC
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

if TYPE_CHECKING:
    import torch
    from torch import Tensor

    from policies.nomad.batch import NomadBatch
    from policies.nomad.diffusion import LossOutput
    from continual.hooks import StepInfo, TrainContext


@dataclass(frozen=True)
class ContinualConfig:
    """Strengths and memory settings of all methods.

    How the defaults were chosen (a small grid search, as the paper does):
    the demo's own protocol, i.e. the ``cpu`` preset (lr 3e-3), 12 epochs per
    scene, scenes A..E of the demo data, success delta 2.0, seeds 0, 1, 2;
    the value with the lowest mean Drop = SR(1~A) - SR(1~E) was kept.
    ``python benchmarks/grid_regularisers.py --seeds 3`` in a demo project
    reruns it (45 runs, 27 min on 2 cores, 2026-12-12) and prints this table;
    mean +- std over the seeds. ``none`` scored 23.2 +- 1.3 and ``joint``
    -24.9 +- 1.7.

    =========== ============================================================ ======
    method      grid: Drop (SR(1~E))                                         chosen
    =========== ============================================================ ======
    ewc_lambda  1e5: 30.1 +- 1.7 (15.8), 1e6: 30.9 +- 1.9 (14.9),           1e8
                1e7: 26.5 +- 1.1 (19.4), 1e8: 24.8 +- 1.9 (21.0),
                1e9: 29.4 +- 2.7 (16.5)
    si_lambda   0.1: 24.7 +- 1.6 (21.2), 1: 27.6 +- 1.3 (18.2),             0.1
                10: 30.3 +- 1.1 (15.5), 100: 28.3 +- 3.1 (17.5)
    lwf_lambda  0.3: 25.8 +- 2.1 (20.1), 1: 27.4 +- 1.6 (18.4),             0.3
                3: 28.2 +- 1.1 (17.6), 10: 29.5 +- 1.4 (16.3)
    =========== ============================================================ ======

    No value of any of the three forgets less than ``none`` here: what a
    penalty keeps of the old scenes it loses on the new ones (SR(1~E) falls
    with it), so SI and LwF are best at the grid's smallest strength, where
    they come closest to ``none``. An earlier one-seed grid (scenes A..C, lr
    1e-3) had chosen EWC 1e7, SI 1, LwF 1; on this protocol those are 1.7,
    2.9 and 1.6 points worse than the values now chosen, one to two seed
    spreads.

    EWC needs a large lambda because the Fisher is the mean of squared
    *mini-batch* gradients (the empirical Fisher common in EWC code), which for a 32-sample batch of a
    low-loss diffusion objective is ~1e-8 per weight. That estimate shrinks about as 1/B with the batch
    size B (near a minimum the batch gradient averages B per-sample ones): on a least-squares model at
    its optimum it was 0.025 of the per-sample Fisher at B = 32 and 0.003 at B = 256. So ``ewc_lambda`` is
    tuned for the ``cpu`` preset's batch of 32; with the ``paper`` preset's 256 the same value is roughly
    8x weaker: scale it by B / 32 to keep its strength. Conventions: EWC's penalty here is
    ``ewc_lambda * sum F (theta - theta*)^2``, so ``ewc_lambda`` is twice Kirkpatrick et al.'s lambda (they
    halve it); SI's is ``(si_lambda / 2) sum Omega (theta - theta*)^2``, so ``si_lambda`` is twice Zenke et
    al.'s c.

    tau (one per embedding space, whose scales differ): the memory was
    streamed with the demo scenes' training samples (no training needed) and
    tau set where the first scene no longer takes all C = 10 clusters, so
    later scenes still open their own: hyp 0.7 (clusters opened per scene A..E:
    6, 4, 0, 0, 0; pairwise distances between ball points have median 0.82),
    euc 1.3 (6, 4; median pairwise |z| distance 1.19). visfeat 0.5: the
    visual ball points (median pairwise distance 0.68) do not separate the
    scenes, so no tau makes later scenes open clusters; at the earlier 0.75 a
    demo run opened only 2 clusters, at 0.5 it opens all 10
    (`hyperdcm-pipe memory show RUN`). How full the memory is no longer
    depends on tau: the clusters share one budget, and every replay method
    holds exactly min(items offered, 1280) (the counts 1163 and 1078 once
    measured here came from the per-cluster rule before it).
    """

    # ---- replay (tiny-er, visfeat, euc, hyp): same capacity and ratio for all
    #: total replay capacity in samples (paper: 1280 for every replay method)
    memory_size: int = 1280
    #: replayed samples per step = round(replay_ratio * batch_size), appended to the current batch
    replay_ratio: float = 0.5

    # ---- EWC (online, diagonal empirical Fisher) ---------------------------
    #: penalty lambda * sum F (theta - theta*)^2 (grid: see the class docstring)
    ewc_lambda: float = 1e8
    #: online decay F <- gamma F_old + F_new
    ewc_gamma: float = 1.0
    #: mini-batches of the finished scene that estimate F
    ewc_fisher_batches: int = 8

    # ---- SI -------------------------------------------------------------------
    #: penalty (lambda / 2) sum Omega (theta - theta*)^2
    si_lambda: float = 0.1
    #: damping xi of Omega = w / (delta^2 + xi)
    si_xi: float = 1e-3

    # ---- LwF (distil the previous model's predicted noise) ------------------
    #: lambda * MSE(eps_student, eps_teacher)
    lwf_lambda: float = 0.3

    # ---- dynamic cluster memory (visfeat, euc, hyp) -------------------------
    #: C, the most clusters; per-cluster capacity M = memory_size // C
    clusters: int = 10
    #: tau for the 'hyp' method (Euclidean distance between ball points; see the class docstring)
    tau_hyp: float = 0.7
    #: tau for 'euc' (Euclidean distance between raw z)
    tau_euc: float = 1.3
    #: tau for 'visfeat' (Euclidean distance between visual ball points)
    tau_visfeat: float = 0.5
    #: Lou et al. iterations per centre refresh (warm enough from the Euclidean mean; see ClusterMemory)
    karcher_iters: int = 5

    def __post_init__(self) -> None:
        from pipeline.errors import ConfigError

        if self.memory_size < 1 or self.clusters < 1 or self.memory_size < self.clusters:
            raise ConfigError("method config: need memory_size >= clusters >= 1")
        if not 0 <= self.replay_ratio <= 4:
            raise ConfigError(f"method config: replay_ratio {self.replay_ratio} outside 0..4")
        if min(self.ewc_lambda, self.si_lambda, self.lwf_lambda, self.si_xi) < 0 or not 0 <= self.ewc_gamma <= 1:
            raise ConfigError("method config: strengths must be >= 0 and ewc_gamma in [0, 1]")
        # Checked here, not where they are used: the cluster memory is built at a stage's first step and
        # the Fisher at its end, so a bad value would stop the run after a stage of training; and
        # ewc_fisher_batches = 0 gives a zero Fisher, which trains exactly as `none` under EWC's name.
        taus = {"tau_hyp": self.tau_hyp, "tau_euc": self.tau_euc, "tau_visfeat": self.tau_visfeat}
        negative = [f"{k}={v:g}" for k, v in taus.items() if v < 0]
        if negative:
            raise ConfigError(f"method config: {', '.join(negative)}; tau is a distance threshold and must be >= 0")
        if self.karcher_iters < 1 or self.ewc_fisher_batches < 1:
            raise ConfigError(
                f"method config: karcher_iters={self.karcher_iters} and ewc_fisher_batches={self.ewc_fisher_batches} must be >= 1"
            )

    def replace(self, **changes: Any) -> ContinualConfig:
        from pipeline.overrides import replace_fields

        return replace_fields(self, "method", changes)

    def for_method(self, fields: tuple[str, ...]) -> dict[str, Any]:
        """The subset of settings a method reads (what enters its run id)."""
        return {f: getattr(self, f) for f in fields}


@dataclass(frozen=True)
class MethodSpec:
    """What a ``--method`` is, declared once in its own module and read by the trainer, the study and the report.

    The registry (:mod:`continual.registry`) is the table of these; the
    study's method lists, the report's row labels and its memory figure all
    derive from it, so a new method is its module plus one line there.
    """

    #: the name users pass to --method (and the run id's method part)
    id: str
    #: its row label in the paper's Table I, verbatim; for a method the paper lacks, the label our tables give it
    label: str
    #: the paper's short name for it, used in running text and figure legends
    paper_name: str
    #: ContinualConfig fields the method reads: only these enter its run id
    config_fields: tuple[str, ...] = ()
    #: appends replay-memory samples to each batch (capacity sweep, memory figure, replay share of a batch)
    replays: bool = False
    #: an upper bound, not a continual-learning method: Table I's first row, never ranked "best"
    reference: bool = False


class ContinualMethod(ABC):
    """Base class: every hook is a no-op, so a method overrides only what it changes.

    Subclasses set :attr:`spec`; the registry builds them as ``cls(config, seed)``.
    """

    spec: ClassVar[MethodSpec]
    #: (stage, column) of the per-frame embedding it needs, or None
    embedding: tuple[str, str] | None = None

    def __init__(self, config: ContinualConfig, seed: int = 0) -> None:
        # seed: for methods with their own random generator (memories); the others ignore it
        self.config = config

    # ---- structure -----------------------------------------------------------
    def training_scenes(self, ctx: TrainContext) -> list[int]:
        """Scene indices whose samples this stage trains on (default: the current scene)."""
        return [ctx.stage]

    # ---- hooks ---------------------------------------------------------------
    def begin_scene(self, ctx: TrainContext) -> None:
        pass

    def replay_draw(self, n: int, ctx: TrainContext) -> np.ndarray | None:
        """Up to ``n`` stored samples (training.sample_records.SAMPLE_DTYPE) to append to the batch."""
        return None

    def extra_loss(self, out: LossOutput, batch: NomadBatch, ctx: TrainContext) -> Tensor | None:
        return None

    def before_optimizer_step(self, ctx: TrainContext) -> None:
        pass

    def after_optimizer_step(self, step: StepInfo, ctx: TrainContext) -> None:
        pass

    def end_scene(self, ctx: TrainContext) -> None:
        pass

    # ---- state -----------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any], ctx: TrainContext) -> None:
        pass

    # ---- inspection ------------------------------------------------------------
    def setting_warnings(self, batch_size: int) -> list[str]:
        """Warnings about the method's settings for a policy trained in batches of ``batch_size`` (logged at the run's start)."""
        return []

    def memory_summary(self) -> dict[str, Any] | None:
        """What ``hyperdcm-pipe memory show`` prints; None for methods without memory."""
        return None

    # ---- what the spec says -------------------------------------------------
    @property
    def name(self) -> str:
        return self.spec.id

    @property
    def config_fields(self) -> tuple[str, ...]:
        return self.spec.config_fields

    @property
    def uses_replay(self) -> bool:
        return self.spec.replays


def parameters_snapshot(model: torch.nn.Module) -> list[torch.Tensor]:
    """Detached copies of the trainable parameters, in ``model.parameters()`` order."""
    return [p.detach().clone() for p in model.parameters() if p.requires_grad]


def trainable(model: torch.nn.Module) -> list[torch.nn.Parameter]:
    return [p for p in model.parameters() if p.requires_grad]


def to_model_device(tensors: list[torch.Tensor] | None, model: torch.nn.Module) -> list[torch.Tensor] | None:
    """``tensors`` on the device of ``model``'s parameters (checkpoints and broadcast state arrive on the CPU)."""
    if tensors is None:
        return None
    device = next(model.parameters()).device
    return [t.to(device) for t in tensors]
