"""The sequential trainer: scene after scene, checkpoint and evaluation after each.

For stage X (the X-th scene of the order) the trainer

1. loads the scene's frames (and embeddings if the method uses them) from
   the artifact store, once per process;
2. calls ``method.begin_scene``; trains ``epochs_per_scene`` epochs over the
   samples of ``method.training_scenes`` (the current scene; all seen scenes
   for ``joint``), each step appending ``method.replay_draw`` samples and
   ``method.extra_loss``; AdamW, cosine schedule with linear warm-up restarted
   per stage (NoMaD's recipe; every method shares it), EMA after every step;
3. calls ``method.end_scene`` and writes a full checkpoint (also every
   ``checkpoint_every_epochs`` epochs inside the stage);
4. evaluates the EMA weights on the test cases of every scene seen so far and
   appends the rows to the results table.

Determinism and resume: all randomness the trainer owns -- goal offsets,
negatives, shuffling, goal masks, diffusion noise and steps, dropout -- is
re-derived at the start of every epoch from (seed, stage, epoch); methods keep
their own generators and save them. Checkpoints are taken at epoch
boundaries, so a run killed anywhere and rerun with the same arguments
repeats the interrupted epoch from the same state and reaches the same
results as an uninterrupted run (bit-identical on the same machine and
thread count). Finished stages (rows in the results table) are skipped.
The process count is not part of the run either: a checkpoint written by
a data-parallel run resumes in one process and vice versa, with results
equal within float tolerance (not bit-identical).

Data parallelism (``--nproc N`` / torchrun; :mod:`training.distributed`): the
trainer takes a :class:`training.distributed.Dist` and calls it at a few
marked points (``self.dist``): every rank assembles the same global batch and
computes on its slice of it (``shard_batch``) through the DDP-wrapped model;
replay draws are made on rank 0 and broadcast (``broadcast_samples``); the
method's other hooks, the EMA, checkpoints, evaluation and the results run on
rank 0 only, and the method's state is broadcast after each scene
(``broadcast_object``); epoch losses are averaged over ranks (``mean``).
With one process each of these is a no-op. Results match a single-process
run within float tolerance, not bit for bit (see that module).

Experiment loggers (``tracker``, :mod:`training.tracking`) get step losses,
the learning rate and replay fraction, epoch losses and memory occupancy, and
every stage's evaluation rows, against the global step; rank 0 only.

Stage cost (``stage_seconds``) is the wall time of the training loop and the
method's hooks, without evaluation and checkpoint writes; after a kill it
counts the time up to the last checkpoint plus the resumed part.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from continual.base import ContinualConfig, ContinualMethod
from continual.hooks import StepInfo, TrainContext
from pipeline.errors import HyperdcmError
from policies.nomad.config import NomadConfig
from policies.nomad.diffusion import NomadDiffusion, nomad_optimizer
from policies.nomad.ema import EmaWeights
from policies.nomad.model import NomadPolicy
from training.checkpoint import (
    Position,
    keep_stage_copy,
    load_checkpoint,
    reading_checkpoint,
    restore_rng,
    resume_checkpoint,
    rng_state,
    save_checkpoint,
    stage_checkpoint_path,
)
from training.config import TrainConfig
from training.data import BatchAssembler, SceneInputs, load_scene, split_lengths
from training.distributed import SINGLE, Dist, StepTrace
from training.evaluate import evaluate_cases
from training.machine import describe_machine, record_machine
from training.memory_view import one_cluster_warning
from training.predictions import PredictionsTable, preview_rows
from training.results import NO_CASES, ResultsTable, defined_mean
from training.run_dir import RunDir, RunSpec
from training.sample_records import SAMPLE_DTYPE
from training.samples import (
    SceneFrames,
    draw_test_cases,
    draw_train_samples,
    mixed_spacing_warning,
    no_test_cause,
    no_train_cause,
    short_trajectories_cause,
    train_sample_frames,
)

if TYPE_CHECKING:  # tracking backends are imported only when a run asks for one
    from training.tracking.base import RunLoggers

Log = Callable[[str], None]


class TrainingDivergedError(HyperdcmError):
    """The training loss became NaN or infinite: the run's settings make it diverge."""


@dataclass(frozen=True)
class EpochDone:
    """Reported to ``on_epoch`` after every finished epoch (progress bars, ETAs)."""

    stage: int  # 0-based
    epoch: int  # 1-based, of ``epochs``
    epochs: int
    scenes_trained: int  # scenes whose samples the stage trains on (joint: all seen)
    stage_steps: int
    stage_seconds: float

