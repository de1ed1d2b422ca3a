"""The plain-language paragraph under the report's title, computed from Table I.

Nothing here is a hard-coded conclusion: each sentence is chosen by comparing
numbers of the table. What it states:

1. which continual-learning method (Joint, the upper bound, is not ranked)
   has the lowest Drop and which has the highest final SR(1~last);
2. whether the gap to the runner-up exceeds the seed spread -- the gap is
   called clear when it is larger than the sample std of both methods; with
   one seed the spread is unknown, and the gap is compared with the
   test-case sampling noise instead: the binomial std of one scene's SR at
   50 % over its n test cases, 100 * sqrt(0.25 / n) points (5.1 for 96);
3. how HyperDCM-Hyp compares with TinyER, HyperDCM-Euc and no replay;
4. whether no replay (``none``) forgets more than joint retraining.

Comparisons 3 and 4 pair variants trained with the same preset, policy and
train settings (a method with a single variant pairs with anything), so a
learning-rate sweep never compares one method's lr with another's.
"""

from __future__ import annotations

import math

from reporting.collect import Study, settings_diff
from reporting.tables import ResultTable, Stat, TableRow


def sampling_noise(n_cases: int) -> float:
    """Binomial std (SR points) of one scene's SR at 50 % over ``n_cases`` test cases: the largest it gets."""
    return 100.0 * math.sqrt(0.25 / n_cases) if n_cases > 0 else float("nan")


def _name(row: TableRow) -> str:
    return f"{row.group.short} (`{row.group.method}`)"


def _v(s: Stat) -> str:
    return s.fmt(1)


def _gap_clause(best: TableRow, second: TableRow, col: int, what: str, noise: float, n_cases: int) -> str:
    a, b = best.cells[col], second.cells[col]
    assert a.mean is not None and b.mean is not None
    gap = abs(a.mean - b.mean)
    head = f"The gap in {what} to the runner-up, {_name(second)} ({_v(b)}), is {gap:.1f} points"
    if a.std is not None and b.std is not None:
        spread = max(a.std, b.std)
        if gap > spread:
            return f"{head}, larger than the seed spread (std {a.std:.1f} and {b.std:.1f}), so the ranking holds across seeds."
        return f"{head}, within the seed spread (std {a.std:.1f} and {b.std:.1f}), so the two are not separated by these seeds."
    seeds = "one seed" if min(a.n, b.n) <= 1 else "these seeds"
    tail = (
        f"beyond the test-case sampling noise of {n_cases} cases (about {noise:.0f} points), but unconfirmed across seeds."
        if gap > noise
        else f"within the test-case sampling noise of {n_cases} cases (about {noise:.0f} points), so not a real difference on this evidence."
    )
    return f"{head}; with {seeds} the seed spread is unknown, and the gap is {tail}"


def _compare(hyp: TableRow, other: TableRow, drop: int, final: int) -> str:
    hd, od = hyp.cells[drop].mean, other.cells[drop].mean
    hf, of = hyp.cells[final].mean, other.cells[final].mean
    parts = []
    if hd is not None and od is not None:
        d = od - hd
        parts.append(
            f"a Drop {abs(d):.1f} points {'lower' if d > 0 else 'higher'} than {_name(other)} ({od:.1f})"
            if d != 0
            else f"the same Drop as {_name(other)} ({od:.1f})"
        )
    if hf is not None and of is not None:
        d = hf - of
        parts.append(f"a final SR {abs(d):.1f} points {'higher' if d > 0 else 'lower'} (its {of:.1f})" if d != 0 else f"the same final SR ({of:.1f})")
    diff = settings_diff([hyp.group, other.group])
    note = f" (trained with different {', '.join(diff[:3])}{', ...' if len(diff) > 3 else ''})" if diff else ""
    return " and ".join(parts) + note


