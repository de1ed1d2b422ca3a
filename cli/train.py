"""`hyperdcm-pipe train` and `hyperdcm-pipe memory show`: the training consumer's commands.

Mounted by :mod:`cli.app`. Both read the global ``--config`` / ``--artifacts`` options through the
:class:`cli.session.Session` the app callback puts in ``ctx.obj``. Heavy
imports (torch, diffusers) happen inside the command bodies.

``train --nproc N`` spawns N ranks (:func:`training.distributed.launch`), each
running :func:`train_rank`; under torchrun the command itself is one rank, and
rank 0 takes the run's training lock that the launcher holds otherwise.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

memory_app = typer.Typer(help="Inspect the replay memory of a training run.", no_args_is_help=True)


@memory_app.callback()
def _memory() -> None:
    """Inspect the replay memory of a training run."""


def train(
    ctx: typer.Context,
    method: Annotated[str, typer.Option("--method", "-m", help="none, ewc, si, lwf, tiny-er, visfeat, euc, hyp or joint.")],
    scenes: Annotated[Optional[list[str]], typer.Option("--scenes", "-s", help="Scene order: A,B,C, repeated, or A..C (a range in the config's order); default: as declared in hyperdcm.toml.")] = None,
    preset: Annotated[str, typer.Option("--preset", help="Policy sizes: 'cpu' (2-core demo) or 'paper' (NoMaD's, for GPUs).")] = "cpu",
    epochs_per_scene: Annotated[Optional[int], typer.Option("--epochs-per-scene", help="Epochs per scene (default: 12 for cpu, 20 for paper).")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of initialisation, sampling and replay.")] = 0,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="policy.FIELD=V, train.FIELD=V, method.FIELD=V (or a project-config override).")] = None,
    threads: Annotated[int, typer.Option("--threads", min=1, help="torch CPU threads per process (1 is fastest on a shared 2-core machine; not part of the run id).")] = 1,
    device: Annotated[str, typer.Option("--device", help="torch device, e.g. cpu or cuda (not part of the run id).")] = "cpu",
    nproc: Annotated[Optional[int], typer.Option("--nproc", help="Data-parallel processes on this machine (DistributedDataParallel: gloo on cpu, nccl on cuda, rank r on cuda:r); under torchrun, its WORLD_SIZE. Not part of the run id.")] = None,
    log_to: Annotated[Optional[list[str]], typer.Option("--log", metavar="LOGGER", help="Experiment loggers: tensorboard, wandb, mlflow (repeat it or comma-separate; settings in [train.logging]). Not part of the run id.")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only the final table.")] = False,
) -> None:
    """Train a policy scene after scene with a continual-learning METHOD; rerun the same command to resume."""
    from training import distributed
    from training.launch import plan_run, split_overrides
    from training.results import ResultsTable, format_summary

    env = distributed.torchrun_env()
    n = distributed.check_request(nproc, device, env)
    train_over, project_over = split_overrides(set_ or [])
    session = ctx.obj
    session.overrides = project_over
    quiet = quiet or session.verbosity < 0  # the global -q means what train -q does
    request = TrainRequest(
        config_path=session.config_path, artifacts=session.artifacts, project_overrides=tuple(project_over),
        method=method, scenes=tuple(scenes) if scenes else None, preset=preset, epochs_per_scene=epochs_per_scene,
        seed=seed, train_overrides=train_over, threads=threads, device=device, quiet=quiet, launched=env is None,
        log_to=tuple(log_to or ()),
    )
    if n > 1 and env is not None:  # torchrun started this process as one rank
        distributed.run_torchrun_rank(train_rank, request, device, env)
        return
    runner = session.runner()
    _backends(runner, request.log_to)  # a wrong --log is an error even for a finished run; one stops here before any process starts
    # a finished run is answered from its results, before a rank or a model is built
    plan = plan_run(runner, method, scenes, preset, epochs_per_scene, seed, train_over)
    plan.run_dir.initialise(plan.spec, runner.store)
    results = ResultsTable(plan.run_dir.results_parquet, plan.run_dir.results_json)
    if len(results.stages_done()) == len(plan.spec.scenes):
        if results.repair_json():
            typer.echo(f"warning: {plan.run_dir.results_json} did not hold the rows of {plan.run_dir.results_parquet} "
                       "(a run killed between the two writes); rewritten from them", err=True)
        typer.echo(f"run {plan.spec.run_id} is complete; results in {plan.run_dir.path}")
    else:
        results = _train_locked(plan, runner, request, n)
    typer.echo(format_summary(results.rows))
    typer.echo(f"results: {plan.run_dir.results_parquet}")


def _train_locked(plan: Any, runner: Any, request: TrainRequest, n: int) -> Any:
    """Train (``n`` ranks) holding the run's training lock; returns the results table."""
    import torch

    from training import distributed
    from training.launch import prepare
    from training.results import ResultsTable

    lock = plan.run_dir.training_lock(runner.store.lock_mode)
    if lock.held_by_other():
        typer.echo(
            f"run {plan.spec.run_id}: another process is training it (a study, or another `train`); waiting for it",
            err=True,
        )
    device, threads, log_to = request.device, request.threads, request.log_to
    with lock:
        if n > 1:  # spawn the ranks here; this process only checks, names the run and reports
            backend = "nccl" if torch.device(device).type == "cuda" else "gloo"
            typer.echo(f"run {plan.spec.run_id} in {plan.run_dir.path} ({n} processes, {backend})")
            distributed.launch(train_rank, n, request, device)
            return ResultsTable(plan.run_dir.results_parquet, plan.run_dir.results_json)
        torch.set_num_threads(max(1, threads))
        log = (lambda s: None) if request.quiet else (lambda s: typer.echo(s))
        prepared = prepare(
            runner, request.method, list(request.scenes) if request.scenes else None, request.preset,
            request.epochs_per_scene, request.seed, request.train_overrides, device=device, log=log, plan=plan,
        )  # fmt: skip
        typer.echo(f"run {prepared.spec.run_id} in {prepared.run_dir.path}")
        _run_tracked(prepared, runner, log_to)
        return prepared.trainer.results


