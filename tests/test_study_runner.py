"""The study's job scheduler: a job that fails or whose process dies fails alone, named with its log and run;
the others are reported; an interrupt stops every job at once.

The jobs are stand-ins (:func:`stub_job`, spawned like the real ones), so nothing trains: what a job does is
chosen by its method name.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from pipeline.locks import pid_alive
from study.frontend import StudyFrontend
from study.jobs import JobOutcome, SessionArgs
from study.plan import OnlineProtocol, StudyPlan, TrainJob
from study.runner import StudyError, job_log, run_study, train_all
from sim.config import SimConfig


def stub_job(job: TrainJob, args: SessionArgs, queue: Any, log: str, parent: int) -> None:
    """A job process's stand-in: ``ok`` succeeds, ``boom`` raises, ``die`` is SIGKILLed, ``slow`` sleeps."""
    Path(log).write_text(f"pid {os.getpid()}\n")
    queue.put(("start", job.label, f"/runs/{job.method}-{job.seed}"))
    if job.method == "boom":
        with open(log, "a") as f:
            f.write("Traceback (most recent call last):\nValueError: bad input\n")
        queue.put(("error", job.label, "ValueError: bad input"))
        return
    if job.method == "die":
        time.sleep(0.5)  # let the queue's feeder thread send "start", as a real job does long before it dies
        os.kill(os.getpid(), signal.SIGKILL)
    if job.method == "slow":
        time.sleep(120)
    if job.method == "jam":  # killed while it sends an event: a big one, so that it dies halfway through
        threading.Thread(target=_flood, args=(queue, job.label), daemon=True).start()
        time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGKILL)
    if job.method == "late":  # still running when the jam job dies, its events sent after that
        time.sleep(2.0)
    if job.method == "reread":  # trained and evaluated before: both read back, in a fraction of a second
        queue.put(("result", job.label, JobOutcome(job, Path(f"/runs/{job.method}-{job.seed}"), False, 0.0, 0.0, online_reused=True)))
        return
    queue.put(("result", job.label, JobOutcome(job, Path(f"/runs/{job.method}-{job.seed}"), True, 0.0, 0.0)))


def _flood(queue: Any, label: str) -> None:
    while True:
        queue.put(("noise", label, "x" * 8_000_000))


def _jobs(methods: tuple[str, ...], seeds: int = 1) -> list[TrainJob]:
    return [TrainJob(m, s, ("A", "B"), "cpu", 1, (), OnlineProtocol(episodes_per_scene=0)) for s in range(seeds) for m in methods]


def _args(tmp_path: Path) -> SessionArgs:
    return SessionArgs(tmp_path / "hyperdcm.toml", None, (), _no_session)


def _no_session(**kw: Any) -> Any:
    raise AssertionError("stand-in jobs open no session")


@dataclass
class _Session:
    config_path: Path
    overrides: list[str] = field(default_factory=list)

    def load(self) -> Any:
        return None

    def artifacts_root(self, loaded: Any) -> Path | None:
        return None

    def runner(self) -> Any:
        raise AssertionError("extraction is stubbed")

    def store(self) -> Any:
        return None


def _study(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, methods: tuple[str, ...], seeds: int) -> tuple[StudyPlan, dict[str, Any], Path]:
    """run_study's set-up with simulation, extraction, the jobs and the report stubbed; what write_report got."""
    import reporting
    import study.runner as runner

    monkeypatch.setattr(runner, "simulate", lambda plan, frontend: 0.0)
    monkeypatch.setattr(runner, "extract", lambda session, frontend, scenes: 0.0)
    monkeypatch.setattr(runner, "job_process", stub_job)
    got: dict[str, Any] = {}

    def fake_report(runs: list[Path], out_dir: Path, **kw: Any) -> Path:
        got.update(runs=list(runs), provenance=kw["provenance"])
        return out_dir / "REPORT.md"

    monkeypatch.setattr(reporting, "write_report", fake_report)
    plan = StudyPlan(name="stub", data_dir=tmp_path / "data", sim=SimConfig(), methods=methods, seeds=tuple(range(seeds)), epochs_per_scene=1)
    return plan, got, tmp_path / "report"


