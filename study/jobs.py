"""One study job, run on a worker process: train a method (or find it trained), then evaluate it online.

Workers are spawned processes (:func:`study.runner.slot_loop`) running one job at a time with one torch
thread: on a 2-core laptop two single-threaded trainings beat one two-threaded one. A job sends event
tuples through its own pipe (``put``, as on a queue) so the parent can show progress, and ends with a
``("result", label, JobOutcome)`` or ``("error", label, message)`` event; its
stdout and stderr (warnings, the traceback of a failure, a crash's fault
dump) go to its log file. A job holds its run directory's lock while it
trains, so two studies on one store never train one run at once: the second
waits, then finds the run complete.
"""

from __future__ import annotations

import os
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
    #: seconds the closed loop drove episodes: 0 without a closed loop or when its results were read back
    online_seconds: float
    #: the closed loop's results were stored from an earlier study with these settings, and read back
    online_reused: bool = False


def _session(args: SessionArgs) -> StudySession:
    return args.make_session(config_path=args.config_path, artifacts=args.artifacts, overrides=list(args.overrides))


def _runner_and_overrides(job: TrainJob, args: SessionArgs) -> tuple[Any, dict[str, dict[str, Any]]]:
    from training.launch import split_overrides

    train_over, project_over = split_overrides(list(job.sets))
    session = _session(replace(args, overrides=args.overrides + tuple(project_over)))
    return session.runner(), train_over


def prepare_job(job: TrainJob, args: SessionArgs, on_epoch: Any = None) -> Any:
    """The job's :class:`training.launch.PreparedRun` (cheap: builds the model, trains nothing)."""
    from training.launch import prepare

    runner, train_over = _runner_and_overrides(job, args)
    return prepare(runner, job.method, list(job.scenes), job.preset, job.epochs_per_scene, job.seed, train_over, on_epoch=on_epoch)


def is_complete(prepared: Any) -> bool:
    return len(prepared.trainer.results.stages_done()) == len(prepared.spec.scenes)


def run_job(job: TrainJob, args: SessionArgs, queue: Any) -> JobOutcome:
    """Train ``job`` to completion (resuming a partial run), then its online evaluation."""
    import torch

    from training.launch import plan_run, prepare

    torch.set_num_threads(1)

    def on_epoch(e: Any) -> None:
        queue.put(("epoch", job.label, e.stage, e.epoch, e.epochs, e.scenes_trained))

    runner, train_over = _runner_and_overrides(job, args)
    plan = plan_run(runner, job.method, list(job.scenes), job.preset, job.epochs_per_scene, job.seed, train_over)
    # a second study on this store, a `train` of the same run, or an orphaned job would otherwise train it at
    # once; the trainer's state is read inside the lock
    lock = plan.run_dir.training_lock(runner.store.lock_mode)
    if lock.held_by_other():
        queue.put(("waiting", job.label, str(plan.run_dir.path)))
    with lock:
        prepared = prepare(runner, job.method, list(job.scenes), job.preset, job.epochs_per_scene, job.seed, train_over, on_epoch=on_epoch, plan=plan)
        queue.put(("start", job.label, str(prepared.run_dir.path)))
        t0 = time.perf_counter()
        trained = not is_complete(prepared)
        if trained:
            prepared.trainer.run()
        train_s = time.perf_counter() - t0
        online_s, reused = 0.0, False
        if job.online.episodes_per_scene > 0:
            queue.put(("online", job.label))
            online_s, reused = evaluate_online(job, prepared.run_dir.path)
    return JobOutcome(job, prepared.run_dir.path, trained, train_s, online_s, reused)


def evaluate_online(job: TrainJob, run_dir: Path) -> tuple[float, bool]:
    """The job's closed loop (``evaluate_run_online``'s two steps): (seconds it drove episodes, whether stored
    results were read back instead).

    Why not time the whole call: reading stored results back takes a tenth of a second or so, which a
    threshold on the time cannot tell from an evaluation; the progress then printed "online evaluation 0s"
    and averaged those reads into the closed loop's ETA.
    """
    from evaluation.learned_policy import plan_run_evaluation

    t0 = time.perf_counter()
    plan = plan_run_evaluation(
        run_dir, scenes=list(job.scenes), config=job.online.engine_config(),
        episode_config=job.online.episode_config(), **job.online.seeds(job.seed),
    )
    if plan.cached() is not None:
        return 0.0, True
    plan.run_episodes(None, None)
    return time.perf_counter() - t0, False


def die_with_parent() -> None:
    """Have the kernel end this process when the study's process dies (Linux; elsewhere a no-op).

    Why: a parent killed with SIGKILL (or an out-of-memory kill) runs no cleanup, and an orphaned job would go
    on training for hours beside the rerun the user starts.
    """
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def job_process(job: TrainJob, args: SessionArgs, queue: Any, log: str, parent: int) -> None:
    """Run one job on a worker process: ``job`` with its output in ``log``; the last event says how it ended."""
    import faulthandler
    import signal
    import sys
    import traceback

    die_with_parent()
    if os.getppid() != parent:  # the parent died before the line above took effect
        return
    # A terminal's Ctrl-C reaches every process of the group: the parent stops the jobs itself, so a job that
    # raised KeyboardInterrupt here would only report a failure nobody caused.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Appended to, never truncated: a second study on this store and report folder runs the same job (it waits
    # for the run's lock), and truncating would wipe the log of the job still training; a rerun keeps the
    # traceback of the failure it follows.
    with open(log, "a", buffering=1) as out:
        os.dup2(out.fileno(), 1)
        os.dup2(out.fileno(), 2)
        faulthandler.enable(out)  # a segfault in torch or a native library leaves its stack here
        print(f"\n=== study job {job.label} (pid {os.getpid()}, {time.strftime('%Y-%m-%d %H:%M:%S')}) ===", flush=True)
        try:
            outcome = run_job(job, args, queue)
        except Exception as exc:
            traceback.print_exc()
            sys.stderr.flush()
            queue.put(("error", job.label, f"{type(exc).__name__}: {exc}"))
            return
        print(f"done: {'trained' if outcome.trained else 'found trained'} in {outcome.train_seconds:.0f}s", flush=True)
        queue.put(("result", job.label, outcome))
