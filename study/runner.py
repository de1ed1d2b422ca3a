"""Run a :class:`study.plan.StudyPlan`: simulate, extract, train every job in a process pool, evaluate, report.

Every step is cached: recordings that are up to date are kept, extraction
reuses its store entries, a complete training run is read back (a partial
one resumes from its last checkpoint), online results are reused when their
settings match, so a second run of the same study only re-renders the
report. A job that fails does not stop the others; the report covers the
finished runs and the study then raises an error naming the failed ones.
"""

from __future__ import annotations

import multiprocessing
import os
import platform
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from queue import Empty
from typing import Any

from pipeline.errors import HyperdcmError
from study.frontend import Echo, StudyFrontend, StudySession
from study.jobs import JobOutcome, SessionArgs, run_job
from study.plan import StudyPlan, TrainJob
from study.progress import ONLINE_CACHED_S, StudyProgress


class StudyError(HyperdcmError):
    """Some runs of the study failed; the others are reported."""

    exit_code = 8


@dataclass
class StudyResult:
    report: Path | None
    outcomes: list[JobOutcome] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)


def default_workers() -> int:
    return max(1, min(os.cpu_count() or 1, 8))


def simulate(plan: StudyPlan, frontend: StudyFrontend) -> float:
    from sim.generate import generate_dataset

    t0 = time.perf_counter()
    frontend.echo(f"simulating scenes {','.join(plan.scenes)} into {plan.data_dir} (seed {plan.sim_seed})")
    show = frontend.sim_progress(plan.data_dir)
    generate_dataset(plan.data_dir, list(plan.scenes), seed=plan.sim_seed, config=plan.sim, progress=show)
    return time.perf_counter() - t0


def extract(session: StudySession, frontend: StudyFrontend) -> float:
    t0 = time.perf_counter()
    runner = session.runner()
    graph = runner.plan(runner.registry.names)
    with frontend.extraction_events() as events:
        summary = runner.run(graph, events)
    frontend.echo(f"extraction: {len(summary.computed)} built, {len(summary.hits)} cached")
    return time.perf_counter() - t0


def train_all(jobs: list[TrainJob], args: SessionArgs, workers: int, echo: Echo) -> tuple[list[JobOutcome], dict[str, str]]:
    """Run the jobs on ``workers`` spawned processes, showing progress; returns outcomes and failures."""
    progress = StudyProgress(jobs, echo, workers=workers)
    ctx = multiprocessing.get_context("spawn")
    outcomes: list[JobOutcome] = []
    failed: dict[str, str] = {}
    with ctx.Manager() as manager:
        queue = manager.Queue()
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures: dict[Future[JobOutcome], TrainJob] = {pool.submit(run_job, j, args, queue): j for j in jobs}
            pending = set(futures)
            try:
                while pending:
                    done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                    _drain(queue, progress)
                    for fut in done:
                        job = futures[fut]
                        try:
                            out = fut.result()
                        except Exception as exc:  # a failed run must not stop the others
                            failed[job.label] = f"{type(exc).__name__}: {exc}"
                            progress.job_done(job.label, f"FAILED ({failed[job.label]})", trained=False)
                            continue
                        outcomes.append(out)
                        note = f"trained in {out.train_seconds:.0f}s" if out.trained else "already trained (cached)"
                        if out.online_seconds > ONLINE_CACHED_S:
                            note += f", online evaluation {out.online_seconds:.0f}s"
                        progress.job_done(job.label, note, trained=out.trained, online_seconds=out.online_seconds)
                    progress.tick()
            except KeyboardInterrupt:
                for fut in pending:
                    fut.cancel()
                raise
            _drain(queue, progress)
    return outcomes, failed


def _drain(queue: Any, progress: StudyProgress) -> None:
    while True:
        try:
            progress.handle(queue.get_nowait())
        except Empty:
            return


def provenance(plan: StudyPlan, seconds: dict[str, float], workers: int) -> dict[str, Any]:
    return {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "study": plan.name,
        "methods": list(plan.methods),
        "seeds": list(plan.seeds),
        "scenes": list(plan.scenes),
        "preset": plan.preset,
        "epochs_per_scene": plan.epochs_per_scene,
        "train_overrides": list(plan.train_sets),
        "online": asdict(plan.online),
        "capacity_sweep": {"sizes": list(plan.sweep_capacities), "methods": list(plan.sweep_methods), "seeds": list(plan.sweep_seeds)}
        if plan.sweep_capacities
        else "none",
        "simulator": {"seed": plan.sim_seed, "data": str(plan.data_dir), **plan.sim.__dict__},
        "workers": workers,
        "seconds": {k: round(v, 1) for k, v in seconds.items()},
        "python": platform.python_version(),
    }


def run_study(session: StudySession, plan: StudyPlan, report_dir: Path, frontend: StudyFrontend, workers: int | None = None) -> StudyResult:
    """The whole study; returns where the report is. Raises :class:`StudyError` after reporting if runs failed."""
    from reporting import write_report

    echo = frontend.echo
    workers = workers or default_workers()
    t_all = time.perf_counter()
    seconds: dict[str, float] = {}
    session.overrides = list(session.overrides) + list(plan.project_sets)
    seconds["simulate"] = simulate(plan, frontend)
    seconds["extract"] = extract(session, frontend)
    config = session.config_path.resolve()
    artifacts = session.artifacts_root(session.load())
    args = SessionArgs(config, artifacts.resolve() if artifacts else None, tuple(session.overrides), frontend.make_session)
    jobs = plan.jobs()
    echo(f"training {len(jobs)} runs ({', '.join(plan.methods)}; seeds {', '.join(map(str, plan.seeds))}) on {workers} worker process(es)")
    t0 = time.perf_counter()
    outcomes, failed = train_all(jobs, args, min(workers, len(jobs)), echo)
    seconds["train_and_online"] = time.perf_counter() - t0
    methods = [*plan.methods, *(m for m in plan.sweep_methods if m not in plan.methods)]
    order = {j.label: i for i, j in enumerate(sorted(jobs, key=lambda j: (j.seed, methods.index(j.method), j.label)))}
    outcomes.sort(key=lambda o: order[o.job.label])
    sweep_jobs = set(plan.sweep_jobs())
    main = [o.run_dir for o in outcomes if o.job not in sweep_jobs]
    sweep = [o.run_dir for o in outcomes if o.job in sweep_jobs]
    report = None
    if main:
        t1 = time.perf_counter()
        seconds["total"] = time.perf_counter() - t_all
        report = write_report(main, report_dir, store=session.store(), provenance=provenance(plan, seconds, workers), sweep_runs=sweep)
        seconds["report"] = time.perf_counter() - t1
        echo(f"report: {report}")
    result = StudyResult(report, outcomes, failed, seconds)
    if failed:
        raise StudyError(
            f"{len(failed)} of {len(jobs)} runs failed ({'; '.join(f'{k}: {v}' for k, v in failed.items())}); "
            "the report covers the others; rerun the same command to retry (finished runs are reused)"
        )
    return result