def _frontend(lines: list[str]) -> StudyFrontend:
    return StudyFrontend(make_session=_no_session, sim_progress=lambda out: None, extraction_events=None, echo=lines.append)  # type: ignore[arg-type]


def test_a_failing_and_a_killed_job_fail_alone_named_with_their_logs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    plan, got, report_dir = _study(tmp_path, monkeypatch, ("ok", "boom", "die"), seeds=2)
    lines: list[str] = []
    with pytest.raises(StudyError) as caught:
        run_study(_Session(tmp_path / "hyperdcm.toml"), plan, report_dir, _frontend(lines), workers=2)
    assert caught.value.exit_code != 0
    message = str(caught.value)
    bad = [j for j in plan.jobs() if j.method != "ok"]
    assert f"{len(bad)} of {len(plan.jobs())} runs failed" in message
    for job in bad:
        log = job_log(report_dir / "logs", job.label)
        assert log.exists() and f"{job.label}: " in message and str(log) in message
        assert f"run /runs/{job.method}-{job.seed}" in message
    assert "ValueError: bad input" in message and "killed by SIGKILL" in message
    assert "ValueError: bad input" in job_log(report_dir / "logs", "boom/seed0").read_text()
    # the others are reported, each once, and the report names what it lacks
    ok = [j for j in plan.jobs() if j.method == "ok"]
    assert sorted(map(str, got["runs"])) == sorted(f"/runs/ok-{j.seed}" for j in ok)
    listed = got["provenance"]["failed runs (not in any table)"]
    assert all(j.label in listed for j in bad)
    assert any(f"{len(ok)}/{len(plan.jobs())} runs done, {len(bad)} failed" in line for line in lines), lines[-3:]


def test_when_every_run_fails_no_report_is_claimed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    plan, got, report_dir = _study(tmp_path, monkeypatch, ("boom",), seeds=2)
    with pytest.raises(StudyError, match="no Table I run finished, so no report was written"):
        run_study(_Session(tmp_path / "hyperdcm.toml"), plan, report_dir, _frontend([]), workers=2)
    assert got == {}


def test_an_interrupt_stops_every_running_job_at_once(tmp_path: Path) -> None:
    jobs = _jobs(("slow",), seeds=2)

    def echo(line: str) -> None:
        # the second job has started: Ctrl-C now (the parent gets KeyboardInterrupt, as from a terminal)
        logs = [job_log(tmp_path, j.label) for j in jobs]
        if ": run " in line and all(p.exists() and p.read_text() for p in logs):
            raise KeyboardInterrupt

    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        train_all(jobs, _args(tmp_path), 2, echo, log_dir=tmp_path, target=stub_job)
    assert time.monotonic() - t0 < 60, "the interrupt waited for the jobs"
    pids = [int(job_log(tmp_path, j.label).read_text().split()[1]) for j in jobs]
    assert not any(pid_alive(p) for p in pids), "a job process outlived the interrupted study"


def test_workers_run_job_after_job_and_a_dead_one_is_replaced(tmp_path: Path) -> None:
    """torch's import is paid per worker, not per job: 2 workers run all jobs; a killed worker's place is taken."""
    jobs = _jobs(("ok",), seeds=4) + _jobs(("die",)) + _jobs(("ok",), seeds=6)[4:]
    outcomes, failed = train_all(jobs, _args(tmp_path), 2, lambda line: None, log_dir=tmp_path, target=stub_job)
    assert sorted(o.job.label for o in outcomes) == sorted(j.label for j in jobs if j.method == "ok")
    assert list(failed) == ["die/seed0"] and "killed by SIGKILL" in failed["die/seed0"]
    pids = {j.label: int(job_log(tmp_path, j.label).read_text().split()[1]) for j in jobs}
    dead = pids["die/seed0"]
    assert len(set(pids.values())) <= 3, "a process per job: each paid the imports again"
    assert not pid_alive(dead)


