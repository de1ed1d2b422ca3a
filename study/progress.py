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
    """Counts scene-epochs (the unit of :meth:`TrainJob.units`) and how long finished jobs took, and extrapolates.

    Once a job has finished, the ETA is the remaining jobs' expected wall
    time over ``workers`` processes, each job expected to take as long as
    the finished jobs of its size (scene-epochs) took, start to end, or
    proportionally longer; so a run's fixed costs (start, evaluations, closed
    loop) count, which the scene-epoch rate alone left out: it assumed the
    remaining work trains at the rate of the epochs so far, and with `joint`
    (the most scene-epochs, the fewest per second of fixed cost) first, a
    quick study's ETA after its first run was 3m56s where 10m35s followed.
    Before any job has finished, that rate is all there is; methods whose
    steps cost more (EWC, SI) make either optimistic while they run.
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
    #: when each job started here (its "start" event)
    started_at: dict[str, float] = field(default_factory=dict)
    #: (units, seconds start to end) of each job that trained here and finished
    took: dict[str, tuple[float, float]] = field(default_factory=dict)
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
        # once every epoch is trained, what is left is closed loop, which _online_eta counts (jobs' times include it)
        if self.took and sum(self.done_units.values()) < self.total_units:
            return f"training ETA ~{_duration(self._seconds_left())}"
        done = sum(self.done_units.values())
        if done <= 0 or self._first_epoch_at is None:
            return "training ETA: measuring"
        rate = done / max(time.perf_counter() - self._first_epoch_at, 1e-6)
        return f"training ETA ~{_duration((self.total_units - done) / rate)}"

    def _expected_seconds(self, units: float) -> float:
        """How long a job of ``units`` takes, start to end, from the finished jobs (at least one)."""
        same = [sec for u, sec in self.took.values() if u == units]
        if same:
            return sum(same) / len(same)
        return units * sum(sec for _, sec in self.took.values()) / max(sum(u for u, _ in self.took.values()), 1e-9)

    def _seconds_left(self) -> float:
        now = time.perf_counter()
        left = [
            max(self._expected_seconds(self._units_of(j.label)) - (now - self.started_at.get(j.label, now)), 0.0)
            for j in self.jobs
            if j.label not in self.finished and j.label not in self.cached
        ]
        # more workers than jobs left do not make the longest one shorter
        return max(sum(left) / max(self.workers, 1), max(left, default=0.0))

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
            self.started_at[label] = time.perf_counter()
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
            if not failed and label in self.started_at:
                self.took[label] = (self._units_of(label), time.perf_counter() - self.started_at[label])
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