def summary_paragraph(study: Study, table: ResultTable) -> str:
    """The paragraph (see the module docstring); Markdown inline marks only."""
    n_cases = _n_cases(study)
    noise = sampling_noise(n_cases)
    last = study.stage_labels[-1]
    final = len(study.scenes) - 1
    drop = table.column_index("Drop")
    ranked = [r for r in table.rows if not r.group.reference]
    out: list[str] = []
    if len(study.scenes) < 2:
        return f"Only one scene was trained, so there is no Drop to compare; SR({last}) is in the table below."
    if not ranked:
        ref = table.rows[0]
        return f"Only the upper bound {_name(ref)} was run (Drop {_v(ref.cells[drop])}, SR({last}) {_v(ref.cells[final])}); there is no continual-learning method to rank."
    by_drop = sorted((r for r in ranked if r.cells[drop].mean is not None), key=lambda r: r.cells[drop].mean)  # type: ignore[arg-type,return-value]
    by_final = sorted((r for r in ranked if r.cells[final].mean is not None), key=lambda r: -r.cells[final].mean)  # type: ignore[operator]
    bd, bf = by_drop[0], by_final[0]
    if bd is bf:
        out.append(
            f"Among the {len(ranked)} continual-learning variants, {_name(bd)} has the lowest Drop ({_v(bd.cells[drop])}) "
            f"and also the highest final SR({last}) ({_v(bf.cells[final])})."
        )
    else:
        out.append(
            f"Among the {len(ranked)} continual-learning variants, {_name(bd)} has the lowest Drop ({_v(bd.cells[drop])}), "
            f"while {_name(bf)} has the highest final SR({last}) ({_v(bf.cells[final])})."
        )
    if len(by_drop) >= 2:
        out.append(_gap_clause(by_drop[0], by_drop[1], drop, "Drop", noise, n_cases))
    if len(by_final) >= 2:
        out.append(_gap_clause(by_final[0], by_final[1], final, f"SR({last})", noise, n_cases))
    for hyp in _rows(table, "hyp"):
        others = [r for r in (_counterpart(table, m, hyp) for m in ("tiny-er", "euc", "none")) if r is not None]
        if others:
            lead = f"{_name(hyp)[:-1]}; Drop {_v(hyp.cells[drop])}, SR({last}) {_v(hyp.cells[final])})"
            out.append(f"{lead} has " + "; ".join(_compare(hyp, o, drop, final) for o in others) + ".")
    for none in _rows(table, "none"):
        joint = _counterpart(table, "joint", none)
        if joint is None or none.cells[drop].mean is None or joint.cells[drop].mean is None:
            continue
        d = none.cells[drop].mean - joint.cells[drop].mean
        diff = settings_diff([none.group, joint.group])
        caveat = f" Note that the two were trained with different {', '.join(diff[:3])}." if diff else ""
        sn, sj = none.cells[drop].std, joint.cells[drop].std
        small = abs(d) <= (max(sn, sj) if sn is not None and sj is not None else noise)
        if d > 0:
            out.append(
                f"Training without replay forgets: the Drop of {_name(none)} from {study.stage_labels[0]} to {last} is "
                f"{none.cells[drop].mean:.1f} against {joint.cells[drop].mean:.1f} for {_name(joint)}, {d:.1f} points more"
                + (" (a gap within the seed spread or sampling noise)." if small else ".")
                + caveat
            )
        else:
            out.append(
                f"{_name(none)} does not forget more than joint retraining here (Drop {none.cells[drop].mean:.1f} against "
                f"{joint.cells[drop].mean:.1f} for {_name(joint)}): these runs show no catastrophic forgetting to prevent."
                + caveat
            )
    return " ".join(out)


def _rows(table: ResultTable, method: str) -> list[TableRow]:
    return [r for r in table.rows if r.group.method == method]


def _counterpart(table: ResultTable, method: str, like: TableRow) -> TableRow | None:
    """``method``'s row trained with ``like``'s settings; its only row if it has one; else None."""
    rows = _rows(table, method)
    same = [r for r in rows if r.group.settings_key == like.group.settings_key]
    if same:
        return same[0]
    return rows[0] if len(rows) == 1 and len(_rows(table, like.group.method)) == 1 else None


def _n_cases(study: Study) -> int:
    """Test cases per scene evaluation (the smallest seen, to be conservative about noise)."""
    ns = [int(r["n_cases"]) for run in study.runs for r in run.rows if r.get("n_cases")]
    return min(ns) if ns else 0
