"""Table I and Table II analogs: mean ± std over seeds per method, the best per column marked.

* **Table I** (offline, from ``results.parquet``): SR(1~X) for every stage X
  and Drop = SR(1~first) - SR(1~last), computed per run by
  :func:`training.results.summarise`, then averaged over the variant's seeds.
* **Table II** (closed loop, from ``online/online_episodes.parquet``): SR %,
  SPL % and collisions per metre per run (:func:`evaluation.metrics.aggregate`
  over all the run's episodes), then averaged over seeds.

The std is the sample standard deviation (ddof = 1) over seeds, shown only
with two or more seeds. "Best" is judged on the printed (rounded) means, so
what is bold always agrees with what is read; ties are all marked. The
upper-bound row (Joint) is shown but not ranked, as in the paper, where
Joint's lower Drop is not the bold one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from reporting.collect import MethodGroup, RunRecord, Study
from reporting.paper import PAPER_TABLE_I, PAPER_TABLE_II
from training.results import summarise


@dataclass(frozen=True)
class Stat:
    """Mean and sample std of one quantity over a variant's seeds (std None below two values)."""

    mean: float | None
    std: float | None
    n: int

    @classmethod
    def of(cls, values: Sequence[float | None]) -> Stat:
        vals = [float(v) for v in values if v is not None and not math.isnan(float(v))]
        if not vals:
            return cls(None, None, 0)
        mean = sum(vals) / len(vals)
        std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) >= 2 else None
        return cls(mean, std, len(vals))

    def rounded(self, digits: int) -> float | None:
        return None if self.mean is None else round(self.mean, digits)

    def fmt(self, digits: int) -> str:
        if self.mean is None:
            return "n/a"
        if self.std is None:
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"


@dataclass(frozen=True)
class Column:
    name: str
    digits: int
    higher_is_better: bool


@dataclass
class TableRow:
    group: MethodGroup
    cells: list[Stat]
    paper: tuple[float, ...] | None  #: the paper's numbers for this method, if it has them

    @property
    def n_seeds(self) -> int:
        return len(self.group.runs)


@dataclass
class ResultTable:
    """Rows of Stats, the columns' precision and direction, and which rows are best per column."""

    columns: list[Column]
    rows: list[TableRow]
    best: dict[int, set[int]] = field(default_factory=dict)  #: column index -> row indices

    def mark_best(self) -> None:
        """Best per column among ranked (non-reference) rows, on the printed precision."""
        self.best = {}
        for j, col in enumerate(self.columns):
            vals = [(i, r.cells[j].rounded(col.digits)) for i, r in enumerate(self.rows) if not r.group.reference]
            vals = [(i, v) for i, v in vals if v is not None]
            if len(vals) < 2:  # a single ranked row is not "best" of anything
                continue
            target = max(v for _, v in vals) if col.higher_is_better else min(v for _, v in vals)
            self.best[j] = {i for i, v in vals if v == target}

    def is_best(self, row: int, col: int) -> bool:
        return row in self.best.get(col, set())

    def row_of(self, key: str) -> TableRow | None:
        for r in self.rows:
            if r.group.key == key:
                return r
        return None

    def column_index(self, name: str) -> int:
        return [c.name for c in self.columns].index(name)


def run_sr_summary(run: RunRecord) -> tuple[list[float | None], float | None]:
    """(SR(1~X) for every stage, Drop) of one complete run; None where no scene had test cases."""
    s = summarise(run.rows)
    return [None if st["sr_seen"] is None else float(st["sr_seen"]) for st in s["stages"]], (None if s["drop"] is None else float(s["drop"]))


def table_one(study: Study, digits: int = 1) -> ResultTable:
    """SR(1~X) per stage and Drop per method variant (Drop is '-' in a one-scene study)."""
    cols = [Column(label, digits, True) for label in study.stage_labels] + [Column("Drop", digits, False)]
    rows = []
    for g in study.groups:
        per_run = [run_sr_summary(r) for r in g.runs]
        cells = [Stat.of([srs[k] for srs, _ in per_run]) for k in range(len(study.scenes))]
        cells.append(Stat.of([drop for _, drop in per_run]))
        rows.append(TableRow(g, cells, PAPER_TABLE_I.get(g.method)))
    t = ResultTable(cols, rows)
    t.mark_best()
    return t


def _online_numbers(run: RunRecord) -> dict[str, Any] | None:
    if run.online is None:
        return None
    from evaluation.metrics import aggregate

    rows = [{**r, "method": "_"} for r in run.online.rows]
    return aggregate(rows, by=("method",))[0]


def table_two(study: Study) -> tuple[ResultTable | None, list[RunRecord]]:
    """Closed-loop SR, SPL, collisions/m per variant; and the complete runs that have no online results."""
    cols = [Column("SR %", 1, True), Column("SPL %", 1, True), Column("Collisions/m", 2, False)]
    rows = []
    missing: list[RunRecord] = []
    for g in study.groups:
        nums = []
        for r in g.runs:
            n = _online_numbers(r)
            if n is None:
                missing.append(r)
            else:
                nums.append(n)
        if not nums:
            continue
        pick: Callable[[str], Stat] = lambda k: Stat.of([n[k] for n in nums])  # noqa: E731
        rows.append(TableRow(g, [pick("sr"), pick("spl"), pick("collisions_per_m")], PAPER_TABLE_II.get(g.method)))
    if not rows:
        return None, missing
    t = ResultTable(cols, rows)
    t.mark_best()
    return t, missing