@pytest.mark.timeout(60)
def test_a_worker_killed_while_it_sends_an_event_fails_alone_and_the_others_report(tmp_path: Path) -> None:
    """A worker killed in the middle of sending (an out-of-memory kill during an epoch event) must not take the
    others' events with it: with one queue for all, its lock stayed taken and the study waited forever."""
    jobs = _jobs(("jam",)) + _jobs(("late",), seeds=3)
    t0 = time.monotonic()
    outcomes, failed = train_all(jobs, _args(tmp_path), 2, lambda line: None, log_dir=tmp_path, target=stub_job)
    assert list(failed) == ["jam/seed0"] and "killed by SIGKILL" in failed["jam/seed0"]
    assert sorted(o.job.label for o in outcomes) == sorted(j.label for j in jobs if j.method == "late")
    assert time.monotonic() - t0 < 60


def test_closed_loop_results_read_back_are_not_reported_as_an_evaluation_nor_timed_for_the_eta(tmp_path: Path) -> None:
    """Reading stored closed-loop results takes a tenth of a second or so: counted as an evaluation, it printed
    "online evaluation 0s" for each and an ETA of seconds for the closed loops left to drive."""
    jobs = [TrainJob("reread", s, ("A", "B"), "cpu", 1, (), OnlineProtocol(episodes_per_scene=8)) for s in range(3)]
    lines: list[str] = []
    train_all(jobs, _args(tmp_path), 1, lines.append, log_dir=tmp_path, target=stub_job)
    done = [line for line in lines if "already trained" in line]
    assert len(done) == 3 and all("closed-loop results reused" in line for line in done), done
    assert not any("online evaluation" in line or "closed loop ~" in line for line in lines), lines


def test_a_job_that_finds_its_closed_loop_results_reads_them_back_and_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import evaluation.learned_policy as learned
    from study.jobs import evaluate_online

    driven: list[str] = []

    class Plan:
        def __init__(self, stored: bool) -> None:
            self.stored = stored

        def cached(self) -> Any:
            return object() if self.stored else None

        def run_episodes(self, episode_sets: Any, progress: Any) -> Any:
            driven.append("driven")
            return object()

    job = TrainJob("hyp", 0, ("A", "B"), "cpu", 1, (), OnlineProtocol(episodes_per_scene=8))
    monkeypatch.setattr(learned, "plan_run_evaluation", lambda *a, **kw: Plan(stored=True))
    assert evaluate_online(job, tmp_path) == (0.0, True) and driven == []
    monkeypatch.setattr(learned, "plan_run_evaluation", lambda *a, **kw: Plan(stored=False))
    seconds, reused = evaluate_online(job, tmp_path)
    assert not reused and seconds >= 0.0 and driven == ["driven"]


def test_extraction_covers_the_studys_scenes_only(tmp_path: Path) -> None:
    """In a project of its own scenes besides the study's A..E, the study extracted those too: hours of
    captioning for scenes it never trains on, or an error for one whose recordings are elsewhere."""
    from contextlib import nullcontext
    from types import SimpleNamespace

    from study.runner import extract

    planned: list[Any] = []

    class Runner:
        registry = SimpleNamespace(names=["decode", "caption"])

        def plan(self, target: Any, scenes: Any = None) -> str:
            planned.append(scenes)
            return "graph"

        def run(self, graph: str, events: Any) -> Any:
            return SimpleNamespace(computed=[], hits=[])

    session = SimpleNamespace(runner=Runner)
    frontend = StudyFrontend(make_session=_no_session, sim_progress=lambda out: None, extraction_events=nullcontext, echo=[].append)  # type: ignore[arg-type]
    extract(session, frontend, ("A", "B"))  # type: ignore[arg-type]
    assert planned == [["A", "B"]]