@dataclass(frozen=True)
class TrainRequest:
    """What every rank of a data-parallel `train` needs to rebuild the run (picklable)."""

    config_path: Optional[Path]
    artifacts: Optional[Path]
    project_overrides: tuple[str, ...]
    method: str
    scenes: Optional[tuple[str, ...]]
    preset: str
    epochs_per_scene: Optional[int]
    seed: int
    train_overrides: dict[str, dict[str, Any]]
    threads: int
    device: str
    quiet: bool
    #: True when `train --nproc` spawned the ranks (it created the run directory and reports);
    #: False under torchrun, where rank 0 does both
    launched: bool
    #: `--log` as given; rank 0 opens the loggers
    log_to: tuple[str, ...] = ()


def _backends(runner: Any, log_to: tuple[str, ...]) -> list[str]:
    from training.tracking import resolve_backends

    return resolve_backends(log_to, runner.config.config.train.logging)


def _run_tracked(prepared: Any, runner: Any, log_to: tuple[str, ...]) -> None:
    """``trainer.run()`` with the run's experiment loggers open (none asked for: no logger module is imported).

    A logger that cannot start is a ConfigError before the first step; one that fails later is
    switched off with a warning, and the summary says so.
    """
    backends = _backends(runner, log_to)
    if not backends:
        prepared.trainer.run()
        return
    from training.tracking import open_loggers, tracked_run

    loaded = runner.config
    settings = loaded.config.train.logging
    run = tracked_run(
        settings, prepared.spec.run_id, prepared.spec.to_dict(), prepared.run_dir.path, loaded.config.project.name, loaded.base_dir
    )
    tracker = open_loggers(backends, run, warn=lambda s: typer.echo(s, err=True))
    prepared.trainer.tracker = tracker
    prepared.trainer.log_every_steps = settings.every_steps
    failed = True
    try:
        prepared.trainer.run()
        failed = False
    finally:
        tracker.close(failed=failed)
    logged = [n for n in backends if n not in tracker.failures]
    if logged:
        typer.echo(f"logged to {', '.join(logged)} under {run.dir}", err=True)
    if tracker.failures:
        typer.echo(
            "WARNING experiment loggers that stopped during the run (results.parquet is complete): "
            + "; ".join(f"{k}: {v}" for k, v in tracker.failures.items()),
            err=True,
        )


