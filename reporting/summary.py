"""The plain-language paragraph under the report's title, in the decision language of :mod:`reporting.statistics`.

Nothing here is a hard-coded conclusion, and no gap is stated without its
uncertainty: every comparison is paired by seed and quoted as the mean
difference with its 95 % bootstrap CI, the sign test's p, and the decision
the CI allows ("better", "worse", "no difference within ±X points",
"inconclusive", or "cannot be decided" with too few paired seeds). What it
states:

1. on Drop, final SR and Forgetting: which continual-learning method (Joint,
   the upper bound, is not ranked) has the best mean, and what the paired
   comparison with the runner-up decides;
2. HyperDCM-Hyp against every other continual-learning variant on the same
   three metrics, grouped by decision;
3. whether no replay (``none``) forgets more than joint retraining (Drop).

Comparison 3 pairs variants trained with the same preset, policy and train
settings (:meth:`reporting.collect.Study.counterpart`); in 2 a variant
trained with other settings is named with the settings that differ.
"""

from __future__ import annotations

from reporting.collect import Study
from reporting.statistics import EQUIVALENCE_MARGIN, LEVEL, MIN_PAIRS, RESAMPLES, Comparison
from reporting.tables import PARTIAL, ResultTable, TableRow, cell_text, compare_rows, comparisons

#: (table, column, how the sentence names it): the metrics the paragraph speaks about
_SPOKEN = (("one", "Drop", "Drop"), ("forgetting", "Final SR", "final SR"), ("forgetting", "Forgetting", "Forgetting"))


def _name(row: TableRow) -> str:
    return f"{row.group.short} (`{row.group.key}`)"


def _evidence(c: Comparison) -> str:
    """"the paired difference is -3.6 [95% CI -10.1, +2.9] points (sign test p = 0.25, 5 paired seeds)";
    only the number of seeds where there is no interval, so no gap is ever quoted bare."""
    seeds = f"{c.n} paired seed{'s' if c.n != 1 else ''}"
    if c.ci is None or c.decision == "undecided":
        return f"with {seeds}"
    return f"the paired difference is {c.interval()} points (sign test p = {c.p:.2g}, {seeds})"


def _verdict(c: Comparison, a: TableRow) -> str:
    if c.separated:
        return f"{_name(a)} is {c.decision}" + (f", {c.size_note}" if c.size_note else "")
    return c.words()


def _best_sentence(table: ResultTable, col: str, what: str) -> str | None:
    j = table.column_index(col)
    sep = table.separation.get(j)
    if sep is None:
        return None
    best, second, c = table.rows[sep.best], table.rows[sep.runner_up], sep.comparison
    text = (
        f"Best mean {what}: {_name(best)} ({cell_text(table, sep.best, j)}); against the runner-up {_name(second)} "
        f"({cell_text(table, sep.runner_up, j)}), {_evidence(c)}: {_verdict(c, best)}"
    )
    if sep.unseparated is not None:  # separated from the runner-up, not from a row ranked below it
        k, oc = sep.unseparated
        other = table.rows[k]
        text += f"; but against {_name(other)} ({cell_text(table, k, j)}), {_evidence(oc)}: {oc.words()}, so it is not the best"
    return text + "."


def _hyp_sentence(table: ResultTable, key: str, col: str, what: str) -> str | None:
    hyp = table.row_of(key)
    found = [(o, c) for o, _, c in comparisons(table, key, [col]) if not o.group.reference]
    if hyp is None or not found:
        return None
    by_words: dict[str, list[str]] = {}
    decisions: dict[str, Comparison] = {}  # a comparison behind each wording, to phrase it
    for other, c in found:
        # a comparison of methods trained with other settings says so in its words (compare_rows)
        evidence = f" ({c.interval()})" if c.ci is not None and c.decision != "undecided" else ""
        by_words.setdefault(c.words(), []).append(f"{_name(other)}{evidence}")
        decisions.setdefault(c.words(), c)
    parts = []
    for w, names in by_words.items():
        c = decisions[w]
        if c.separated:
            parts.append(f"{c.decision} than {', '.join(names)}" + (f" {c.size_note}" if c.size_note else ""))
        else:
            parts.append(f"{w} against {', '.join(names)}")
    return f"{_name(hyp)} on {what}, hyp minus the other: " + "; ".join(parts) + "."


def _none_sentence(study: Study, t1: ResultTable) -> list[str]:
    out = []
    drop = t1.column_index("Drop")
    for none in [r for r in t1.rows if r.group.method == "none"]:
        jg = study.counterpart("joint", none.group)
        joint = t1.row_of(jg.key) if jg is not None else None
        if joint is None:
            continue
        c = compare_rows(none, joint, drop, t1.columns[drop])
        meaning = {"worse": "training without replay forgets more than joint retraining", "better": "training without replay forgets less than joint retraining"}
        out.append(
            f"{_name(none)} against {_name(joint)} on Drop ({cell_text(t1, t1.rows.index(none), drop)} against {cell_text(t1, t1.rows.index(joint), drop)}), "
            # a separated difference inside the margin keeps its "by less than 2 points", as every other sentence does
            f"{_evidence(c)}: {meaning.get(c.decision, c.words())}{', ' + c.size_note if c.separated and c.size_note else ''}."
        )
    return out


def summary_paragraph(study: Study, t1: ResultTable, tf: ResultTable) -> str:
    """The paragraph (see the module docstring) from Table I (``t1``) and the forgetting metrics (``tf``)."""
    last = study.stage_labels[-1]
    final = len(study.scenes) - 1
    drop = t1.column_index("Drop")
    ranked = [r for r in t1.rows if not r.group.reference]
    if len(study.scenes) < 2:
        return f"Only one scene was trained, so there is no Drop to compare; SR({last}) is in the table below."
    if not ranked:
        ref = t1.rows[0]
        return (
            f"Only the upper bound {_name(ref)} was run (Drop {ref.cells[drop].fmt(1)}, SR({last}) {ref.cells[final].fmt(1)}); "
            "there is no continual-learning method to rank."
        )
    out = [
        f"Every comparison is paired by seed (seeds {', '.join(map(str, study.seeds))}) and stated as the mean difference with its "
        f"{100 * LEVEL:g} % expanded percentile bootstrap CI ({RESAMPLES:,} resamples) and an exact sign test; a decision needs at least "
        f"{MIN_PAIRS} paired seeds, and \"no difference\" means the CI lies within ±{EQUIVALENCE_MARGIN:g} points."
    ]
    if gaps := study.missing_seeds_text():
        out.append(gaps)
    tables = {"one": t1, "forgetting": tf}
    out += [s for key, col, what in _SPOKEN if (s := _best_sentence(tables[key], col, what))]
    for hyp in study.groups_of("hyp"):
        out += [s for key, col, what in _SPOKEN if (s := _hyp_sentence(tables[key], hyp.key, col, what))]
    out += _none_sentence(study, t1)
    text = " ".join(out)
    if PARTIAL in text:  # the marks travel with the numbers; say once what they mean
        text += (f" {PARTIAL}: computed without an evaluation that has no SR (no test cases), so over fewer scenes than the "
                 "column names; its comparisons pair seeds whose values may average different scenes (listed under Forgetting metrics).")
    return text
