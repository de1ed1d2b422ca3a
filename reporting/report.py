"""``write_report``: the study report (REPORT.md, a self-contained REPORT.html, figures as PNG plus SVG/PDF) from result files.

Order of work: load and validate the runs (:mod:`reporting.collect`, which
raises before anything is written) and ``--out``, compute the tables, draw
the figures into a hidden folder in ``<out>``, render both pages, then move
the figures into ``<out>/figures/`` and write REPORT.html and last REPORT.md,
both atomically: an interrupted report leaves the earlier one as it was. A
rerun overwrites all of them and removes a figure of a previous report that
this one no longer draws (say the embedding map when no store is given, or
an SVG when only PDFs are asked for now), so the folder never shows a stale
figure as current.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import socket
import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from continual.registry import replay_methods
from pipeline.errors import HyperdcmError
from pipeline.locks import pid_alive
from pipeline.store import ArtifactStore
from pipeline.temporaries import remove_dead_writers_temporaries
from reporting.capacity import SweepPoint, check_sweep_runs, sweep_differences, sweep_left_out, sweep_points
from reporting.collect import ONLINE_DIR, RunRecord, Study, check_one_trainer_version, expand_paths, fields_that_differ, flatten_settings, load_run, load_study, memory_summary, settings_diff
from reporting.errors import ReportError
from reporting.document import Bullets, Code, Details, Document, Figure, Heading, Paragraph, Table
from reporting.paper import PAPER_METHODS, PAPER_TABLE_I, PAPER_TABLE_I_COLUMNS, PAPER_TABLE_II, TABLE_I_SOURCE, TABLE_II_SOURCE
from reporting.provenance import caller_value, machine, now_utc, package_versions, run_config
from reporting.occupancy import occupancy
from reporting.offline_floor import floor_blocks, offline_references
from reporting.render import render_html, render_markdown, write_atomic
from reporting.style import DEFAULT_FIGURE_FORMATS, FIGURE_FORMATS
from reporting.statistics import BOOTSTRAP_SEED, EQUIVALENCE_MARGIN, LEVEL, MIN_PAIRS, NULL_EXCLUSION, RESAMPLES, binomial_std
from reporting.summary import summary_paragraph
from reporting.tables import PARTIAL, ResultTable, cell_text, comparisons, joint_zero_scenes, sr_matrix, table_forgetting, table_one, table_relative, table_two
from training.machine import MACHINE_FILE

REPORT_MD = "REPORT.md"
REPORT_HTML = "REPORT.html"
FIG_DIR = "figures"
#: every figure a report may draw (file stems); the files not written this time are removed from FIG_DIR
FIGURE_STEMS = ("forgetting", "sr_seen", "gc_cosine", "training_cost", "embeddings", "waypoints", "memory", "capacity")


#: marks a number computed without an evaluation that had no SR (zero test cases)


def _cells(table: ResultTable, row: int) -> list[str]:
    texts = [cell_text(table, row, j) for j in range(len(table.columns))]
    return [f"**{t}**" if table.is_best(row, j) else t for j, t in enumerate(texts)]


def _fewer_seeds_note(*tables: ResultTable | None) -> list[Any]:
    """The sentence that explains "(n=K)" after a cell, where a table has one."""
    if not any(0 < c.n < r.n_seeds for t in tables if t is not None for r in t.rows for c in r.cells):
        return []
    return [
        Paragraph(
            "(n=K) after a cell: averaged over the K seeds that have a value there, fewer than the row's n (a seed whose "
            "evaluations the cell needs all have no SR)."
        )
    ]


def _bold_note(table: ResultTable) -> Paragraph:
    """Which columns have a bold best, and for the others the comparison that withheld it."""
    withheld, undecided = [], []
    for j, sep in sorted(table.separation.items()):
        c, name = sep.comparison, table.columns[j].name
        best, second = table.rows[sep.best].group.key, table.rows[sep.runner_up].group.key
        if c.confound:
            withheld.append(f"{name} (`{best}` against `{second}`: {c.words()})")
        elif c.decision == "undecided":
            undecided.append(name)
        elif c.decision != "better":
            withheld.append(f"{name} (`{best}` against `{second}`: {c.interval(table.columns[j].digits)}, {c.words()})")
        elif sep.unseparated is not None:
            k, oc = sep.unseparated
            withheld.append(
                f"{name} (`{best}` is separated from the runner-up `{second}` but not from "
                f"`{table.rows[k].group.key}`: {oc.interval(table.columns[j].digits)}, {oc.words()})"
            )
    if undecided:
        withheld.append(f"{', '.join(undecided)} (fewer than {MIN_PAIRS} paired seeds: cannot be decided)")
    rule = (
        "**Bold** marks the best continual-learning mean of a column only where its paired "
        f"{100 * LEVEL:g} % bootstrap CI against the runner-up (the second-best mean), and against every other "
        "ranked method, excludes 0."
    )
    if not table.separation:
        return Paragraph(f"{rule} Fewer than two continual-learning methods have values here, so no column has a best.")
    if not withheld:
        return Paragraph(f"{rule} Every ranked column's best is separated from its runner-up.")
    return Paragraph(f"{rule} Not separated, so no bold: " + "; ".join(withheld) + ".")


def _paper(v: float | None, digits: int = 1) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _distinct(values: Sequence[Any]) -> str:
    seen = list(dict.fromkeys(str(v) for v in values))
    return " / ".join(seen) if seen else "?"


def _table_one_blocks(study: Study, t1: ResultTable) -> list[Any]:
    runs = study.runs
    deltas = _distinct([r.spec.train.get("success_delta", "?") for r in runs])
    fractions = _distinct([f"{100 * float(r.spec.train.get('success_fraction', 0.9)):g}" for r in runs])
    n_cases = sorted({int(row["n_cases"]) for r in runs for row in r.rows if row.get("n_cases")})
    cases = _distinct(n_cases)
    first, last = study.stage_labels[0], study.stage_labels[-1]
    explain = Paragraph(
        f"SR(1~X) is the success rate averaged over scenes 1..X, evaluated with the checkpoint after stage X "
        f"(scene order {' → '.join(study.scenes)}). A test case succeeds when more than {fractions} % of the 8 sampled "
        f"waypoints lie within {deltas} waypoint-spacing units of the true ones; {cases} fixed test cases per scene. "
        f"Drop = SR({first}) − SR({last}). Cells: mean ± sample std over the n seeds (std only for n ≥ 2). "
        "Joint, the upper bound, is not ranked, as in the paper. The last column is the paper's Drop on its "
        "real data (SACSoN + RECON), for orientation only."
    )
    header = ["Method", "id", "n", *[c.name for c in t1.columns[:-1]], "Drop ↓", "Paper Drop ↓ (real data)"]
    rows = []
    for i, r in enumerate(t1.rows):
        paper = _paper(r.paper[5]) if r.paper else "–"
        rows.append([r.group.label, f"`{r.group.key}`", str(r.n_seeds), *_cells(t1, i), paper])
    ours = Table(header, rows, caption=f"Table I analog: offline SR % per stage and Drop, {len(runs)} runs.", align=["l", "l", *["r"] * (len(header) - 2)])
    paper_rows = [[m.label, *[_paper(v) for v in PAPER_TABLE_I[m.method]]] for m in PAPER_METHODS]
    paper = Table(["Method (paper)", *PAPER_TABLE_I_COLUMNS[:-1], "Drop ↓"], paper_rows, caption=f"The paper's numbers, for orientation: {TABLE_I_SOURCE}. Not comparable with ours: other data, robots and scale.")
    blocks: list[Any] = [Heading("Table I analog: offline success rate and forgetting"), explain, ours, _bold_note(t1)]
    if gaps := study.missing_seeds_text():
        blocks.append(Paragraph(gaps))
    without = sorted({str(row["eval_scene"]) for r in runs for row in r.rows if row.get("sr") is None})
    if without:
        blocks.append(
            Paragraph(
                f"n/a (0 test cases): scene{'s' if len(without) > 1 else ''} {', '.join(without)} had no test case, so "
                "its SR is undefined (stored as null) and is left out of SR(1~X) and Drop; a cell is n/a where no "
                "scene it averages has test cases."
            )
        )
    blocks += _fewer_seeds_note(t1)
    if any(r.is_partial(j) for r in t1.rows for j in range(len(t1.columns))):
        blocks.append(
            Paragraph(
                f"{PARTIAL}: averaged without an evaluation that has no SR, so over fewer scenes than the column names "
                "(the evaluations are listed under Forgetting metrics)."
            )
        )
    diff = settings_diff(study.groups)
    if diff:
        blocks.append(Paragraph(f"Caution: the rows were not all trained with the same settings; they differ in {', '.join(f'`{d}`' for d in diff)}. Compare rows with equal settings only (see Provenance); no difference between rows trained with other settings is decided or bold."))
    return [*blocks, paper]


def _missing_note(study: Study) -> list[Any]:
    """The (run, stage, scene) evaluations without an SR that the † numbers were computed without."""
    items = [f"`{r.run_id}`: " + ", ".join(f"stage {t} on {s}" for t, s in m.missing) for r in study.runs if (m := sr_matrix(r)).missing]
    if not items:
        return []
    return [
        Paragraph(f"{PARTIAL}: computed without these evaluations, which have no SR (no test cases); they are skipped, never counted as 0:"),
        Bullets(items),
    ]


def _joint_zero_note(study: Study) -> list[Any]:
    """Which scenes the † means of SR relative to joint's leave out, because joint's final SR is 0 there."""
    zeros = joint_zero_scenes(study)
    if not zeros:
        return []
    items = [f"`{run_id}` (seed {seed}): scene {scene}" for run_id, seed, scene in zeros]
    return [
        Paragraph(
            f"{PARTIAL} in the mean column: joint's final SR is 0 on these scenes, so no ratio exists there; that seed's mean "
            "is over the other scenes, for every method alike:"
        ),
        Bullets(items),
    ]


def _metric_table(table: ResultTable, caption: str, arrows: dict[str, str]) -> Table:
    header = ["Method", "id", "n", *[f"{c.name} {arrows.get(c.name, '')}".strip() for c in table.columns]]
    rows = [[r.group.label, f"`{r.group.key}`", str(r.n_seeds), *_cells(table, i)] for i, r in enumerate(table.rows)]
    return Table(header, rows, caption=caption, align=["l", "l", *["r"] * (len(header) - 2)])


def _forgetting_blocks(study: Study, tf: ResultTable, rel: ResultTable | None) -> list[Any]:
    last = study.stage_labels[-1]
    blocks: list[Any] = [
        Heading("Forgetting metrics"),
        Paragraph(
            f"Per run, from its SR matrix R[t, j] (SR on scene j after stage t), then mean ± sample std over seeds. "
            f"Drop as in Table I, kept for parity with the paper; it also moves with how hard the later scenes are. "
            f"**Final SR** = mean over all scenes of R[T, j] (= SR({last})). **Forgetting** = mean over the earlier scenes "
            "of the best SR the scene had before the last stage minus its final SR (Chaudhry et al., \"Riemannian Walk "
            "for Incremental Learning\"); lower is better, negative when scenes improved. **BWT** = mean over the earlier "
            "scenes of R[T, j] − R[j, j] (Lopez-Paz & Ranzato, \"Gradient Episodic Memory for Continual Learning\"); "
            "negative means forgetting."
        ),
        _metric_table(tf, "Forgetting metrics per method (SR points).", {"Drop": "↓", "Final SR": "↑", "Forgetting": "↓", "BWT": "↑"}),
        _bold_note(tf),
    ]
    if rel is None:
        blocks.append(Paragraph("No `joint` run was given, so there is no SR relative to joint's."))
    else:
        blocks += [
            Paragraph(
                "Final SR on each scene as a percentage of the joint run's final SR on the same scene with the same seed "
                "(100 = as good as retraining on everything seen), and its mean over the scenes; seeds without a joint "
                "run, and scenes where joint's SR is 0, are left out."
            ),
            _metric_table(rel, "Final SR relative to joint's (%).", {}),
            _bold_note(rel),
            *_joint_zero_note(study),
        ]
    return [*blocks, *_fewer_seeds_note(tf, rel), *_missing_note(study)]


def _paired_blocks(wanted: Sequence[tuple[ResultTable | None, list[str]]], key: str) -> list[Any]:
    """``key`` against every other method on the ``wanted`` columns of the tables (None: a table not drawn), paired by seed."""
    names = {"mean": "SR / joint's (%)", "SR %": "closed-loop SR %"}
    # the fewest pairs any decided row has, and the fewest non-zero differences (the sign test drops ties): a
    # row of 5 pairs beside rows of 6 still cannot reach p < 5 %
    rows, fewest_decided, fewest_signs = [], 0, 0
    for table, cols in wanted:
        for other, col, c in comparisons(table, key, cols) if table is not None else []:
            if c.n >= MIN_PAIRS:
                fewest_decided = min(fewest_decided, c.n) if fewest_decided else c.n
                fewest_signs = min(fewest_signs, c.nonzero) if fewest_signs else c.nonzero
            ci = f"[{c.ci[0]:+.1f}, {c.ci[1]:+.1f}]" if c.ci else "–"
            p = f"{c.p:.3g}" if c.p is not None else "–"  # .2g printed the floor 0.0625 as 0.062
            diff = f"{c.diff:+.1f}" if c.diff is not None else "–"
            better = "higher" if col.higher_is_better else "lower"
            rows.append([other.group.label, f"`{other.group.key}`", f"{names.get(col.name, col.name)} ({better} is better)", str(c.n), diff, ci, p, c.words()])
    if not rows:
        return []
    explain = Paragraph(
        f"`{key}` against every other method, paired by seed (seed s fixes initialisation, sample order and evaluation "
        f"noise for every method): the mean over the paired seeds of `{key}`'s value minus the other's, its "
        f"{100 * LEVEL:g} % expanded percentile bootstrap CI ({RESAMPLES:,} resamples, seed {BOOTSTRAP_SEED}; Hesterberg 2015: "
        "the percentile interval widened by sqrt(n / (n − 1)) and t's quantile, without which it is far too narrow for a "
        "few seeds), and the exact two-sided sign test. Decision, from the CI alone: **better** / **worse** when it excludes 0 (in the metric's better "
        f"direction or against it), **no difference within ±{EQUIVALENCE_MARGIN:g} points** when it lies inside that "
        f"equivalence margin (±{EQUIVALENCE_MARGIN:g} % of joint's for SR relative to joint's), otherwise **inconclusive**; with fewer than {MIN_PAIRS} paired seeds the comparison "
        "cannot be decided (a bootstrap of so few values is about their range)."
        + _few_pairs_caution(fewest_decided, fewest_signs)
    )
    header = ["Other method", "id", "Metric", "n", f"{key} − other", "95% CI", "sign test p", "Decision"]
    table = Table(header, rows, caption=f"Paired comparisons of `{key}` with every other method.", align=["l", "l", "l", "r", "r", "r", "r", "l"])
    return [Heading(f"Paired comparisons: `{key}` against every other method"), explain, table]


def _few_pairs_caution(pairs: int, signs: int | None = None) -> str:
    """With few pairs the sign test cannot reach 5 % and the interval errs more often: say so where it applies.

    ``signs``: the fewest non-zero differences of a decided row (default ``pairs``); the sign test's floor is 2 / 2^signs.
    """
    signs = pairs if signs is None else signs
    if pairs < MIN_PAIRS:
        return ""
    floor = 2.0 / 2**signs if signs else 1.0
    error = NULL_EXCLUSION.get(pairs)
    parts = []
    if floor > 1.0 - LEVEL:
        ties = f" ({pairs - signs} of them tied, which it drops)" if signs < pairs else ""
        parts.append(f"with {pairs} pairs{ties} the exact sign test cannot go below p = {floor:.4g}")
    if error is not None:
        parts.append(
            f"for two equal methods the {100 * LEVEL:g} % interval of {pairs} pairs still excludes 0 in about {error:g} % of "
            "draws (normal per-seed differences; more when they are skewed), not 5 %"
        )
    if not parts:
        return ""
    return " Caution: " + "; ".join(parts) + ", so a CI that only just excludes 0 is weaker evidence than its 95 % suggests."


def _occupancy_blocks(study: Study) -> list[Any]:
    groups = occupancy(study)
    if not groups:
        return []
    header = ["Method", "id", "n", *study.stage_labels, "Items per cluster after the last stage (lowest seed)"]
    rows = []
    for o in groups:
        cells = [s.text() if s is not None else "not recorded" for s in o.stages]
        clusters = ", ".join(map(str, o.clusters)) if o.clusters else "–"
        rows.append([o.group.label, f"`{o.group.key}`", str(len(o.group.runs)), *cells, clusters])
    short = [f"`{o.group.key}`" for o in groups if not o.full_budget]
    verdict = (
        "Every replay method held exactly min(samples offered, capacity) items after every stage, on every seed: "
        "the budgets are equal in effect, not only on paper."
        if not short
        else f"Not at the full budget on every stage and seed (or not recorded): {', '.join(short)}; their comparison "
        "with the other replay methods mixes sample selection with memory size."
    )
    return [
        Heading("Replay memory occupancy"),
        Paragraph(
            "Items each replay memory held after each stage, out of its capacity (a range where seeds differ), from "
            "the results' `memory_size`, `memory_capacity` and `memory_offered` columns. " + verdict
        ),
        Table(header, rows, caption="Replay memory occupancy per stage (items held / capacity).", align=["l", "l", "r", *["r"] * len(study.stage_labels), "l"]),
    ]


def _capacity_blocks(points: list[SweepPoint], study: Study, left_out: Sequence[tuple[RunRecord, str]] = ()) -> list[Any]:
    from reporting.paper import paper_method

    caps = sorted({p.capacity for p in points})
    methods = [m for m in replay_methods() if any(p.method == m for p in points)]
    cell = {(p.method, p.capacity): p for p in points}
    most = max((len(p.seeds) for p in points), default=0)

    def text(p: SweepPoint, what: str) -> str:
        out = getattr(p, what).text() + (f" {PARTIAL}" if p.partial else "")
        return out + (f" (n={len(p.seeds)})" if len(p.seeds) < most else "")

    def row(m: str, what: str) -> list[str]:
        return [paper_method(m).label, f"`{m}`", *[text(cell[m, c], what) if (m, c) in cell else "–" for c in caps]]

    header = ["Method", "id", *[str(c) for c in caps]]
    seeds = sorted({len(p.seeds) for p in points})
    explain = (
        "Forgetting (mean over the earlier scenes of best minus final SR; lower is better) and Drop of the replay "
        "methods at each replay memory size (items), from the runs whose `method.memory_size` is that size: mean "
        f"over {'/'.join(map(str, seeds))} seeds and, in brackets, the 95 % Student t interval of the mean "
        "(`reporting.capacity`). Whether two methods differ is read from their paired differences below, not "
        "from these intervals. Every other setting is the study's."
    )
    single = [m for m in methods if len({p.capacity for p in points if p.method == m}) == 1]
    if single and len(caps) > 1:
        explain += (
            f" {_listing(single)} {'has' if len(single) == 1 else 'have'} a point at one size only: not swept in "
            "this study (`study --sweep-methods`), so the row shows the runs at that size and dashes elsewhere."
        )
    blocks: list[Any] = [
        Heading("Capacity sweep: forgetting against memory size"),
        Paragraph(explain),
        Table(header, [row(m, "forgetting") for m in methods], caption="Forgetting (SR points) by memory size.", align=["l", "l", *["r"] * len(caps)]),
        Table(header, [row(m, "drop") for m in methods], caption="Drop (SR points) by memory size.", align=["l", "l", *["r"] * len(caps)]),
    ]
    if any(p.partial for p in points) or any(len(p.seeds) < most for p in points):
        blocks.append(Paragraph(f"{PARTIAL}: a run's value there was computed without an evaluation that has no SR; (n=K): over K seeds, fewer than the sweep's {most}."))
    if left_out:
        blocks += [
            Paragraph(f"Left out of the sweep ({len(left_out)} run{'s' if len(left_out) != 1 else ''}), so their points have fewer seeds:"),
            Bullets([f"`{r.run_id}` ({r.method}, memory_size {r.spec.method_config.get('memory_size')}, seed {r.seed}): {why}" for r, why in left_out]),
        ]
    return blocks + _capacity_difference_blocks(points, caps, "hyp")


def _capacity_difference_blocks(points: list[SweepPoint], caps: list[int], method: str) -> list[Any]:
    from reporting.paper import paper_method

    diffs = sweep_differences(points, method)
    if not diffs:
        return []
    cell = {(d.other, d.capacity): d for d in diffs}
    others = list(dict.fromkeys(d.other for d in diffs))

    def text(d: Any) -> str:
        return f"**{d.forgetting.text(signed=True)}**" if d.apart else d.forgetting.text(signed=True)

    rows = [[paper_method(o).label, f"`{o}`", *[text(cell[o, c]) if (o, c) in cell else "–" for c in caps]] for o in others]
    apart = [d for d in diffs if d.apart]
    pairs = sorted({len(d.seeds) for d in diffs})
    if apart:
        verdict = "The paired t interval excludes 0 at: " + "; ".join(
            f"`{d.other}` at {d.capacity} ({'less' if d.forgetting.mean < 0 else 'more'} forgetting for `{method}`)" for d in apart
        ) + f". Everywhere else the paired seeds cannot tell `{method}` from the other method."
    else:
        verdict = f"No paired t interval excludes 0: at no memory size can it tell `{method}` from another replay method."
    return [
        Paragraph(
            f"`{method}` minus each other replay method, paired by seed: the mean of the per-seed differences in "
            f"Forgetting (negative: `{method}` forgets less) and, in brackets, its 95 % paired Student t interval over "
            f"the {'/'.join(map(str, pairs))} seeds both have (`reporting.capacity.sweep_differences`; the bootstrap of "
            "the paired tables above is close to the range of 3 values, so the sweep uses t). Bold: the interval "
            "excludes 0. " + verdict + " Where a size has 5 or more paired seeds (the Table I runs), the paired "
            "comparisons above use the expanded percentile bootstrap, about 0.9 of t's width at 5 pairs, and may decide where "
            "this interval does not; read them with the caution stated there."
        ),
        Table(
            ["Other method", "id", *[str(c) for c in caps]], rows,
            caption=f"Forgetting, `{method}` − other (SR points), paired by seed, by memory size.", align=["l", "l", *["r"] * len(caps)],
        ),  # fmt: skip
    ]


def _listing(methods: Sequence[str]) -> str:
    ids = [f"`{m}`" for m in methods]
    return ids[0] if len(ids) == 1 else ", ".join(ids[:-1]) + " and " + ids[-1]


#: what a run's closed-loop protocol reads as when its online_summary.json (the settings) is missing
UNRECORDED_PROTOCOL = f"not recorded (no engine settings in {ONLINE_DIR}/online_summary.json)"


def _online_protocols(study: Study) -> list[tuple[dict[str, Any] | None, list[RunRecord]]]:
    """The distinct closed-loop protocols of the runs with online results, each with its runs (an unrecorded one
    counts as one). Told apart by every recorded setting (:meth:`reporting.collect.OnlineRecord.protocol_settings`),
    not by the sentence that describes them, which names a few."""
    found: dict[str, tuple[dict[str, Any] | None, list[RunRecord]]] = {}
    for run in study.runs:
        if run.online is not None:
            settings = run.online.protocol_settings()
            found.setdefault(json.dumps(settings, sort_keys=True, default=str), (settings, []))[1].append(run)
    return [found[k] for k in sorted(found)]


def machine_kinds(runs: Sequence[RunRecord]) -> list[str]:
    """The kinds of machine ``runs`` were trained on, in order of first appearance."""
    kinds: list[str] = []
    for r in runs:
        kinds += [k for k in r.machine_kinds if k not in kinds]
    return kinds


def _machine_blocks(study: Study) -> list[Any]:
    """A caution when the compared runs come from more than one kind of machine (or only some say theirs)."""
    runs = study.runs
    kinds = machine_kinds(runs)
    unrecorded = [r for r in runs if not r.machine_kinds]
    if len(kinds) + (1 if kinds and unrecorded else 0) <= 1:
        return []
    def n_runs(n: int) -> str:
        return f"{n} run{'' if n == 1 else 's'}"

    counts = [f"{k} ({n_runs(sum(1 for r in runs if k in r.machine_kinds))})" for k in kinds]
    if unrecorded:
        counts.append(f"not recorded ({n_runs(len(unrecorded))}, trained before runs kept `{MACHINE_FILE}`)")
    return [
        Paragraph(
            f"Caution: the runs in these tables were trained on more than one kind of machine: {'; '.join(counts)}. "
            "One seed gives the same bits only on one kind (torch picks its float kernels by the CPU's instruction "
            "set): on another the weights differ in their last digits, a test case near the success radius can flip, "
            "and a cluster memory's decisions follow the embeddings' last digits. So the pairing by seed holds only "
            "in part, and differences between runs of different kinds are partly the machines'. Train every run on "
            "one kind (rerun `study` there) before reading small differences."
        )
    ]


def _protocols_mixed(study: Study) -> bool:
    return len(_online_protocols(study)) > 1


def _unpaired_closed_loop(study: Study) -> list[str]:
    """Per seed whose runs drove other episode sets (or noise seeds) than each other: "seed 3: `hyp-..` episode set 0, ...".

    Why: Table II pairs runs by seed, as the study drives them (a seed's episode set and noise seed are the seed).
    A run evaluated by hand (``eval online RUN``, episode set 0 for every seed) met other start-goal pairs than
    the other methods' runs of its seed, so a per-seed difference is no paired difference, and every seed of it
    drove the same episodes, so its spread over seeds understates the episodes' noise: a CI from them is too narrow.
    What a summary does not record is taken to agree.
    """
    by_seed: dict[int, list[tuple[str, dict[str, int]]]] = {}
    for run in study.runs:
        if run.online is not None:
            by_seed.setdefault(run.seed, []).append((run.run_id, run.online.pairing()))
    out = []
    for seed, drives in sorted(by_seed.items()):
        recorded = sorted({k for _, p in drives for k in p})
        differ = [k for k in recorded if len({p[k] for _, p in drives if k in p}) > 1]
        if differ:
            listed = ", ".join(f"`{run_id}` " + " and ".join(f"{k} {p[k]}" for k in differ if k in p) for run_id, p in drives)
            out.append(f"seed {seed}: {listed}")
    return out


def _protocol_sentence(study: Study) -> str:
    protocols = _online_protocols(study)
    if not protocols or (len(protocols) == 1 and protocols[0][0] is None):
        return ""
    if len(protocols) == 1:
        return f" Protocol: {protocols[0][1][0].online.protocol_text()}."  # type: ignore[union-attr]
    # two protocols may read as one sentence (it names a few settings): the settings that differ tell them apart
    differ = fields_that_differ([settings or {} for settings, _ in protocols])
    texts = []
    for settings, runs in protocols:
        text = runs[0].online.protocol_text() if runs[0].online is not None else None
        flat = flatten_settings(settings) if settings is not None else {}
        values = ", ".join(f"`{k}` = {json.dumps(flat.get(k), default=str)}" for k in differ[:4]) if settings is not None else ""
        runs_text = f"{len(runs)} run{'' if len(runs) == 1 else 's'}, e.g. `{runs[0].run_id}`"
        texts.append(f"{text or UNRECORDED_PROTOCOL}{f' with {values}' if values else ''} ({runs_text})")
    return (
        " Caution: the runs were evaluated under different protocols (" + " | ".join(texts) + "); their rows are not "
        "comparable, so no column is bold and no closed-loop comparison is decided. Evaluate every run with one "
        "protocol (`hyperdcm-pipe eval online RUN --force`) and report again."
    )


def _table_two_blocks(study: Study, t2: ResultTable | None, missing: list[RunRecord]) -> list[Any]:
    blocks: list[Any] = [Heading("Table II analog: closed-loop navigation in the simulator")]
    where = f"`<run>/{ONLINE_DIR}/online_episodes.parquet`"
    if t2 is None:
        blocks.append(Paragraph(f"No run has closed-loop results ({where}, as `evaluation.online.OnlineResults.write` writes them), so there is no Table II analog yet."))
    else:
        blocks.append(
            Paragraph(
                "Per run, over all its episodes: SR % (reached the goal), SPL % (success weighted by shortest path / "
                "driven path) and collisions per metre driven (`evaluation.metrics`); then mean ± sample std over the "
                "runs (seeds) that have online results (n). The paper's columns are its Habitat numbers, for orientation only."
                + _protocol_sentence(study)
            )
        )
        header = ["Method", "id", "n", "SR % ↑", "SPL % ↑", "Collisions/m ↓", "Episodes", "Paper SR", "Paper SPL", "Paper coll./m"]
        rows = []
        for i, r in enumerate(t2.rows):
            p = r.paper
            episodes = sum(len(run.online.rows) for run in r.group.runs if run.online is not None)
            rows.append(
                [r.group.label, f"`{r.group.key}`", str(r.cells[0].n), *_cells(t2, i), str(episodes),
                 _paper(p[0] if p else None), _paper(p[1] if p else None), _paper(p[2] if p else None, 2)]
            )  # fmt: skip
        blocks.append(Table(header, rows, caption="Table II analog: closed-loop SR, SPL and collisions per metre (Episodes: all runs together).", align=["l", "l", *["r"] * 8]))
        if unpaired := _unpaired_closed_loop(study):
            blocks.append(
                Paragraph(
                    "Caution: the closed-loop runs of one seed drove other episodes (or noise seeds), so they are not paired "
                    f"by seed and no column is bold and no closed-loop comparison is decided: {'; '.join(unpaired)}. A seed's "
                    "runs must drive that seed's episode set and noise seed, as `study` does: rerun `hyperdcm-pipe eval online "
                    "RUN --force --episode-seed S --policy-seed S` with the run's seed S, and report again."
                )
            )
        elif not _protocols_mixed(study):  # else the caution above says why nothing is bold
            blocks.append(_bold_note(t2))
    if missing:
        items = [f"`{r.run_id}` ({r.method}, seed {r.seed}): {r.online_note or 'no online results'}" for r in missing]
        blocks += [Paragraph(f"Runs without online results ({len(missing)}), left out of this table:"), Bullets(items)]
    paper_rows = [[m.label, *[_paper(v, 2 if k == 2 else 1) for k, v in enumerate(PAPER_TABLE_II[m.method])]] for m in PAPER_METHODS if m.method in PAPER_TABLE_II]
    blocks.append(Table(["Method (paper)", "SR ↑", "SPL ↑", "Collision ↓"], paper_rows, caption=f"The paper's numbers, for orientation: {TABLE_II_SOURCE}."))
    return blocks


def _figure_blocks(
    study: Study, out_dir: Path, store: ArtifactStore | None, formats: Sequence[str], sweep: list[SweepPoint] | None = None
) -> tuple[list[Any], set[str]]:
    """Draw every figure that the inputs allow; a note for each that cannot be drawn. Returns the file names written."""
    blocks: list[Any] = [Heading("Figures")]
    written: set[str] = set()
    if importlib.util.find_spec("matplotlib") is None:
        blocks.append(Paragraph("matplotlib is not installed, so there are no figures; install it with `pip install -e \".[ml]\"` and rerun."))
        return blocks, written
    from reporting import figures as F
    from reporting.embeddings import load_embeddings

    fig_dir = out_dir / FIG_DIR

    def add(title: str, stem: str, drawn: F.Drawn | None, note: str, extra: str = "") -> None:
        blocks.append(Heading(title, 3))
        if drawn is None:
            blocks.append(Paragraph(f"Not drawn: {note}"))
            return
        paths = [p.relative_to(out_dir).as_posix() for p in F.save(drawn, fig_dir / stem, formats)]
        written.update(Path(p).name for p in paths)
        png = f"{FIG_DIR}/{stem}.png"
        blocks.append(Figure(png, drawn.caption + extra, alt=title, alternates=[p for p in paths if p != png]))

    add("Forgetting curves", "forgetting", F.forgetting_curves(study), "")
    add("SR(1~X) per stage", "sr_seen", F.sr_seen_curves(study), "")
    add("Goal-conditioned cosine similarity (Fig. 5 analog)", "gc_cosine", F.gc_cosine(study), "")
    add(
        "Training cost per stage (Fig. 6 analog)", "training_cost",
        F.training_cost(study), "neither a `joint` nor a `hyp` run is among the complete runs.",
    )  # fmt: skip
    if store is None:
        add("Scene embeddings (Fig. 2 analog)", "embeddings", None, "no artifact store was given (pass `--artifacts DIR` or run inside the project), so the embeddings cannot be read.")
    else:
        try:
            emb = load_embeddings(store, study)
        except HyperdcmError as exc:
            add("Scene embeddings (Fig. 2 analog)", "embeddings", None, str(exc))
        else:
            keys = "; ".join(f"{s}: {', '.join(k[:12] for k in p.keys)}" for s, p in emb.scenes.items())
            add("Scene embeddings (Fig. 2 analog)", "embeddings", F.embedding_map(emb), "", f" project entries: {keys}." + (" " + " ".join(n + "." for n in emb.notes) if emb.notes else ""))
    add(
        "Predicted vs true waypoints (Fig. 4 analog)", "waypoints", F.waypoints(study),
        "no complete `none` or `hyp` run has predictions.parquet rows for the final stage.",
    )  # fmt: skip
    items, notes = [], []
    for g in study.groups:
        if g.method in replay_methods():  # their checkpoints hold a memory worth drawing
            summary, note = memory_summary(g.runs[0])
            if summary is not None:
                items.append((g, g.runs[0], summary))
            elif note:
                notes.append(note)
    memory = F.memory_composition(items, study.scenes) if items else None
    extra = " Drawn for the lowest seed of each method: " + ", ".join(f"`{r.run_id}`" for _, r, _ in items) + "."
    if notes:
        extra += " Not shown: " + "; ".join(notes) + "."
    # the paper's own method first in the list of what would be drawn
    add("Replay memory composition", "memory", memory, "; ".join(notes) if notes else f"no complete run of a replay method ({', '.join(reversed(replay_methods()))}).", extra)
    if sweep is not None:
        add("Capacity sweep", "capacity", F.capacity_sweep(sweep, replay_methods()), "no replay method has complete runs at two or more memory sizes.")
    return blocks, written


def _incomplete_blocks(study: Study) -> list[Any]:
    if not study.incomplete:
        return []
    rows = [[f"`{r.run_id}`", r.method, str(r.seed), f"{len(r.stages_done)}/{len(r.spec.scenes)}", str(r.path)] for r in study.incomplete]
    return [
        Heading("Incomplete runs"),
        Paragraph("These runs have not finished every stage and are left out of every table and figure; rerun their `hyperdcm-pipe train` command to resume them."),
        Table(["Run", "Method", "Seed", "Stages done", "Path"], rows, align=["l", "l", "r", "r", "l"]),
    ]


def _provenance_blocks(study: Study, out_dir: Path, provenance: Mapping[str, Any] | None, started: str, seconds: float, store: ArtifactStore | None) -> list[Any]:
    blocks: list[Any] = [Heading("Provenance")]
    if provenance:
        blocks += [Heading("Caller", 3), Table(["Key", "Value"], [[str(k), caller_value(v)] for k, v in provenance.items()], align=["l", "l"])]
    info = [
        ["generated", started],
        ["report generation", f"{seconds:.1f} s"],
        ["output", str(out_dir)],
        ["artifact store", store.location if store is not None else "none given"],
    ]
    blocks += [Heading("Report", 3), Table(["Key", "Value"], info, align=["l", "l"])]
    blocks += [Heading("Machine", 3), Table(["Key", "Value"], [[k, str(v)] for k, v in machine().items()], align=["l", "l"])]
    blocks += [Heading("Packages", 3), Table(["Package", "Version"], [[k, v] for k, v in package_versions().items()], align=["l", "l"])]
    runs = study.all_runs
    total = sum(r.wall_seconds for r in runs)
    variant = {id(r): g.variant for g in study.groups for r in g.runs}
    kinds = machine_kinds(runs)
    label = {k: f"M{i + 1}" for i, k in enumerate(kinds)}
    rows = [
        [
            f"`{r.run_id}`", r.method, variant.get(id(r), "") or "–", str(r.seed), r.spec.preset,
            f"{len(r.stages_done)}/{len(r.spec.scenes)}", f"{r.wall_seconds:.1f}",
            ", ".join(label[k] for k in r.machine_kinds) or "–", str(r.path),
        ]
        for r in runs
    ]
    machines = "; ".join(f"{label[k]}: {k}" for k in kinds) if kinds else f"not recorded (runs trained before they kept `{MACHINE_FILE}`)"
    blocks += [
        Heading("Runs", 3),
        Paragraph(
            f"Wall time per run = the sum over its stages of training (`stage_seconds`) and evaluation (`eval_seconds`); {total:.1f} s over all {len(runs)} runs. "
            f"Seeds: {', '.join(sorted({str(r.seed) for r in runs}))}. Machines that trained them (a run's `{MACHINE_FILE}`): {machines}."
        ),
        Table(["Run", "Method", "Variant", "Seed", "Preset", "Stages", "Wall s", "Machine", "Path"], rows, align=["l", "l", "l", "r", "l", "r", "r", "l", "l"]),
        Paragraph("Each run's full configuration and the artifact keys it read (`hyperdcm-pipe cache show KEY` prints an input's manifest):"),
    ]
    blocks += [Details(f"{r.run_id} ({r.method}, seed {r.seed})", [Code(run_config(r), "json")]) for r in runs]
    return blocks


def write_report(
    runs: Sequence[Path],
    out_dir: Path,
    store: ArtifactStore | None = None,
    provenance: dict | None = None,
    figure_formats: Sequence[str] = DEFAULT_FIGURE_FORMATS,
    sweep_runs: Sequence[Path] = (),
) -> Path:
    """Write REPORT.md, REPORT.html and figures/ for ``runs`` into ``out_dir``; return REPORT.md's path.

    ``runs``: run directories or folders of them (``<store>/runs``). ``store``:
    the artifact store, for the embedding map (skipped with a note without
    it). ``provenance``: extra key/values for the provenance section (the
    demo passes its command line and total wall time). ``figure_formats``:
    any of png, svg, pdf (see :func:`reporting.style.parse_formats`); PNG is
    always written, the pages show it. ``sweep_runs``: the capacity sweep's
    runs at other memory sizes (with ``runs``' replay runs they give the
    sweep's table and figure; they enter no other table). Raises
    :class:`reporting.errors.ReportError` (before writing anything) for paths
    that are not runs, damaged run files, mixed scene orders or trainer
    versions, when no run is complete, or an ``out_dir`` that cannot hold a
    report (and, while writing, when it fills up).
    """
    t0 = time.perf_counter()
    started = now_utc()
    study = load_study(runs)
    out_dir = prepare_out_dir(out_dir)
    try:
        return _write(study, out_dir, store, provenance, figure_formats, sweep_runs, t0, started)
    except OSError as exc:  # a full disk, a quota, a folder made read-only meanwhile: one line, not a traceback
        if not _inside(exc.filename, out_dir):
            raise  # reading an input failed: not a problem of --out
        raise ReportError(f"--out {out_dir}: cannot write the report there ({exc.strerror or exc}); free space or name a writable folder") from None


def _inside(filename: Any, folder: Path) -> bool:
    if not isinstance(filename, (str, os.PathLike)):
        return False
    path, root = Path(filename).resolve(), folder.resolve()
    return path == root or root in path.parents


def prepare_out_dir(out_dir: Path) -> Path:
    """``out_dir``, created; a :class:`ReportError` naming it when it cannot hold a report.

    Why a check of its own: the study calls it before hours of training, so that an ``--out`` that names
    a file fails at once rather than after the last run.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ReportError(f"--out {out_dir}: is a file; name a new folder, or the folder of an earlier report")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ReportError(f"--out {out_dir}: a folder above it is a file; name a folder whose parents are folders") from None
    except OSError as exc:
        raise ReportError(f"--out {out_dir}: cannot create it ({exc.strerror or exc}); name a folder on a writable filesystem") from None
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise ReportError(f"--out {out_dir}: not writable; name a folder you can write to")
    return out_dir


def _write(
    study: Study, out_dir: Path, store: ArtifactStore | None, provenance: dict | None,
    figure_formats: Sequence[str], sweep_runs: Sequence[Path], t0: float, started: str,
) -> Path:
    t1, tf, rel = table_one(study), table_forgetting(study), table_relative(study)
    n_cases = sorted({int(row["n_cases"]) for r in study.runs for row in r.rows if row.get("n_cases")})
    doc = Document("HyperDCM study report")
    methods = len({g.method for g in study.groups})
    doc.add(
        Paragraph(
            f"Generated {started} from {len(study.all_runs)} training runs ({len(study.runs)} complete) of {methods} "
            f"methods, scenes trained in the order {' → '.join(study.scenes)}. Every number is computed from the runs' "
            "result files (results.parquet, predictions.parquet, online results, checkpoints) and the artifact store."
        ),
        Heading("Summary"),
        Paragraph(summary_paragraph(study, t1, tf)),
    )
    if n_cases:
        noise = ", ".join(f"{binomial_std(n):.1f} points with {n} test cases" for n in n_cases)
        doc.add(Paragraph(f"Sampling noise for scale: one scene's SR has a binomial std of up to {noise} per scene (at SR 50 %)."))
    doc.add(*_table_one_blocks(study, t1))
    doc.add(*_machine_blocks(study))
    doc.add(*floor_blocks(study, offline_references(study, out_dir, store)))
    doc.add(*_forgetting_blocks(study, tf, rel))
    doc.add(*_occupancy_blocks(study))
    t2, no_online = table_two(study)
    # a difference between two protocols' rows measures the protocols as much as the methods, and one between
    # runs of a seed that drove other episodes is no paired difference
    not_comparable = _protocols_mixed(study) or bool(_unpaired_closed_loop(study))
    if t2 is not None and not_comparable:
        t2.separation = {}
    paired_t2 = None if not_comparable else t2
    hyps = study.groups_of("hyp")
    for g in hyps:
        doc.add(*_paired_blocks([(t1, ["Drop"]), (tf, ["Final SR", "Forgetting", "BWT"]), (rel, ["mean"]), (paired_t2, ["SR %"])], g.key))
    if not hyps:
        doc.add(Paragraph("No complete `hyp` run, so there are no paired comparisons of it."))
    doc.add(*_table_two_blocks(study, t2, no_online))
    sweep = None
    if sweep_runs:
        extra = [load_run(p) for p in expand_paths(sweep_runs)]
        check_one_trainer_version([*study.runs, *study.incomplete, *extra])
        sweep = sweep_points([*study.runs, *extra], replay_methods())  # first: it names two runs of one size and seed
        check_sweep_runs([*study.runs, *extra], replay_methods(), study.scenes)
        left_out = sweep_left_out([*study.runs, *study.incomplete, *extra], replay_methods())
        doc.add(*_capacity_blocks(sweep, study, left_out))
    # The figures are drawn into a hidden folder and moved beside REPORT.md only once the pages are rendered:
    # drawn in place, an interrupted rerun (Ctrl-C, a kill, a full disk) left the earlier REPORT.md showing
    # this run's figures beside its own numbers.
    _remove_abandoned_staging(out_dir)
    staging = out_dir / f"{_STAGING}{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        fig_blocks, written = _figure_blocks(study, staging, store, figure_formats, sweep)
        doc.add(*fig_blocks)
        doc.add(*_incomplete_blocks(study))
        doc.add(*_provenance_blocks(study, out_dir, provenance, started, time.perf_counter() - t0, store))
        html, markdown = render_html(doc, staging), render_markdown(doc)
        fig_dir = out_dir / FIG_DIR
        fig_dir.mkdir(exist_ok=True)
        for name in sorted(written):
            os.replace(staging / FIG_DIR / name, fig_dir / name)
        for stem in FIGURE_STEMS:
            for fmt in FIGURE_FORMATS:
                if f"{stem}.{fmt}" not in written:
                    (fig_dir / f"{stem}.{fmt}").unlink(missing_ok=True)
        write_atomic(out_dir / REPORT_HTML, html)
        md = out_dir / REPORT_MD
        write_atomic(md, markdown)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return md


#: prefix of the hidden folder a report draws its figures into (``.figures.partial-<host>-<pid>-<rand>``)
_STAGING = ".figures.partial-"


def _remove_abandoned_staging(out_dir: Path) -> None:
    """Figure folders that a report killed on this host left in ``out_dir`` (a live one's, or another host's, are kept)."""
    host = socket.gethostname()
    for folder in (out_dir, out_dir / "figures"):  # and the files a killed writer left half-written there
        if folder.is_dir():
            remove_dead_writers_temporaries(folder)
    for p in out_dir.glob(f"{_STAGING}*"):
        try:
            owner, pid, _ = p.name[len(_STAGING) :].rsplit("-", 2)
            dead = owner == host and not pid_alive(int(pid))
        except ValueError:  # not a name this module writes
            continue
        if dead and p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
