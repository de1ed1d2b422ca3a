"""The capacity sweep: forgetting against replay-memory size, per replay method, with 95 % intervals.

One point per (method, memory size): the runs of that method whose
``method.memory_size`` is that size (read from the run spec), one per seed.
Value per run: Forgetting (:mod:`reporting.metrics`: mean over the earlier
scenes of best minus final SR) and Drop beside it. The interval is the
Student t interval of the mean over the seeds, mean ± t(0.975, n - 1) *
s / sqrt(n), not a paired comparison: it says how well a point is pinned
down. Points with fewer than 2 seeds have no interval.

The sweep's runs must differ from the study's in ``memory_size`` alone (one
scene order, one set of recordings, one setting per method besides the size:
:func:`check_sweep_runs`), else the report is refused.

Whether two methods differ at a size is read from the paired difference
(:func:`sweep_differences`): seeds are paired across methods as in the
study, so the unit of evidence is d_s = Forgetting(a, s) - Forgetting(b, s)
and its 95 % paired t interval, mean(d) ± t(0.975, n - 1) * sd(d) / sqrt(n).
That removes the seed-to-seed spread both methods share, which the two
unpaired intervals count twice. The sweep has 3 seeds, where the percentile
bootstrap of :mod:`reporting.statistics` is close to the range of the three
differences; the t interval is the honest one there (wide, with t = 4.30).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from reporting.collect import RunRecord, check_one_data_set, how_runs_differ
from reporting.errors import ReportError
from reporting.metrics import SRMatrix, run_metrics
from reporting.statistics import t975
from training.results import summarise

@dataclass(frozen=True)
class Interval:
    mean: float
    low: float | None
    high: float | None
    n: int

    @classmethod
    def of(cls, values: Sequence[float]) -> Interval:
        n = len(values)
        mean = sum(values) / n
        if n < 2:
            return cls(mean, None, None, n)
        sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
        half = t975(n - 1) * sd / math.sqrt(n)
        return cls(mean, mean - half, mean + half, n)

    def text(self, digits: int = 1, signed: bool = False) -> str:
        f = f"{'+' if signed else ''}.{digits}f"
        if self.low is None or self.high is None:
            return f"{self.mean:{f}} (n = {self.n})"
        return f"{self.mean:{f}} [{self.low:{f}}, {self.high:{f}}]"


@dataclass(frozen=True)
class SweepPoint:
    method: str
    capacity: int
    seeds: tuple[int, ...]
    forgetting: Interval
    drop: Interval
    forgetting_by_seed: tuple[float, ...]  #: in ``seeds`` order, for the paired differences
    #: a run's Forgetting or Drop here was computed without an evaluation that has no SR (fewer scenes)
    partial: bool = False


@dataclass(frozen=True)
class SweepDifference:
    """``method`` minus ``other`` at one memory size, paired by seed (Forgetting: negative favours ``method``)."""

    method: str
    other: str
    capacity: int
    seeds: tuple[int, ...]
    forgetting: Interval

    @property
    def apart(self) -> bool:
        """The paired interval excludes 0."""
        lo, hi = self.forgetting.low, self.forgetting.high
        return lo is not None and hi is not None and (lo > 0 or hi < 0)


def memory_size(run: RunRecord) -> int | None:
    value = run.spec.method_config.get("memory_size")
    return int(value) if value is not None else None


def sweep_left_out(runs: Sequence[RunRecord], methods: Sequence[str]) -> list[tuple[RunRecord, str]]:
    """The sweep runs :func:`sweep_points` leaves out, each with why (the report lists them: never silently fewer seeds)."""
    out: list[tuple[RunRecord, str]] = []
    seen: set[str] = set()
    for run in runs:
        if run.method not in methods or memory_size(run) is None or run.run_id in seen:
            continue
        seen.add(run.run_id)
        if not run.complete:
            out.append((run, f"{len(run.stages_done)} of {len(run.spec.scenes)} stages done"))
            continue
        if _sweep_value(run) is None:
            out.append((run, "no Forgetting or Drop: its evaluations have no test cases where those need them"))
    return out


def _sweep_value(run: RunRecord) -> tuple[float, float, bool] | None:
    """A complete run's (Forgetting, Drop, partial), None when either is undefined: one rule for
    :func:`sweep_points` and :func:`sweep_left_out`, so a run is either a point's or listed."""
    matrix = SRMatrix.from_rows(run.rows, run.spec.scenes)
    forgetting, drop = run_metrics(matrix)["Forgetting"], summarise(run.rows)["drop"]
    if forgetting is None or drop is None:
        return None
    return float(forgetting), float(drop), matrix.partial("Forgetting") or matrix.partial("Drop")


