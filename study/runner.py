"""Run a :class:`study.plan.StudyPlan`: simulate, extract, train the jobs on worker processes, evaluate, report.

Every step is cached: recordings that are up to date are kept, extraction
reuses its store entries, a complete training run is read back (a partial
one resumes from its last checkpoint), online results are reused when their
settings match, so a second run of the same study only re-renders the
report. A job that fails (or whose process dies) does not stop the others;
the report covers the finished runs and names the failed ones, and the study
then raises an error naming each with its log (``<report>/logs/``).
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import platform
import re
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pipeline.errors import ConfigError, HyperdcmError
from study.frontend import Echo, StudyFrontend, StudySession
from study.jobs import JobOutcome, SessionArgs, die_with_parent, job_process
from study.plan import StudyPlan, TrainJob
from study.progress import StudyProgress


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


def extract(session: StudySession, frontend: StudyFrontend, scenes: tuple[str, ...]) -> float:
    """Every stage of the study's ``scenes``: not of every scene the project declares, which a project with
    scenes of its own besides A..E would extract for nothing (or fail on, its recordings being elsewhere)."""
    t0 = time.perf_counter()
    runner = session.runner()
    graph = runner.plan(runner.registry.names, scenes=list(scenes))
    with frontend.extraction_events() as events:
        summary = runner.run(graph, events)
    frontend.echo(f"extraction: {len(summary.computed)} built, {len(summary.hits)} cached")
    return time.perf_counter() - t0


@dataclass
class _Slot:
    """One worker process, reused job after job (torch's import is paid once per slot, not per job)."""

    process: Any  # multiprocessing.process.BaseProcess
    inbox: Any  # multiprocessing.Queue of (TrainJob, log path), None to stop
    #: the read end of this worker's own event pipe; None once it reached its end (the worker is gone)
    events: Any  # multiprocessing.connection.Connection | None
    job: _Running | None = None


@dataclass
class EventSender:
    """A worker's end of its event pipe, with the ``put`` of a queue (what jobs call).

    Why a pipe per worker and not one queue for all: a ``multiprocessing.Queue`` shared by the workers has one
    write lock, and a worker killed while its feeder thread held it (an out-of-memory kill during an epoch
    event) left it taken, so every other worker's events, results included, waited forever and so did the
    study. A pipe has one writer; one killed halfway through a message ends its own pipe (the parent reads
    end of file), nobody else's.
    """

    conn: Any  # multiprocessing.connection.Connection, the write end

    def put(self, event: tuple) -> None:
        self.conn.send(event)


@dataclass
class _Running:
    job: TrainJob
    slot: _Slot
    log: Path
    run_dir: str | None = None
    #: when the process was seen dead without a last event: its events may still be in its pipe
    dead_since: float | None = None


#: how long after a job's process ended its last event may still arrive through its pipe
_LAST_EVENT_GRACE_S = 2.0


def slot_loop(inbox: Any, target: Any, args: SessionArgs, events: EventSender, parent: int) -> None:
    """A worker process: run the jobs its inbox hands it, one after another, until it gets None."""
    die_with_parent()
    # a terminal's Ctrl-C reaches every process of the group; the parent stops the workers itself
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while (item := inbox.get()) is not None:
        job, log = item
        target(job, args, events, log, parent)


def job_log(log_dir: Path, label: str) -> Path:
    """Where the job ``label`` (``ewc[ewc_lambda=1e6]/seed0``) writes its output: one file name per label."""
    return log_dir / (re.sub(r"[^A-Za-z0-9_.=+-]+", "_", label.replace("/", "-")) + ".log")


def _died(process: Any) -> str:
    code = process.exitcode
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        hint = " (out of memory, or killed by hand?)" if -code == signal.SIGKILL else ""
        return f"its process was killed by {name}{hint}"
    return f"its process exited with code {code} without a result"


def train_all(
    jobs: list[TrainJob], args: SessionArgs, workers: int, echo: Echo, log_dir: Path = Path("study-logs"), target: Any = None
) -> tuple[list[JobOutcome], dict[str, str]]:
    """Run the jobs on at most ``workers`` spawned worker processes; returns outcomes and failures.

    Not a ``ProcessPoolExecutor``: a pool that loses one worker (an out-of-memory kill) fails every job it
    holds, and its shutdown waits for running jobs, so Ctrl-C would wait for them to finish. Here each worker
    (:func:`slot_loop`) takes one job at a time from its own inbox; a worker that dies fails its current job
    only, with its exit status and log (``log_dir``), and a new worker takes its place. An interrupt stops
    every worker at once (checkpoints are written atomically, so a rerun resumes). A worker runs job after
    job, so torch's import (seconds) is paid once per worker, not per job. ``target``: what a worker runs
    for one job (default :func:`study.jobs.job_process`; tests pass a stand-in).
    """
    target = target or job_process
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    progress = StudyProgress(jobs, echo, workers=workers)
    ctx = multiprocessing.get_context("spawn")
    log_dir.mkdir(parents=True, exist_ok=True)
    waiting = list(jobs)
    slots: list[_Slot] = []
    running: dict[str, _Running] = {}
    outcomes: list[JobOutcome] = []
    failed: dict[str, str] = {}

    def idle_slot() -> _Slot | None:
        for slot in slots:
            if slot.job is None and slot.process.is_alive():
                return slot
        if len(slots) < workers:
            inbox = ctx.Queue()
            reader, writer = ctx.Pipe(duplex=False)
            proc = ctx.Process(
                target=slot_loop, args=(inbox, target, args, EventSender(writer), os.getpid()), name=f"study worker {len(slots)}"
            )
            proc.start()
            writer.close()  # the worker holds the only write end, so its death is an end of file here
            slots.append(_Slot(proc, inbox, reader))
            return slots[-1]
        return None

    def events() -> list[tuple]:
        """The events that arrived within half a second, from every worker's pipe."""
        by_pipe = {slot.events: slot for slot in slots if slot.events is not None}
        if not by_pipe:
            time.sleep(0.5)
            return []
        got = []
        for conn in multiprocessing.connection.wait(list(by_pipe), timeout=0.5):
            try:
                got.append(conn.recv())
            except (EOFError, OSError):  # the worker ended, maybe halfway through a message: its pipe is done
                _close(by_pipe[conn])
        return got

    def fail(r: _Running, why: str) -> None:
        where = f"; run {r.run_dir}" if r.run_dir else ""
        failed[r.job.label] = f"{why} (log {r.log}{where})"
        progress.job_done(r.job.label, f"FAILED: {failed[r.job.label]}", trained=False, failed=True)

    def finish(label: str) -> _Running:
        r = running.pop(label)
        r.slot.job = None
        return r

    try:
        while waiting or running:
            while waiting and (slot := idle_slot()) is not None:
                job = waiting.pop(0)
                log = job_log(log_dir, job.label)
                slot.job = running[job.label] = _Running(job, slot, log)
                slot.inbox.put((job, str(log)))
            for event in events():
                kind, label = event[0], event[1]
                if kind in ("result", "error") and label not in running:
                    pass  # it came after its process had been given up as dead, and that was reported
                elif kind == "result":
                    finish(label)
                    out = event[2]
                    outcomes.append(out)
                    note = f"trained in {out.train_seconds:.0f}s" if out.trained else "already trained (cached)"
                    if out.online_reused:
                        note += ", closed-loop results reused"
                    elif out.online_seconds > 0:
                        note += f", online evaluation {out.online_seconds:.0f}s"
                    progress.job_done(label, note, trained=out.trained, online_seconds=out.online_seconds)
                elif kind == "error":
                    fail(finish(label), event[2])
                else:
                    if kind == "start" and label in running:
                        running[label].run_dir = event[2]
                    elif kind == "waiting":
                        echo(f"{label}: waiting for another process that trains {event[2]} (another study on this store?)")
                    progress.handle(event)
            now = time.monotonic()
            for slot in list(slots):
                if slot.process.is_alive():
                    continue
                r = slot.job
                if r is None:  # died between jobs: a new slot takes its place when one is needed
                    _close(slot)
                    slots.remove(slot)
                else:
                    # once its pipe's end was read, every event it sent has been handled; until then its last
                    # ones may still be on the way (a process it started may hold the pipe open a little longer)
                    r.dead_since = now if r.dead_since is None else r.dead_since
                    if slot.events is None or now - r.dead_since > _LAST_EVENT_GRACE_S:
                        fail(finish(r.job.label), _died(slot.process))
                        _close(slot)
                        slots.remove(slot)
            progress.tick()
        for slot in slots:
            slot.inbox.put(None)
        for slot in slots:
            slot.process.join(timeout=30)
            _close(slot)
    except BaseException:
        _stop(slots)
        raise
    return outcomes, failed


def _close(slot: _Slot) -> None:
    if slot.events is not None:
        slot.events.close()
        slot.events = None


def _stop(slots: list[_Slot]) -> None:
    """End the worker processes and the jobs they run (SIGTERM, then SIGKILL for one that does not stop)."""
    procs = [slot.process for slot in slots]
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + 10
    for p in procs:
        p.join(timeout=max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(timeout=5)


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
    if workers is not None and workers < 0:
        raise ConfigError(f"--workers {workers}: give a number of processes >= 1, or 0 for one per core")
    workers = workers or default_workers()
    jobs = plan.jobs()
    if not jobs:
        raise ConfigError(f"study {plan.name} has no runs to train (methods: {', '.join(plan.methods) or 'none'}); choose at least one method")
    from reporting.report import prepare_out_dir

    prepare_out_dir(report_dir)  # before simulation and training: an --out that names a file fails now, not hours later
    t_all = time.perf_counter()
    seconds: dict[str, float] = {}
    session.overrides = list(session.overrides) + list(plan.project_sets)
    seconds["simulate"] = simulate(plan, frontend)
    seconds["extract"] = extract(session, frontend, plan.scenes)
    config = session.config_path.resolve()
    artifacts = session.artifacts_root(session.load())
    args = SessionArgs(config, artifacts.resolve() if artifacts else None, tuple(session.overrides), frontend.make_session)
    echo(f"training {len(jobs)} runs ({', '.join(plan.methods)}; seeds {', '.join(map(str, plan.seeds))}) on {workers} worker process(es)")
    t0 = time.perf_counter()
    outcomes, failed = train_all(jobs, args, min(workers, len(jobs)), echo, log_dir=report_dir / "logs")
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
        about = provenance(plan, seconds, workers)
        if failed:  # the tables hold only the finished runs: say which of the plan's runs they lack
            about["failed runs (not in any table)"] = "; ".join(f"{k}: {v}" for k, v in failed.items())
        report = write_report(main, report_dir, store=session.store(), provenance=about, sweep_runs=sweep)
        seconds["report"] = time.perf_counter() - t1
        echo(f"report: {report}")
    result = StudyResult(report, outcomes, failed, seconds)
    if failed:
        covered = (
            f"the report ({report}) covers the other {len(main)} Table I run(s) and lists the failed ones under Provenance"
            if report is not None
            else "no Table I run finished, so no report was written"
        )
        lines = "".join(f"\n  {k}: {v}" for k, v in failed.items())
        raise StudyError(
            f"{len(failed)} of {len(jobs)} runs failed:{lines}\n{covered}; fix what the logs name and rerun the same "
            "command (finished runs are reused, interrupted ones resume)"
        )
    return result