#: test cases per (stage, scene) whose waypoints are kept in predictions.parquet (report, Fig. 4)
PREVIEW_CASES = 4

#: evaluation metrics (results.parquet columns) sent to experiment loggers per scene and stage
_TRACKED_METRICS = ("sr", "gc_waypoint_cos", "gc_trajectory_cos", "gc_action_mse", "uc_waypoint_cos", "uc_action_mse", "dist_mse")

# tags of the per-epoch random streams (continual.hooks.SCENE_BATCHES_STREAM, 5, comes after them)
_S_GOALS, _S_PERM, _S_MASK, _S_TORCH, _S_NOISE = range(5)
_S_HEADING = 6  # policy.yaw_augment_px's view shifts


#: a scene with fewer test cases than this (and than train.eval_cases asks for) is warned about
FEW_TEST_CASES = 25


def derive_seed(*parts: int) -> int:
    """A 63-bit seed from integers (NumPy's SeedSequence mixing)."""
    return int(np.random.SeedSequence(list(parts)).generate_state(2, dtype=np.uint64)[0] >> np.uint64(1))


def same_embedding_warning(scene: str, train_embeddings: np.ndarray, method: str, source: tuple[str, str] | None) -> str | None:
    """A warning when every training frame of ``scene`` has one and the same embedding (None otherwise).

    Why: frames whose scene graphs are all empty project to the ball's origin, and a memory that
    clusters by embedding then holds the whole scene in one cluster -- it still trains, but it is
    no longer the method its name says, and nothing else in the run would show it.
    """
    if len(train_embeddings) < 2 or not (train_embeddings == train_embeddings[0]).all():
        return None
    where = "the origin" if not train_embeddings[0].any() else "one point"
    stage, column = source or ("?", "?")
    if stage == "visfeat":  # visual features read the images: the graphs play no part
        cause, check = "its images are all alike", "the scene's recordings (one camera view, a covered or frozen camera?)"
    else:
        cause, check = "empty scene graphs?", "the scene's graph entries (`hyperdcm-pipe cache ls`)"
    return (
        f"WARNING scene {scene}: all {len(train_embeddings)} training frames have the same {stage}.{column} embedding "
        f"({where}: {cause}), so {method} cannot tell them apart and keeps them as one cluster; check "
        f"{check} before comparing this run with others"
    )


@dataclass
class HookTimes:
    """Seconds spent in the method's per-step hooks (the memory's cost), per stage."""

    replay_draw: float = 0.0
    after_step: float = 0.0
    steps: int = 0
    step_seconds: float = 0.0
    per_stage: list[dict[str, float]] = field(default_factory=list)

    @property
    def hook_seconds(self) -> float:
        return self.replay_draw + self.after_step

    def stage_row(self, stage: int) -> dict[str, float]:
        return {"stage": stage + 1, "steps": self.steps, "step_seconds": self.step_seconds, "replay_draw": self.replay_draw, "after_step": self.after_step}


class _Timer:
    """Adds the wall time of a ``with`` block to the float attribute ``name`` of ``target``."""

    def __init__(self, target: Any, name: str) -> None:
        self.target, self.name = target, name

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        setattr(self.target, self.name, getattr(self.target, self.name) + time.perf_counter() - self.t0)


@dataclass(frozen=True)
class _StagePlan:
    """What every step of a stage shares."""

    stage: int
    ctx: TrainContext
    train_scenes: list[int]
    epochs: int
    steps_per_epoch: int
    n_replay: int  # replayed samples appended to each batch
    scheduler: Any  # the stage's LR schedule (diffusers' cosine with warm-up, a LambdaLR)


def memory_occupancy(summary: dict[str, Any] | None) -> dict[str, Any]:
    """The results columns of a memory summary: items held, budget, samples offered, items per cluster."""
    if not summary or summary.get("kind") not in ("reservoir", "clusters"):
        return {"memory_size": 0, "memory_capacity": None, "memory_offered": None, "memory_clusters": None}
    capacity = summary.get("capacity") if summary["kind"] == "reservoir" else summary.get("budget")
    offered = summary.get("seen") if summary["kind"] == "reservoir" else summary.get("offered")
    return {
        "memory_size": int(summary.get("size", 0)),
        "memory_capacity": None if capacity is None else int(capacity),
        "memory_offered": None if offered is None else int(offered),
        "memory_clusters": [int(c["size"]) for c in summary.get("clusters", [])],
    }


