"""The report's tables: mean ± std over seeds per method, bold only where the best is separated.

* **Table I** (offline, from ``results.parquet``): SR(1~X) for every stage X
  and Drop = SR(1~first) - SR(1~last), computed per run by
  :func:`training.results.summarise`, then averaged over the variant's seeds.
* **Forgetting metrics** (:mod:`reporting.metrics`): Drop again, beside final
  SR, Forgetting and BWT per run; and the final SR of each scene as a
  percentage of joint's on the same scene and seed.
* **Table II** (closed loop, from ``online/online_episodes.parquet``): SR %,
  SPL % and collisions per metre per run (:func:`evaluation.metrics.aggregate`
  over all the run's episodes), then averaged over seeds.

Every cell keeps its per-seed values, so any two rows can be compared
paired by seed (:func:`reporting.statistics.compare`). The std is the sample
standard deviation (ddof = 1) over seeds, shown only with two or more seeds.
**Bold**: in each column, the continual-learning method with the best mean,
and only when its paired 95 % CI against the runner-up (the second-best
mean), and against every other ranked row, excludes 0 in its favour;
otherwise the column has no bold. The upper-bound row
(Joint) is shown but not ranked, as in the paper, where Joint's lower Drop is
not the bold one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from reporting.collect import MethodGroup, RunRecord, Study, settings_diff
from reporting.metrics import METRICS, SRMatrix, run_metrics
from reporting.paper import PAPER_TABLE_I, PAPER_TABLE_II
from reporting.statistics import EQUIVALENCE_MARGIN, Comparison, compare
from training.results import summarise

#: seed -> a run's value in one column (None: the run has no value there)
SeedValues = dict[int, float | None]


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
    #: half-width of "no difference" in the column's unit (SR points by default)
    margin: float = EQUIVALENCE_MARGIN
    #: what the margin is counted in, as the decision words name it
    unit: str = "points"


@dataclass
class TableRow:
    group: MethodGroup
    values: list[SeedValues]  #: per column: seed -> value
    paper: tuple[float, ...] | None  #: the paper's numbers for this method, if it has them
    #: per column: computed without an evaluation that had no SR (see reporting.metrics); empty: none
    partial: list[bool] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.cells = [Stat.of(list(v.values())) for v in self.values]

    @property
    def n_seeds(self) -> int:
        return len(self.group.runs)

    def is_partial(self, col: int) -> bool:
        return bool(self.partial) and self.partial[col]


@dataclass(frozen=True)
class Separation:
    """A column's best and runner-up rows, the paired comparison of the two, and the first other row
    (in rank order) the best is not separated from although it is from the runner-up, if any."""

    best: int
    runner_up: int
    comparison: Comparison
    #: (row, best against it): a lower-ranked row the best's CI does not exclude, which withholds the bold
    unseparated: tuple[int, Comparison] | None = None

    @property
    def bold(self) -> bool:
        return self.comparison.decision == "better" and self.unseparated is None


@dataclass
class ResultTable:
    """Rows of per-seed values, the columns' precision and direction, and which row is bold per column."""

    columns: list[Column]
    rows: list[TableRow]
    separation: dict[int, Separation] = field(default_factory=dict)  #: column index -> best vs runner-up

    def mark_best(self) -> None:
        """Per column: the best ranked (non-reference) row by mean against the second best, paired by seed."""
        self.separation = {}
        for j, col in enumerate(self.columns):
            ranked = [(i, r) for i, r in enumerate(self.rows) if not r.group.reference and r.cells[j].mean is not None]
            if len(ranked) < 2:  # a single ranked row is not "best" of anything
                continue
            ranked.sort(key=lambda ir: ir[1].cells[j].mean, reverse=col.higher_is_better)  # type: ignore[arg-type,return-value]
            (i, best), (k, second) = ranked[:2]
            c = compare_rows(best, second, j, col)
            unseparated = None
            if c.decision == "better":
                # Why every row and not only the runner-up: paired CIs are not transitive. A third row with a
                # slightly worse mean but noisy per-seed differences (or fewer shared seeds) can be inside the
                # best's CI, and "best" would then claim more than the data show.
                for other_i, other in ranked[2:]:
                    oc = compare_rows(best, other, j, col)
                    if oc.decision != "better":
                        unseparated = (other_i, oc)
                        break
            self.separation[j] = Separation(i, k, c, unseparated)

    def is_best(self, row: int, col: int) -> bool:
        sep = self.separation.get(col)
        return sep is not None and sep.best == row and sep.bold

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


#: after a number computed without an evaluation that has no SR (so over fewer scenes than its column names)
PARTIAL = "†"


def cell_text(table: ResultTable, row: int, col: int) -> str:
    """A cell as the report prints it everywhere: mean ± std, † when partial, (n=K) when over fewer seeds than its row."""
    r, column = table.rows[row], table.columns[col]
    cell = r.cells[col]
    text = cell.fmt(column.digits) + (f" {PARTIAL}" if r.is_partial(col) else "")
    if 0 < cell.n < r.n_seeds:  # a seed without a value here: the row's n would overstate this cell's
        text += f" (n={cell.n})"
    return text


def table_one(study: Study, digits: int = 1) -> ResultTable:
    """SR(1~X) per stage and Drop per method variant (Drop is '-' in a one-scene study)."""
    cols = [Column(label, digits, True) for label in study.stage_labels] + [Column("Drop", digits, False)]
    rows = []
    for g in study.groups:
        per_run = {r.seed: run_sr_summary(r) for r in g.runs}
        values: list[SeedValues] = [{s: srs[k] for s, (srs, _) in per_run.items()} for k in range(len(study.scenes))]
        values.append({s: drop for s, (_, drop) in per_run.items()})
        matrices = [sr_matrix(r) for r in g.runs]
        # a stage column averages the scenes seen by then; one without an SR makes the cell partial (†)
        partial = [any(m.lacks(m.seen(t)) for m in matrices) for t in range(1, len(study.scenes) + 1)]
        partial.append(any(m.partial("Drop") for m in matrices))
        rows.append(TableRow(g, values, PAPER_TABLE_I.get(g.method), partial))
    t = ResultTable(cols, rows)
    t.mark_best()
    return t


