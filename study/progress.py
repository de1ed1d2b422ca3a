"""Progress of a study: which job is at which stage, and ETAs from the training and closed-loop work done so far."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from study.plan import TrainJob

def _duration(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    m, s = divmod(seconds, 60)
    return f"{m}m{s:02d}s" if m else f"{s}s"


@dataclass
class StudyProgress:
    """Counts scene-epochs (the unit of :meth:`TrainJob.units`) and extrapolates the rate.

    The ETA assumes the remaining work trains at the rate measured so far;
    methods whose steps cost more (EWC, SI) make it optimistic while they run.
    Closed-loop evaluations get their own ETA once no training is left (a
    rerun over trained runs does only those): the unfinished jobs that
    evaluate online, times the mean evaluation time measured so far, over
    ``workers`` processes. It assumes none of them is cached, so it errs
    long. While runs still train, the training ETA covers both, its rate
    being measured over wall time that includes the evaluations.
    """

    jobs: list[TrainJob]
    echo: Callable[[str], None]
    every_s: float = 20.0
    workers: int = 1
    #: seconds of each closed-loop evaluation that drove episodes (results read back are no evaluation and stay out)
    online_seconds: list[float] = field(default_factory=list)
    started: float = field(default_factory=time.perf_counter)
    done_units: dict[str, float] = field(default_factory=dict)
    finished: set[str] = field(default_factory=set)
    #: jobs found complete in the store: no work, so they leave the ETA's totals
    cached: set[str] = field(default_factory=set)
    #: units a resumed job had trained before this study started: neither work left nor work measured
    resumed: dict[str, float] = field(default_factory=dict)
    #: jobs that ended without a result: finished, but not "done"
    failed: set[str] = field(default_factory=set)
    where: dict[str, str] = field(default_factory=dict)
    _last_line: float = 0.0
    _first_epoch_at: float | None = None

    @property
    def total_units(self) -> float:
        return sum(j.units() - self.resumed.get(j.label, 0.0) for j in self.jobs if j.label not in self.cached)

    def _job(self, label: str) -> TrainJob:
        return next(j for j in self.jobs if j.label == label)

    def _units_of(self, label: str) -> float:
        return self._job(label).units() - self.resumed.get(label, 0.0)

    def eta(self) -> str:
        return f"{self._training_eta()}{self._online_eta()}"

    def _training_left(self) -> bool:
        return self._first_epoch_at is not None and sum(self.done_units.values()) < self.total_units

    def _training_eta(self) -> str:
        done = sum(self.done_units.values())
        if done <= 0 or self._first_epoch_at is None:
            return "training ETA: measuring"
        rate = done / max(time.perf_counter() - self._first_epoch_at, 1e-6)
        return f"training ETA ~{_duration((self.total_units - done) / rate)}"

    def _online_eta(self) -> str:
        left = sum(1 for j in self.jobs if j.online.episodes_per_scene > 0 and j.label not in self.finished)
        if not left or not self.online_seconds or self._training_left():
            return ""  # while runs train, the training rate is measured over wall time that includes their evaluations
        mean = sum(self.online_seconds) / len(self.online_seconds)
        return f", closed loop ~{_duration(left * mean / max(self.workers, 1))} ({left} to evaluate)"

    def status_line(self) -> str:
        elapsed = _duration(time.perf_counter() - self.started)
        running = ", ".join(f"{k} {v}" for k, v in sorted(self.where.items()) if k not in self.finished)
        bad = f", {len(self.failed)} failed" if self.failed else ""
        return f"[{len(self.finished) - len(self.failed)}/{len(self.jobs)} runs done{bad}, {elapsed}, {self.eta()}] {running}"

    def handle(self, event: tuple) -> None:
        kind, label = event[0], event[1]
        if kind == "start":
            self.where[label] = "starting"
            self.echo(f"{label}: run {event[2]}")
        elif kind == "epoch":
            _, _, stage, epoch, epochs, scenes_trained = event
            if self._first_epoch_at is None:
                self._first_epoch_at = time.perf_counter()
            if label not in self.done_units:  # its first epoch here: a resumed run has the epochs before it behind it
                self.resumed[label] = self._job(label).units_before(stage, epoch - 1)
            self.done_units[label] = self.done_units.get(label, 0.0) + scenes_trained
            self.where[label] = f"stage {stage + 1} epoch {epoch}/{epochs}"
            if epoch == epochs:
                self.echo(f"{label}: stage {stage + 1} trained  {self.status_line()}")
                self._last_line = time.perf_counter()
        elif kind == "online":
            self.where[label] = "closed-loop evaluation"
        elif kind == "waiting":
            self.where[label] = "waiting for the run's lock"
        self.tick()

    def job_done(self, label: str, note: str, trained: bool = True, online_seconds: float = 0.0, failed: bool = False) -> None:
        self.finished.add(label)
        if failed:
            self.failed.add(label)
        if online_seconds > 0:  # the job's own measure: 0 for results read back (study.jobs.evaluate_online)
            self.online_seconds.append(online_seconds)
        if trained:
            self.done_units[label] = self._units_of(label)
        else:
            self.cached.add(label)
            self.done_units.pop(label, None)
            self.resumed.pop(label, None)
        self.where.pop(label, None)
        self.echo(f"{label}: {note}  {self.status_line()}")
        self._last_line = time.perf_counter()

    def tick(self) -> None:
        if time.perf_counter() - self._last_line >= self.every_s:
            self.echo(self.status_line())
            self._last_line = time.perf_counter()
