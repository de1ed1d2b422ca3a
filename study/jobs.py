"""One study job, run in a worker process: train a method (or find it trained), then evaluate it online.

Workers are spawned processes with one torch thread each: on a 2-core
laptop two single-threaded trainings beat one two-threaded one. A worker
sends :class:`JobEvent` tuples through a queue so the parent can show
progress; it returns a :class:`JobOutcome`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from study.frontend import SessionFactory, StudySession
from study.plan import TrainJob


@dataclass(frozen=True)
class SessionArgs:
    """What a worker needs to rebuild the parent's session (all paths absolute)."""

    config_path: Path
    artifacts: Path | None
    overrides: tuple[str, ...]
    make_session: SessionFactory


@dataclass(frozen=True)
class JobOutcome:
    job: TrainJob
    run_dir: Path
    trained: bool  # False: the run was already complete in the store
    train_seconds: float
    online_seconds: float


def _session(args: SessionArgs) -> StudySession:
    return args.make_session(config_path=args.config_path, artifacts=args.artifacts, overrides=list(args.overrides))


def prepare_job(job: TrainJob, args: SessionArgs, on_epoch: Any = None) -> Any:
    """The job's :class:`training.launch.PreparedRun` (cheap: builds the model, trains nothing)."""
    from training.launch import prepare, split_overrides

    train_over, project_over = split_overrides(list(job.sets))
    session = _session(replace(args, overrides=args.overrides + tuple(project_over)))
    runner = session.runner()
    return prepare(runner, job.method, list(job.scenes), job.preset, job.epochs_per_scene, job.seed, train_over, on_epoch=on_epoch)


def is_complete(prepared: Any) -> bool:
    return len(prepared.trainer.results.stages_done()) == len(prepared.spec.scenes)


def run_job(job: TrainJob, args: SessionArgs, queue: Any) -> JobOutcome:
    """Train ``job`` to completion (resuming a partial run), then its online evaluation."""
    import torch

    torch.set_num_threads(1)

    def on_epoch(e: Any) -> None:
        queue.put(("epoch", job.label, e.stage, e.epoch, e.epochs, e.scenes_trained))

    prepared = prepare_job(job, args, on_epoch)
    queue.put(("start", job.label, str(prepared.run_dir.path)))
    t0 = time.perf_counter()
    trained = not is_complete(prepared)
    if trained:
        prepared.trainer.run()
    train_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    if job.online.episodes_per_scene > 0:
        from evaluation.learned_policy import evaluate_run_online

        queue.put(("online", job.label))
        evaluate_run_online(
            prepared.run_dir.path, scenes=list(job.scenes), config=job.online.engine_config(),
            episode_config=job.online.episode_config(), **job.online.seeds(job.seed),
        )
    return JobOutcome(job, prepared.run_dir.path, trained, train_s, time.perf_counter() - t1)