def sr_matrix(run: RunRecord) -> SRMatrix:
    return SRMatrix.from_rows(run.rows, run.spec.scenes)


def table_forgetting(study: Study, digits: int = 1) -> ResultTable:
    """Drop beside final SR, Forgetting and BWT (:mod:`reporting.metrics`) per method variant."""
    cols = [Column("Drop", digits, False)] + [Column(name, digits, up) for name, up in METRICS.items()]
    rows = []
    for g in study.groups:
        matrices = {r.seed: sr_matrix(r) for r in g.runs}
        metrics = {s: run_metrics(m) for s, m in matrices.items()}
        values: list[SeedValues] = [{r.seed: run_sr_summary(r)[1] for r in g.runs}]
        values += [{s: m[name] for s, m in metrics.items()} for name in METRICS]
        partial = [any(m.partial(name) for m in matrices.values()) for name in ("Drop", *METRICS)]
        rows.append(TableRow(g, values, None, partial))
    t = ResultTable(cols, rows)
    t.mark_best()
    return t


def table_relative(study: Study, digits: int = 1) -> ResultTable | None:
    """Final SR per scene as % of joint's on the same scene and seed, and its mean over scenes; None without joint."""
    # the unit is % of joint's SR, not SR points: the equivalence margin reads "±2 % of joint's"
    cols = [Column(s, digits, True, unit="% of joint's") for s in study.scenes] + [Column("mean", digits, True, unit="% of joint's")]
    rows = []
    for g in study.groups:
        joint = study.counterpart("joint", g)
        if g.method == "joint" or joint is None:
            continue
        joint_runs = {r.seed: sr_matrix(r) for r in joint.runs}
        mine = {r.seed: sr_matrix(r) for r in g.runs if r.seed in joint_runs}
        rel = {s: m.relative_to(joint_runs[s]) for s, m in mine.items()}
        values: list[SeedValues] = [{s: v.get(scene) for s, v in rel.items()} for scene in study.scenes]
        values.append({s: sum(v.values()) / len(v) if v else None for s, v in rel.items()})
        partial = any(m.partial("Final SR") or joint_runs[s].partial("Final SR") for s, m in mine.items())
        # a scene where joint's SR is 0 has no ratio: that seed's mean is over fewer scenes, which the cell must say
        fewer_scenes = any(len(v) < len(study.scenes) for v in rel.values())
        rows.append(TableRow(g, values, None, [partial] * len(study.scenes) + [partial or fewer_scenes]))
    if not rows:
        return None
    t = ResultTable(cols, rows)
    t.mark_best()
    return t


def joint_zero_scenes(study: Study) -> list[tuple[str, int, str]]:
    """(joint run id, seed, scene) where joint's final SR is 0: SR relative to joint's is undefined there."""
    out = []
    for g in study.groups:
        if g.method == "joint":
            for r in g.runs:
                final = sr_matrix(r).final()
                out += [(r.run_id, r.seed, s) for s in study.scenes if final.get(s) == 0.0]
    return out


def comparisons(table: ResultTable, key: str, columns: Sequence[str]) -> list[tuple[TableRow, Column, Comparison]]:
    """Row ``key`` against every other row of ``table`` on ``columns``, paired by seed (``key``'s view)."""
    mine = table.row_of(key)
    if mine is None:
        return []
    out = []
    for name in columns:
        j = table.column_index(name)
        col = table.columns[j]
        out += [(other, col, compare_rows(mine, other, j, col)) for other in table.rows if other is not mine]
    return out


def compare_rows(a: TableRow, b: TableRow, j: int, col: Column) -> Comparison:
    """Row ``a`` against row ``b`` on column ``j``, paired by seed; undecided where the two methods were trained
    with other preset, policy or train settings (a difference of 8 and 12 epochs per scene is no method's)."""
    c = compare(a.values[j], b.values[j], col.higher_is_better, col.margin, unit=col.unit)
    differ = settings_diff([a.group, b.group])
    return replace(c, decision="undecided", confound=tuple(differ)) if differ else c


def _online_numbers(run: RunRecord) -> dict[str, Any] | None:
    if run.online is None:
        return None
    from evaluation.metrics import aggregate

    rows = [{**r, "method": "_"} for r in run.online.rows]
    return aggregate(rows, by=("method",))[0]


def table_two(study: Study) -> tuple[ResultTable | None, list[RunRecord]]:
    """Closed-loop SR, SPL, collisions/m per variant; and the complete runs that have no online results."""
    # no equivalence margin for collisions per metre: "points" do not apply, only a CI that excludes 0 decides
    cols = [Column("SR %", 1, True), Column("SPL %", 1, True), Column("Collisions/m", 2, False, margin=0.0)]
    rows = []
    missing: list[RunRecord] = []
    for g in study.groups:
        nums: dict[int, dict[str, Any]] = {}
        for r in g.runs:
            n = _online_numbers(r)
            if n is None:
                missing.append(r)
            else:
                nums[r.seed] = n
        if not nums:
            continue
        values: list[SeedValues] = [{s: n[k] for s, n in nums.items()} for k in ("sr", "spl", "collisions_per_m")]
        rows.append(TableRow(g, values, PAPER_TABLE_II.get(g.method)))
    if not rows:
        return None, missing
    t = ResultTable(cols, rows)
    t.mark_best()
    return t, missing