def train_rank(dist: Any, request: TrainRequest) -> None:
    """One rank of a data-parallel run (``dist``: :class:`training.distributed.Dist`).

    Every rank calls ``trainer.run()``, also for a finished run: what it
    trains is decided by the checkpoint alone, which only rank 0 writes and
    only after steps every rank takes part in, so the ranks always agree.
    """
    import torch

    from cli.session import Session
    from training.launch import plan_run, prepare
    from training.results import format_summary

    torch.set_num_threads(max(1, request.threads))
    session = Session(config_path=request.config_path, artifacts=request.artifacts, overrides=list(request.project_overrides))
    speak = dist.is_main and not request.launched  # under torchrun rank 0 reports what the launcher would
    log = (lambda s: typer.echo(s)) if dist.is_main and not request.quiet else (lambda s: None)
    runner = session.runner()
    scenes = list(request.scenes) if request.scenes else None
    plan = plan_run(runner, request.method, scenes, request.preset, request.epochs_per_scene, request.seed, request.train_overrides)
    # before anything of the run directory is read, as `train --nproc` has it before spawning the ranks
    lock = None if request.launched else _take_training_lock(plan, runner, dist)
    try:
        prepared = prepare(
            runner, request.method, scenes, request.preset, request.epochs_per_scene, request.seed, request.train_overrides,
            device=str(dist.device), log=log, dist=dist, initialise=speak, plan=plan,
        )  # fmt: skip
        if speak:
            typer.echo(f"run {prepared.spec.run_id} in {prepared.run_dir.path} (rank 0 of {dist.world})")
        if dist.is_main:
            _run_tracked(prepared, runner, request.log_to)
        else:
            prepared.trainer.run()
    finally:
        if lock is not None:
            lock.__exit__(None, None, None)
    if speak:
        typer.echo(format_summary(prepared.trainer.results.rows))
        typer.echo(f"results: {prepared.run_dir.results_parquet}")


def _take_training_lock(plan: Any, runner: Any, dist: Any) -> Any:
    """Under torchrun: rank 0 takes the run's training lock, without waiting; the held lock (rank 0) or None.

    Why: `train --nproc` takes it in the launcher, but torchrun starts the ranks
    itself, and without it a second job, a `train` or a study's job would train
    the run at the same time, each resuming from the other's checkpoints.
    Rank 0 does not wait for it (its peers would sit in a collective until
    it times out), and every rank learns the outcome before it reads a
    checkpoint, so either all of them train or all stop.
    """
    from pipeline.errors import HyperdcmError, LockTimeoutError
    from pipeline.locks import make_lock

    lock = None
    busy = False
    if dist.is_main:
        lock = make_lock(runner.store.lock_mode, plan.run_dir.training_lock_path, timeout_s=0)
        try:
            lock.__enter__()
        except LockTimeoutError:
            lock, busy = None, True
    if dist.broadcast_object(busy):
        raise HyperdcmError(
            f"run {plan.spec.run_id}: another process is training it (a study, a `train` or another torchrun job; "
            f"lock {plan.run_dir.training_lock_path}); start this job again once it has finished"
        )
    return lock


@memory_app.command("show")
def memory_show(
    ctx: typer.Context,
    run: Annotated[str, typer.Argument(help="Run id (or a unique prefix) under <store>/runs, or a run directory.")],
    stage: Annotated[Optional[int], typer.Option("--stage", help="Show the memory after this stage (1-based; default: latest checkpoint).")] = None,
    fmt: Annotated[str, typer.Option("--format", help="text or json")] = "text",
) -> None:
    """Clusters, their sizes, the scenes each holds and the centre norms of a run's memory."""
    from cli.choices import one_of
    from pipeline.errors import HyperdcmError
    from training.checkpoint import load_checkpoint, resume_checkpoint, stage_checkpoints
    from training.memory_view import memory_from_checkpoint, render_memory
    from training.run_dir import find_run

    one_of(fmt, ("text", "json"))
    session = ctx.obj
    run_dir = find_run(session.store(), run)
    spec = run_dir.spec()
    if stage is not None:
        paths = [p for p in stage_checkpoints(run_dir.checkpoints) if p.name.startswith(f"stage-{stage:02d}-")]
        if not paths:
            have = ", ".join(p.name for p in stage_checkpoints(run_dir.checkpoints)) or "none"
            raise HyperdcmError(f"run {run_dir.run_id} has no checkpoint for stage {stage} (it has: {have})")
        path = paths[0]
    else:
        # what the run itself would resume from: latest.pt, else (moved away) its newest stage checkpoint
        path = resume_checkpoint(run_dir.checkpoints)
        if path is None:
            raise HyperdcmError(f"run {run_dir.run_id} has no checkpoint yet")
    summary = memory_from_checkpoint(load_checkpoint(path), spec, path)
    if fmt == "json":
        typer.echo(json.dumps(summary, indent=2))
    else:
        typer.echo(render_memory(summary, run_dir.run_id, path.name))