def check_sweep_runs(runs: Sequence[RunRecord], methods: Sequence[str], scenes: Sequence[str]) -> None:
    """A :class:`ReportError` when the sweep's complete runs (``runs``: the study's first, then the sweep's) differ
    in more than ``memory_size``: another scene order, other recordings, or other settings than their method's
    first run.

    Why: the sweep reads as Forgetting against memory size alone ("every other setting is the study's") and
    pairs the methods by seed at each size; a run trained in another order, on other worlds or for other
    epochs moved its point and its paired difference for a reason the table does not name.
    """
    swept = [r for r in runs if r.method in methods and memory_size(r) is not None and r.complete]
    for r in swept:
        if tuple(r.spec.scenes) != tuple(scenes):
            raise ReportError(
                f"the capacity sweep's run {r.path} was trained in scene order {','.join(r.spec.scenes)}, the study's runs in "
                f"{','.join(scenes)}; its Forgetting is over other scenes: pass sweep runs of the study's order only"
            )
    check_one_data_set(swept)
    first: dict[str, RunRecord] = {}
    for r in swept:
        ref = first.setdefault(r.method, r)
        mine, theirs = how_runs_differ(ref.spec, r.spec, ignore_method=("memory_size",))
        if mine or theirs:
            raise ReportError(
                f"the capacity sweep's runs of {r.method} differ in more than memory_size: {ref.path} ({mine}) and {r.path} "
                f"({theirs}); a sweep varies the memory size alone: pass runs of one setting only (move the others out "
                "of the folders given), or train the missing sizes with the study's settings"
            )


def sweep_points(runs: Sequence[RunRecord], methods: Sequence[str]) -> list[SweepPoint]:
    """The sweep's points, by method (in ``methods`` order) then size; runs without a value are left out
    (:func:`sweep_left_out` says which and why)."""
    cells: dict[tuple[str, int], dict[int, tuple[float, float]]] = {}
    partial: set[tuple[str, int]] = set()
    taken: dict[tuple[str, int, int], RunRecord] = {}
    for run in runs:
        cap = memory_size(run)
        if run.method not in methods or cap is None or not run.complete:
            continue
        first = taken.setdefault((run.method, cap, run.seed), run)
        if first.run_id == run.run_id and first is not run:
            continue  # the same run given twice (a study folder and the sweep's runs overlap)
        if first is not run:
            # another run of one method, size and seed is not a replicate: keeping either would be a silent choice
            mine, theirs = how_runs_differ(first.spec, run.spec)
            raise ReportError(
                f"the capacity sweep has two runs of {run.method} with memory_size {cap} and seed {run.seed}: "
                f"{first.path} ({mine or 'same settings'}) and {run.path} ({theirs or 'same settings'}); "
                "pass the runs of one setting only (move the others out of the folders given)"
            )
        value = _sweep_value(run)
        if value is None:
            continue
        cells.setdefault((run.method, cap), {})[run.seed] = value[:2]
        if value[2]:
            partial.add((run.method, cap))
    out = []
    for (method, cap), by_seed in sorted(cells.items(), key=lambda kv: (list(methods).index(kv[0][0]), kv[0][1])):
        seeds = tuple(sorted(by_seed))
        out.append(
            SweepPoint(
                method, cap, seeds,
                Interval.of([by_seed[s][0] for s in seeds]), Interval.of([by_seed[s][1] for s in seeds]),
                tuple(by_seed[s][0] for s in seeds), (method, cap) in partial,
            )
        )  # fmt: skip
    return out


def sweep_differences(points: Sequence[SweepPoint], method: str) -> list[SweepDifference]:
    """``method`` against every other method at every size both have, over their common seeds (by other, then size)."""
    mine = {p.capacity: p for p in points if p.method == method}
    out = []
    for p in points:
        ref = mine.get(p.capacity)
        if p.method == method or ref is None:
            continue
        a, b = dict(zip(ref.seeds, ref.forgetting_by_seed)), dict(zip(p.seeds, p.forgetting_by_seed))
        seeds = tuple(sorted(set(a) & set(b)))
        if seeds:
            out.append(SweepDifference(method, p.method, p.capacity, seeds, Interval.of([a[s] - b[s] for s in seeds])))
    return out