class SequentialTrainer:
    def __init__(
        self,
        spec: RunSpec,
        run_dir: RunDir,
        inputs: Mapping[str, SceneInputs],
        policy: NomadConfig,
        train: TrainConfig,
        method_config: ContinualConfig,
        method: ContinualMethod,
        device: str = "cpu",
        log: Log | None = None,
        on_epoch: Callable[[EpochDone], None] | None = None,
        dist: Dist | None = None,
        tracker: RunLoggers | None = None,
        log_every_steps: int = 1,
    ) -> None:
        self.spec = spec
        self.run_dir = run_dir
        self.inputs = inputs
        self.cfg = policy
        self.train_cfg = train
        self.method_cfg = method_config
        self.method = method
        self.device = torch.device(device)
        self.log = log or (lambda s: None)
        self.on_epoch = on_epoch or (lambda e: None)
        self.scene_names = list(spec.scenes)
        self.seed = spec.seed
        self.scenes: dict[int, SceneFrames] = {}
        self.embeddings: dict[int, np.ndarray] = {}
        self.test_cases: dict[int, np.ndarray] = {}
        self.curvature = self._embedding_curvature()
        self.assembler = BatchAssembler(policy, device)
        self.diffusion = NomadDiffusion(policy)
        torch.manual_seed(derive_seed(self.seed, 0xA11))
        self.model = NomadPolicy(policy).to(self.device)
        self.model.train()
        self.optimizer = nomad_optimizer(self.model, policy)
        self.ema = EmaWeights(self.model, policy.ema_power, policy.ema_max_decay)
        self.generator = torch.Generator()
        self._heading_rng: np.random.Generator | None = None  # per epoch, with policy.yaw_augment_px
        self.results = ResultsTable(run_dir.results_parquet, run_dir.results_json)
        self._machine = describe_machine(str(self.device))  # what decides the bits this process's steps give
        self.predictions = PredictionsTable(run_dir.predictions_parquet)
        self.hook_times = HookTimes()
        self.dist = dist or SINGLE
        self.train_model: torch.nn.Module = self.model  # DDP-wrapped in run() when data-parallel
        self.trace = StepTrace.from_env(self.dist.rank)
        self.tracker = tracker
        self.log_every_steps = log_every_steps

    # ---- data -------------------------------------------------------------------------
    def _embedding_curvature(self) -> float:
        if self.method.embedding is None:
            return 1.0
        values = {float(e.manifest.get("config", {}).get("curvature", 1.0)) for i in self.inputs.values() for e in i.embeddings}
        if len(values) > 1:
            raise HyperdcmError(
                f"the {self.method.embedding[0]} entries of these scenes were projected with different curvatures "
                f"{sorted(values)}; rebuild them with one curvature (`hyperdcm-pipe run extract`)"
            )
        return values.pop() if values else 1.0

    def _check_scenes_can_train(self, first: int) -> None:
        """Refuse, before the first step, a later scene that can give no training sample: found only when its
        stage started, it stopped the run after the earlier scenes had been trained."""
        need = train_sample_frames(self.cfg)
        for i in range(first, len(self.scene_names)):
            if i in self.scenes:
                continue
            train, test = split_lengths(self.inputs[self.scene_names[i]])
            if not train or max(train) < need:
                cause = short_trajectories_cause(train, len(test), "train", need)
                raise HyperdcmError(f"scene {self.scene_names[i]} has no training sample: {cause}")

    def _ensure_scenes(self, upto: int) -> None:
        column = self.method.embedding[1] if self.method.embedding else None
        for i in range(upto + 1):
            if i in self.scenes:
                continue
            name = self.scene_names[i]
            scene, emb = load_scene(self.inputs[name], i, self.cfg, self.train_cfg.waypoint_spacing, column)
            if scene.anchors is None or len(scene.anchors["train"]) == 0:
                raise HyperdcmError(f"scene {name} has no training sample: {no_train_cause(scene, self.cfg)}")
            self.scenes[i] = scene
            if emb is not None:
                self.embeddings[i] = emb
                warning = same_embedding_warning(name, emb[scene.anchors["train"].rows], self.spec.method, self.method.embedding)
                if warning:
                    self.log(warning)
            if (mixed := mixed_spacing_warning(name, scene.xy, scene.traj, scene.spacing)) is not None:
                self.log(mixed)
            self.assembler.add_scene(scene)
            self.test_cases[i] = draw_test_cases(scene, self.cfg, self.train_cfg.eval_cases, self.train_cfg.eval_seed)
            cases = len(self.test_cases[i])
            if cases == 0:
                self.log(f"WARNING scene {name}: 0 test cases, its SR is {NO_CASES}: {no_test_cause(scene, self.cfg)}")
            elif cases < min(FEW_TEST_CASES, self.train_cfg.eval_cases):
                # fewer than asked for, and too few to read: one case moves the SR by 100 / cases points
                self.log(
                    f"WARNING scene {name}: only {cases} test cases (train.eval_cases = {self.train_cfg.eval_cases} asked "
                    f"for more), so its SR has a binomial std of up to {50 / math.sqrt(cases):.0f} points and counts "
                    "as much as any other scene's in SR(1~X); record more test trajectories for it"
                )
            self.log(
                f"scene {name}: {scene.num_frames} frames, {len(scene.anchors['train'])} train / "
                f"{len(scene.anchors['test'])} test anchors, {len(self.test_cases[i])} test cases, "
                f"waypoint spacing {scene.spacing:.3f} m"
            )

    def context(self, stage: int) -> TrainContext:
        return TrainContext(
            model=self.model,
            diffusion=self.diffusion,
            assembler=self.assembler,
            policy=self.cfg,
            stage=stage,
            scene_names=self.scene_names,
            scenes=self.scenes,
            embeddings=self.embeddings,
            embedding_curvature=self.curvature,
            generator=self.generator,
            seed=self.seed,
            batch_size=self.cfg.batch_size,
        )

    # ---- checkpoints ------------------------------------------------------------------
    def _payload(self, pos: Position, scheduler: Any) -> dict[str, Any]:
        return {
            "run_id": self.spec.run_id,
            "position": pos.to_dict(),
            "model": self.model.state_dict(),
            "ema": self.ema.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "lr_scheduler": scheduler.state_dict() if scheduler is not None else None,
            "method": self.method.state_dict(),
            "rng": rng_state(self.generator),
        }

    def _own_checkpoint(self, path: Path) -> dict[str, Any]:
        state = load_checkpoint(path)
        if state.get("run_id") != self.spec.run_id:
            raise HyperdcmError(f"{path} belongs to run {state.get('run_id')}, not {self.spec.run_id}; move it away")
        return state

    def _resume(self, path: Path | None, state: dict[str, Any] | None) -> tuple[Position, dict[str, Any] | None]:
        """Restore the run from ``state``, the checkpoint at ``path`` (:meth:`_resume_state`); a fresh run without one."""
        if path is None or state is None:
            return Position(), None
        with reading_checkpoint(path):
            pos = Position.from_dict(state["position"])
            if not 0 <= pos.stage < len(self.scene_names):
                raise IndexError(f"its stage {pos.stage} is not one of the run's {len(self.scene_names)} scenes")
            if not pos.stage_done and pos.epoch > 0 and state.get("lr_scheduler") is None:
                # without it the stage would start its schedule over on top of the mid-stage weights: a silent mix
                raise KeyError(f"lr_scheduler: it stops inside stage {pos.stage + 1} (epoch {pos.epoch}) but holds no LR schedule")
            self.model.load_state_dict(state["model"])
            self.ema.load_state_dict(state["ema"])
            self.optimizer.load_state_dict(state["optimizer"])
            restore_rng(state["rng"], self.generator)
        # loading the scenes reads the store, not the checkpoint: its errors are reported as they are
        self._ensure_scenes(pos.stage)
        ctx = self.context(pos.stage)
        with reading_checkpoint(path):
            self.method.load_state_dict(state["method"], ctx)
        name = self.scene_names[pos.stage]
        if self.dist.is_main and pos.stage_done and not stage_checkpoint_path(self.run_dir.checkpoints, pos.stage, name).exists():
            keep_stage_copy(self.run_dir.checkpoints, pos.stage, name)  # killed between the two writes
        where = "finished" if pos.stage_done else f"at epoch {pos.epoch}"
        self.log(f"resuming {self.spec.run_id} from {path.name}: stage {pos.stage + 1} ({self.scene_names[pos.stage]}) {where}")
        return pos, state

    # ---- the loop -----------------------------------------------------------------------
    def _resume_state(self) -> tuple[Path | None, dict[str, Any] | None]:
        """The checkpoint a run resumes from and its state, read once (both steps of :meth:`run` use it)."""
        path = resume_checkpoint(self.run_dir.checkpoints)
        return (path, self._own_checkpoint(path)) if path is not None else (None, None)

    def _evaluate_missing_stages(self, path: Path, state: dict[str, Any]) -> None:
        """Evaluate again, from their stage checkpoints, the finished stages whose rows results.parquet lacks.

        Why: the loop in :meth:`run` evaluates only from the stage it resumes at, so rows lost
        earlier (a deleted table, or a damaged one moved away) would otherwise stay lost, and the
        run would report SR(1~X) and Drop without its first stages. The evaluation is seeded by
        (eval seed, run seed, stage, scene), so the rows come back as they were.
        """
        with reading_checkpoint(path):
            resume_stage = int(state["position"]["stage"])
        done = self.results.stages_done()
        missing = [s for s in range(min(resume_stage, len(self.scene_names))) if s + 1 not in done]
        if not missing:
            return
        method = copy.deepcopy(self.method)  # a stage's method state must not leak into the resumed run's
        for stage in missing:
            name = self.scene_names[stage]
            stage_path = stage_checkpoint_path(self.run_dir.checkpoints, stage, name)
            if not stage_path.exists():
                raise HyperdcmError(
                    f"{self.results.parquet} lacks the rows of stage {stage + 1} ({name}) and its checkpoint {stage_path} "
                    "is gone, so they cannot be evaluated again; restore either file, or move the run directory "
                    f"{self.run_dir.path} away to train the run again from the start"
                )
            state = self._own_checkpoint(stage_path)
            with reading_checkpoint(stage_path):
                pos = Position.from_dict(state["position"])
                self.model.load_state_dict(state["model"])
                self.ema.load_state_dict(state["ema"])
            self._ensure_scenes(stage)
            with reading_checkpoint(stage_path):
                method.load_state_dict(state["method"], self.context(stage))
            self._note_machine(stage)
            self.results.add_stage(self._evaluate(stage, pos, method))
            self.log(f"stage {stage + 1} ({name}) had no results rows: evaluated again from {stage_path.name}")
            self.log(self._stage_line(stage))

    def run(self) -> list[dict[str, Any]]:
        if self.dist.is_main:
            for warning in self.method.setting_warnings(self.cfg.batch_size):
                self.log(warning)
        path, saved = self._resume_state()
        if self.dist.is_main and path is not None and saved is not None:
            self._evaluate_missing_stages(path, saved)
        pos, state = self._resume(path, saved)
        self._check_scenes_can_train(pos.stage)
        self.train_model = self.dist.wrap(self.model)
        n_stages = len(self.scene_names)
        stage = pos.stage
        while stage < n_stages:
            self._ensure_scenes(stage)
            if not pos.stage_done:
                mid = state is not None and pos.epoch > 0 and pos.stage == stage
                sched_state = state.get("lr_scheduler") if (mid and state is not None) else None
                self._note_machine(stage)
                self._train_stage(stage, pos, resume_scheduler=sched_state)
            if self.dist.is_main and stage + 1 not in self.results.stages_done():
                self._note_machine(stage)
                self.results.add_stage(self._evaluate(stage, pos))
                self.log(self._stage_line(stage))
                self._track_stage(stage, pos.global_step)
            stage += 1
            pos = Position(stage=stage, global_step=pos.global_step)
            state = None
        return self.results.rows

    def _note_machine(self, stage: int) -> None:
        """Keep in the run folder which kind of machine trains or evaluates ``stage`` (0-based); rank 0 writes."""
        if self.dist.is_main:
            record_machine(self.run_dir.path, stage + 1, self._machine)

    def _scheduler(self, total_steps: int, warmup_steps: int) -> Any:
        from diffusers.optimization import get_cosine_schedule_with_warmup

        return get_cosine_schedule_with_warmup(self.optimizer, num_warmup_steps=warmup_steps, num_training_steps=total_steps)

    def _train_stage(self, stage: int, pos: Position, resume_scheduler: dict[str, Any] | None) -> None:
        plan = self._plan_stage(stage, resume_scheduler)
        if resume_scheduler is None:
            pos.epoch, pos.stage_steps, pos.stage_seconds, pos.hook_seconds, pos.epoch_losses = 0, 0, 0.0, 0.0, []
            if self.train_cfg.ema_per_stage and stage > 0:
                # a fresh average from the stage's first weights; a resume inside the stage restores the saved one
                self.ema = EmaWeights(self.model, self.cfg.ema_power, self.cfg.ema_max_decay)
            with _Timer(pos, "stage_seconds"):
                if self.dist.is_main:
                    self.method.begin_scene(plan.ctx)
        times = HookTimes()
        hook_base = pos.hook_seconds  # hook time before a resume
        for epoch in range(pos.epoch, plan.epochs):
            with _Timer(pos, "stage_seconds"):
                sums = self._train_epoch(plan, epoch, pos, times)
            self._check_finite(plan, epoch, sums)
            pos.epoch = epoch + 1
            pos.hook_seconds = times.hook_seconds + hook_base
            pos.epoch_losses.append({k: v / max(plan.steps_per_epoch, 1) for k, v in sums.items()})
            self._epoch_done(plan, epoch, pos)
        with _Timer(pos, "stage_seconds"):
            if self.dist.is_main:
                self.method.end_scene(plan.ctx)
            self._share_method_state(plan.ctx)
        pos.stage_done = True
        self.hook_times.per_stage.append(times.stage_row(stage))
        if self.dist.is_main:
            save_checkpoint(self.run_dir.checkpoints, self._payload(pos, None), stage_name=self.scene_names[stage])

    def _check_finite(self, plan: _StagePlan, epoch: int, sums: dict[str, float]) -> None:
        """Stop a run whose loss is no longer finite, before the epoch is checkpointed.

        Why: NaN weights still evaluate, to SR 0 and NaN cosines that the results table and the
        summary show as if they were measured, and every later stage would go on from them. The
        summed loss is averaged over ranks first, so in data-parallel training every rank stops.
        """
        bad = {k: v for k, v in sums.items() if not math.isfinite(v)}
        if not bad:
            return
        name = self.scene_names[plan.stage]
        if "extra" in bad and "diffusion" not in bad:  # only the method's term: its penalty or distillation blew up
            fix = f"lower the strength of {self.spec.method} (its method.*_lambda setting)"
        else:
            fix = f"lower policy.lr (now {self.cfg.lr:g}) or set policy.grad_clip_norm (now {self.cfg.grad_clip_norm})"
            if self.cfg.action_aux_weight:  # its term is in the loss summed here, so it may be what blew up
                fix += f", or lower policy.action_aux_weight (now {self.cfg.action_aux_weight:g})"
        raise TrainingDivergedError(
            f"run {self.spec.run_id}: the training loss became {', '.join(f'{k} {v}' for k, v in bad.items())} in stage "
            f"{plan.stage + 1} ({name}) epoch {epoch + 1}: the weights diverged, so this epoch was not checkpointed and "
            f"nothing was evaluated; {fix} -- a changed setting names a new run"
        )

    def _plan_stage(self, stage: int, resume_scheduler: dict[str, Any] | None) -> _StagePlan:
        """The stage's scenes, step counts and LR schedule (restored mid-stage from ``resume_scheduler``)."""
        ctx = self.context(stage)
        train_scenes = self.method.training_scenes(ctx)
        self._ensure_scenes(max(train_scenes))
        n_samples = sum(len(self.scenes[i].anchors["train"]) for i in train_scenes)  # type: ignore[index]
        b = self.cfg.batch_size
        steps_per_epoch = math.ceil(n_samples / b)
        epochs = self.train_cfg.epochs_per_scene
        scheduler = self._scheduler(epochs * steps_per_epoch, round(self.cfg.warmup_epochs * steps_per_epoch))
        if resume_scheduler is not None:
            # a new LambdaLR has just set the groups' lr to its step-0 value; the saved state only
            # restores the scheduler's counters, so put the lr of the next step back explicitly
            scheduler.load_state_dict(resume_scheduler)
            for group, lr in zip(self.optimizer.param_groups, scheduler.get_last_lr()):
                group["lr"] = lr
        n_replay = round(self.method_cfg.replay_ratio * b) if self.method.uses_replay else 0
        return _StagePlan(stage, ctx, train_scenes, epochs, steps_per_epoch, n_replay, scheduler)

    def _train_epoch(self, plan: _StagePlan, epoch: int, pos: Position, times: HookTimes) -> dict[str, float]:
        """One epoch's steps on freshly drawn samples; the summed losses (averaged over ranks when data-parallel)."""
        stage, b = plan.stage, self.cfg.batch_size
        torch.manual_seed(derive_seed(self.seed, stage, epoch, _S_TORCH))
        self.generator.manual_seed(derive_seed(self.seed, stage, epoch, _S_NOISE))
        parts = [draw_train_samples(self.scenes[i], self.cfg, np.random.default_rng([self.seed, stage, epoch, _S_GOALS, i])) for i in plan.train_scenes]
        samples = np.concatenate(parts) if parts else np.zeros(0, SAMPLE_DTYPE)
        order = np.random.default_rng([self.seed, stage, epoch, _S_PERM]).permutation(len(samples))
        mask_rng = np.random.default_rng([self.seed, stage, epoch, _S_MASK])
        self._heading_rng = np.random.default_rng([self.seed, stage, epoch, _S_HEADING]) if self.cfg.yaw_augment_px else None
        sums = {"loss": 0.0, "diffusion": 0.0, "extra": 0.0}
        for k in range(plan.steps_per_epoch):
            with _Timer(times, "step_seconds"):
                losses = self._step(plan, epoch, samples[order[k * b : (k + 1) * b]], mask_rng, pos, times)
            times.steps += 1
            for key, value in losses.items():
                sums[key] += value
        if self.dist.enabled:  # each rank summed its share of the loss; their mean is the batch loss
            sums = dict(zip(sums, self.dist.mean(list(sums.values()))))
        return sums

    def _step(self, plan: _StagePlan, epoch: int, current: np.ndarray, mask_rng: np.random.Generator, pos: Position, times: HookTimes) -> dict[str, float]:
        """One optimizer step on ``current`` plus the method's replay; its losses as floats."""
        cfg, ctx, main = self.cfg, plan.ctx, self.dist.is_main  # rank 0, or the only process: method hooks, EMA
        replay = None
        if plan.n_replay:
            with _Timer(times, "replay_draw"):
                drawn = self.method.replay_draw(plan.n_replay, ctx) if main else None
                replay = self.dist.broadcast_samples(drawn, SAMPLE_DTYPE)
        batch_samples = current if replay is None or len(replay) == 0 else np.concatenate([current, replay])
        goal_mask = mask_rng.random(len(batch_samples)) < cfg.goal_mask_prob
        rows, shard = self.dist.shard_batch(batch_samples, goal_mask)
        shifts = None
        if self._heading_rng is not None:
            shifts = self._heading_rng.integers(-cfg.yaw_augment_px, cfg.yaw_augment_px + 1, len(batch_samples))[rows]
        self.trace.record(plan.stage, epoch, pos.global_step, batch_samples, shard, replay, goal_mask, shifts)
        batch = self.assembler.assemble(batch_samples[rows], goal_mask[rows], shifts=shifts)
        out = self.diffusion.loss(self.train_model, batch, self.generator, shard)
        extra = self.method.extra_loss(out, batch, ctx)
        loss = out.total if extra is None else out.total + extra
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if main:  # before clipping: SI separates the task gradient from the penalty's exactly
            self.method.before_optimizer_step(ctx)
        if cfg.grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip_norm)
        lr = self.optimizer.param_groups[0]["lr"]  # this step's, before the schedule moves on
        self.optimizer.step()
        plan.scheduler.step()
        if main:
            self.ema.step(self.model)
        pos.global_step += 1
        pos.stage_steps += 1
        losses = {
            "loss": float(loss.detach()),
            "diffusion": float(out.diffusion.detach()),
            "extra": float(extra.detach()) if extra is not None else 0.0,
        }
        with _Timer(times, "after_step"):
            if main:
                self.method.after_optimizer_step(StepInfo(current, replay, epoch, epoch == 0, pos.global_step, losses["loss"]), ctx)
        if self.tracker is not None and main and pos.global_step % self.log_every_steps == 0:
            replay_fraction = (0 if replay is None else len(replay)) / max(len(batch_samples), 1)
            self.tracker.log_metrics(
                {
                    "train/loss": losses["loss"],
                    "train/diffusion_loss": losses["diffusion"],
                    "train/extra_loss": losses["extra"],
                    "train/lr": lr,
                    "train/replay_fraction": replay_fraction,
                },
                pos.global_step,
            )
        return losses

    def _epoch_done(self, plan: _StagePlan, epoch: int, pos: Position) -> None:
        """After an epoch: loggers, the log line, ``on_epoch``, and the periodic checkpoint."""
        main = self.dist.is_main
        if self.tracker is not None and main:
            self._track_epoch(plan.stage, epoch, pos)
        self.log(
            f"[{self.spec.method}] stage {plan.stage + 1}/{len(self.scene_names)} ({self.scene_names[plan.stage]}) epoch {epoch + 1}/{plan.epochs} "
            f"loss {pos.epoch_losses[-1]['loss']:.4f} steps {pos.stage_steps} {pos.stage_seconds:.1f}s"
        )
        self.on_epoch(EpochDone(plan.stage, epoch + 1, plan.epochs, len(plan.train_scenes), pos.stage_steps, pos.stage_seconds))
        every = self.train_cfg.checkpoint_every_epochs
        if main and every and pos.epoch < plan.epochs and pos.epoch % every == 0:
            save_checkpoint(self.run_dir.checkpoints, self._payload(pos, plan.scheduler))

    # ---- experiment logging ------------------------------------------------------------
    def _track_epoch(self, stage: int, epoch: int, pos: Position) -> None:
        assert self.tracker is not None
        metrics: dict[str, float | int | None] = {f"epoch/{k}": v for k, v in pos.epoch_losses[-1].items()}
        metrics |= {"epoch/stage": stage + 1, "epoch/epoch": epoch + 1}
        summary = self.method.memory_summary()
        if summary:
            size = int(summary.get("size", 0))
            metrics["memory/size"] = size
            metrics["memory/clusters"] = len(summary.get("clusters", []))
            capacity = summary.get("capacity") or getattr(self.method_cfg, "memory_size", None)
            if capacity:
                metrics["memory/occupancy"] = size / float(capacity)
        self.tracker.log_metrics(metrics, pos.global_step)

    def _track_stage(self, stage: int, step: int) -> None:
        if self.tracker is None:
            return
        rows = [r for r in self.results.rows if r["stage"] == stage + 1]
        metrics: dict[str, float | int | None] = {"eval/stage": stage + 1, "eval/sr_seen": defined_mean([r["sr"] for r in rows])}
        for r in rows:
            for key in (*_TRACKED_METRICS, "n_cases"):
                value = r.get(key)
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    metrics[f"eval/{r['eval_scene']}/{key}"] = value
        metrics["stage/seconds"] = rows[0]["stage_seconds"] if rows else None
        metrics["stage/steps"] = rows[0]["stage_steps"] if rows else None
        self.tracker.log_metrics(metrics, step)

    def _share_method_state(self, ctx: TrainContext) -> None:
        """Data-parallel: rank 0's method state (Fisher, importance, teacher, memory) into every rank's copy.

        The other ranks use theirs only in ``extra_loss``, which must see the
        same penalty terms as rank 0's.
        """
        if self.dist.enabled:
            shared = self.dist.broadcast_object(self.method.state_dict() if self.dist.is_main else None)
            if not self.dist.is_main:
                self.method.load_state_dict(shared, ctx)

    # ---- evaluation ---------------------------------------------------------------------
    def _evaluate(self, stage: int, pos: Position, method: ContinualMethod | None = None) -> list[dict[str, Any]]:
        """The results rows of ``stage``: the EMA weights on every scene seen so far; ``method``: whose memory to record (default: the run's)."""
        t0 = time.perf_counter()
        ema_model = self.ema.averaged(self.model)
        tc = self.train_cfg
        rows = []
        previews: list[dict[str, Any]] = []
        last = pos.epoch_losses[-1] if pos.epoch_losses else {"loss": float("nan"), "diffusion": float("nan"), "extra": float("nan")}
        summary = (method or self.method).memory_summary()
        occupancy = memory_occupancy(summary)
        lumped = one_cluster_warning(summary, self.spec.method)
        if lumped and self.dist.is_main:
            self.log(lumped)
        for i in range(stage + 1):
            m, preview = evaluate_cases(
                ema_model, self.diffusion, self.assembler, self.test_cases[i], tc.success_delta, tc.success_fraction,
                # the run seed pairs the evaluation noise across methods and makes seeds independent replicates
                seed=[tc.eval_seed, self.seed, stage, i], preview=PREVIEW_CASES,
            )
            ident = {
                "run_id": self.spec.run_id,
                "method": self.spec.method,
                "seed": self.seed,
                "stage": stage + 1,
                "stage_scene": self.scene_names[stage],
                "eval_scene": self.scene_names[i],
            }
            previews += preview_rows(ident, self.test_cases[i], preview)
            rows.append(
                {
                    **ident,
                    "preset": self.spec.preset,
                    **m.to_dict(),
                    "success_delta": tc.success_delta,
                    "train_loss": last["loss"],
                    "train_diffusion_loss": last["diffusion"],
                    "train_extra_loss": last["extra"],
                    "stage_seconds": pos.stage_seconds,
                    "stage_steps": pos.stage_steps,
                    "hook_seconds": pos.hook_seconds,
                    **occupancy,
                    "waypoint_spacing_m": self.scenes[i].spacing,
                }
            )
        seconds = time.perf_counter() - t0
        for r in rows:
            r["eval_seconds"] = seconds
        # before the results table: a stage counts as done once its results rows exist
        self.predictions.add_stage(stage + 1, previews)
        return rows

    def _stage_line(self, stage: int) -> str:
        rows = [r for r in self.results.rows if r["stage"] == stage + 1]
        seen = defined_mean([r["sr"] for r in rows])
        per = " ".join(f"{r['eval_scene']}:{NO_CASES if r['sr'] is None else format(r['sr'], '.0f')}" for r in rows)
        return (
            f"[{self.spec.method}] after 1~{self.scene_names[stage]}: SR(seen) {NO_CASES if seen is None else format(seen, '.1f')}  ({per})  "
            f"{rows[0]['stage_steps']} steps, {rows[0]['stage_seconds']:.1f}s training, {rows[0]['eval_seconds']:.1f}s eval"
        )
