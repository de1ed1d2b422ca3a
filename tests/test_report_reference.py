"""The report's statistics against independent references, and on hostile shapes of data.

References: scipy.stats (``binomtest`` for the sign test, ``t.ppf`` / ``t.interval``
for the capacity sweep's Student t intervals) where scipy is installed, and
numpy re-implementations of BWT (Lopez-Paz & Ranzato 2017) and Forgetting
(Chaudhry et al.) written here from the papers' formulas. Hostile shapes: one
and two seeds, zero-variance and all-zero differences, differences that are
zero in exact arithmetic but not in floats, NaN SRs, an SR beside zero test
cases, methods with other scene orders, a method equal to its runner-up.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from reporting.statistics import bootstrap_ci, compare, sign_test_p

SCENES = ("A", "B", "C")

#: sr(seed, stage, scene) -> the SR stored in results.parquet (None: null)
SRFn = Callable[[int, int, str], "float | None"]


def write_run(root: Path, method: str, seed: int, sr: SRFn, n_cases: Callable[[int, str], int] = lambda t, j: 96, scenes: tuple[str, ...] = SCENES) -> Path:
    """One complete run directory with the SR matrix ``sr(seed, stage, scene)``."""
    from tests.test_report_stats import write_run as write_results

    return write_results(root, method, seed, sr_of=lambda t, j: sr(seed, t, j), n_cases=n_cases, scenes=scenes)


# ---- reporting.statistics against scipy ----------------------------------------------------


def test_sign_test_is_scipys_exact_binomial_test() -> None:
    stats = pytest.importorskip("scipy.stats")
    for m in range(1, 16):
        for k in range(m + 1):
            d = np.array([1.0] * k + [-1.0] * (m - k) + [0.0, 0.0])  # zeros are dropped, as the sign test does
            assert sign_test_p(d) == pytest.approx(stats.binomtest(k, m, 0.5).pvalue, rel=1e-12), (m, k)
    assert sign_test_p(np.zeros(5)) == 1.0


def test_bootstrap_is_the_same_on_every_run_and_machine() -> None:
    """PCG64 seeded with 0 is one stream on every platform: the CI of fixed differences is pinned to the digit."""
    d = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    assert bootstrap_ci(d) == bootstrap_ci(d.copy())
    assert bootstrap_ci(d) == pytest.approx((1.2, 8.8), abs=1e-9)
    c = compare(dict(enumerate(d)), {s: 0.0 for s in range(5)}, higher_is_better=True)
    assert c.ci == pytest.approx((1.2, 8.8), abs=1e-9) and c.p == pytest.approx(0.0625) and c.words() == "better"


def test_zero_variance_and_all_zero_differences() -> None:
    base = {s: 50.0 + s for s in range(5)}
    same_gap = compare({s: v + 0.5 for s, v in base.items()}, base, higher_is_better=True)
    # the degenerate bootstrap of five equal differences is that point: it excludes 0, inside the margin
    assert same_gap.ci == (0.5, 0.5) and same_gap.words() == "better, by less than 2 points"
    assert same_gap.p == pytest.approx(2 / 2**5)
    none = compare(dict(base), dict(base), higher_is_better=True)
    assert none.ci == (0.0, 0.0) and none.p == 1.0 and none.words() == "no difference within ±2 points"
    assert none.interval() == "+0.0 [95% CI +0.0, +0.0]"  # never "-0.0"


def test_differences_zero_in_exact_arithmetic_decide_nothing() -> None:
    """Means of the same SRs summed in another order differ by 7e-15: that is no difference, not "better"."""
    srs = [[79.16666666666667, 47.22222222222222, 40.625], [98.26388888888889, 41.31944444444444, 61.111111111111114]]
    a = {s: sum(x) / 3 for s, x in enumerate(srs * 3)}
    b = {s: sum(reversed(x)) / 3 for s, x in enumerate(srs * 3)}
    assert all(a[s] != b[s] for s in a)  # the float noise this test is about
    c = compare(a, b, higher_is_better=a[0] > b[0])  # the direction in which the noise looks like "better"
    assert c.diff == 0.0 and c.ci == (0.0, 0.0) and c.words() == "no difference within ±2 points" and c.p == 1.0


def test_one_and_two_seeds_decide_nothing() -> None:
    one = compare({0: 60.0}, {0: 40.0}, higher_is_better=True)
    assert one.ci is None and one.p is None and one.words() == "cannot be decided (needs at least 5 paired seeds)"
    two = compare({0: 60.0, 1: 61.0}, {0: 40.0, 1: 41.0}, higher_is_better=True)
    assert two.decision == "undecided" and not two.separated and two.n == 2
    apart = compare({0: 1.0, 1: 2.0}, {5: 1.0, 6: 2.0}, higher_is_better=True)
    assert apart.n == 0 and apart.words() == "cannot be decided (no seed in common)"


# ---- reporting.metrics against the papers' formulas -----------------------------------------


def reference_bwt_forgetting(R: np.ndarray) -> tuple[float, float]:
    """R[t, j] (0-based, lower triangle): BWT = 1/(T-1) sum_{i<T} R[T,i] - R[i,i]; F = 1/(T-1) sum_{j<T} max_{l<T} R[l,j] - R[T,j]."""
    T = R.shape[0]
    bwt = np.mean([R[T - 1, i] - R[i, i] for i in range(T - 1)])
    forgetting = np.mean([max(R[l, j] for l in range(j, T - 1)) - R[T - 1, j] for j in range(T - 1)])
    return float(bwt), float(forgetting)


def test_bwt_and_forgetting_match_the_papers_on_random_matrices() -> None:
    from reporting.metrics import SRMatrix

    rng = np.random.default_rng(7)
    for T in (2, 3, 5):
        scenes = tuple("ABCDE"[:T])
        for _ in range(20):
            R = np.round(rng.uniform(0, 100, size=(T, T)), 1)
            rows = [{"stage": t + 1, "eval_scene": scenes[j], "sr": R[t, j]} for t in range(T) for j in range(t + 1)]
            m = SRMatrix.from_rows(rows, scenes)
            bwt, forgetting = reference_bwt_forgetting(R)
            assert m.bwt() == pytest.approx(bwt) and m.forgetting() == pytest.approx(forgetting)
            assert m.final_sr() == pytest.approx(R[T - 1].mean())


# ---- the report on hostile runs ------------------------------------------------------------


def _sr(stage: int, scene: str) -> float:
    return {(1, "A"): 60.0, (2, "A"): 40.0, (2, "B"): 62.0, (3, "A"): 30.0, (3, "B"): 45.0, (3, "C"): 66.0}[stage, scene]


def test_a_nan_sr_is_skipped_like_a_null_one(tmp_path: Path) -> None:
    """A NaN cell used to make the seed's SR(1~B) NaN, so the column dropped the seed instead of the scene."""
    from reporting.collect import load_study
    from reporting.tables import table_one

    def with_hole(value: float | None) -> SRFn:
        return lambda seed, t, j: value if (seed, t, j) == (1, 2, "A") else _sr(t, j) + seed

    for value in (None, float("nan")):
        root = tmp_path / f"runs-{value}"
        study = load_study([write_run(root, "hyp", s, with_hole(value)) for s in range(3)])
        row = table_one(study).rows[0]
        assert row.values[1] == {0: 51.0, 1: _sr(2, "B") + 1, 2: 53.0}, value  # seed 1's 1~B: scene B alone
        assert row.is_partial(1) and not row.is_partial(0)


def test_an_sr_beside_zero_test_cases_is_no_sr(tmp_path: Path) -> None:
    """SR 0.0 stored for a scene evaluated on 0 cases is undefined, never a measured 0 (Drop would grow by 10)."""
    from reporting.collect import load_study
    from reporting.tables import table_one

    def sr(seed: int, t: int, j: str) -> float:
        return 0.0 if (t, j) == (3, "A") else _sr(t, j)

    run = write_run(tmp_path / "runs", "hyp", 0, sr, n_cases=lambda t, j: 0 if (t, j) == (3, "A") else 96)
    t1 = table_one(load_study([run]))
    row = t1.rows[0]
    drop = t1.column_index("Drop")
    assert row.values[drop][0] == pytest.approx(60.0 - (45.0 + 66.0) / 2)  # SR(1~C) over B and C only
    assert row.is_partial(drop) and row.is_partial(2)


def test_a_method_equal_to_its_runner_up_up_to_summation_order_is_not_bold(tmp_path: Path) -> None:
    """tiny-er's final SRs are euc's on permuted scenes: the same final SR, which no column may bold."""
    from reporting.collect import load_study
    from reporting.tables import table_forgetting

    finals = [(79.16666666666667, 47.22222222222222, 40.625), (98.26388888888889, 41.31944444444444, 61.111111111111114)]

    def matrix(reverse: bool) -> SRFn:
        def sr(seed: int, t: int, j: str) -> float:
            f = finals[seed % 2][::-1] if reverse else finals[seed % 2]
            return f[SCENES.index(j)] if t == 3 else 50.0
        return sr

    paths = [write_run(tmp_path / "runs", m, s, matrix(m == "tiny-er")) for m in ("euc", "tiny-er") for s in range(6)]
    tf = table_forgetting(load_study(paths))
    j = tf.column_index("Final SR")
    sep = tf.separation[j]
    assert {tf.rows[sep.best].group.key, tf.rows[sep.runner_up].group.key} == {"euc", "tiny-er"}
    assert sep.comparison.words() == "no difference within ±2 points"
    assert not any(tf.is_best(i, j) for i in range(len(tf.rows)))


def test_no_bold_for_a_best_that_a_third_method_is_not_separated_from(tmp_path: Path) -> None:
    """Drop: hyp 20.0 is 1 point below euc (21.0) on every seed, so it is separated from the runner-up; tiny-er
    (21.1) swings by +-10 around it, and hyp against tiny-er is -1.1 [95% CI -8.7, +6.5]: hyp is not the best."""
    from reporting.collect import load_study
    from reporting.report import _bold_note
    from reporting.summary import _best_sentence
    from reporting.tables import table_one

    first = {"hyp": [60.0] * 6, "euc": [61.0] * 6, "tiny-er": [71.0, 51.0, 73.0, 49.0, 70.0, 52.5]}

    def m(method: str) -> SRFn:
        return lambda seed, t, j: first[method][seed] + seed if t == 1 else 40.0 + seed

    t1 = table_one(load_study([write_run(tmp_path / "runs", meth, s, m(meth)) for meth in first for s in range(6)]))
    d = t1.column_index("Drop")
    sep = t1.separation[d]
    keys = [r.group.key for r in t1.rows]
    assert (keys[sep.best], keys[sep.runner_up]) == ("hyp", "euc") and sep.comparison.decision == "better"
    assert sep.unseparated is not None and keys[sep.unseparated[0]] == "tiny-er"
    diffs = np.array([first["hyp"][s] - first["tiny-er"][s] for s in range(6)])  # Drop differences: stage 1 only
    other = sep.unseparated[1]
    assert other.diff == pytest.approx(diffs.mean()) and other.ci == pytest.approx(bootstrap_ci(diffs)) and other.words() == "inconclusive"
    assert not any(t1.is_best(i, d) for i in range(len(keys)))
    assert "Drop (`hyp` is separated from the runner-up `euc` but not from `tiny-er`: -1.1 [95% CI -12.0, +9.8], inconclusive)" in _bold_note(t1).text
    sentence = _best_sentence(t1, "Drop", "Drop")
    assert sentence is not None and sentence.endswith("inconclusive, so it is not the best.")


def test_none_against_joint_keeps_by_less_than_the_margin(tmp_path: Path) -> None:
    """Drop of none 0.5 below joint's on every seed: separated, but inside ±2 points, and the summary says so."""
    from reporting.collect import load_study
    from reporting.summary import summary_paragraph
    from reporting.tables import table_forgetting, table_one

    def m(first: float) -> SRFn:
        return lambda seed, t, j: (first + seed) if t == 1 else (50.0 + seed)

    paths = [write_run(tmp_path / "runs", meth, s, m(first)) for meth, first in (("joint", 60.5), ("none", 60.0), ("hyp", 59.0)) for s in range(5)]
    study = load_study(paths)
    para = summary_paragraph(study, table_one(study), table_forgetting(study))
    assert "training without replay forgets less than joint retraining, by less than 2 points." in para


def test_the_sign_test_caution_follows_the_fewest_decided_pairs(tmp_path: Path) -> None:
    """hyp and euc with 6 seeds, none with 5: the row against none has 5 pairs, whose sign test cannot go below 0.0625."""
    from reporting.collect import load_study
    from reporting.report import _paired_blocks
    from reporting.tables import table_one

    def m(first: float) -> SRFn:
        return lambda seed, t, j: (first + seed) if t == 1 else (40.0 + seed % 3)

    given = {"hyp": range(6), "euc": range(6), "none": range(5)}
    paths = [write_run(tmp_path / "runs", meth, s, m({"hyp": 50.0, "euc": 55.0, "none": 60.0}[meth])) for meth, seeds in given.items() for s in seeds]
    _, explain, table = _paired_blocks([(table_one(load_study(paths)), ["Drop"])], "hyp")
    assert {r[1]: r[3] for r in table.rows} == {"`euc`": "6", "`none`": "5"}
    assert "Caution: with 5 pairs the exact sign test cannot go below p = 0.0625" in explain.text


def test_runs_in_other_scene_orders_are_a_clear_error(tmp_path: Path) -> None:
    from reporting.collect import load_study
    from reporting.errors import ReportError

    a = write_run(tmp_path / "runs", "hyp", 0, lambda s, t, j: 50.0)
    b = write_run(tmp_path / "runs", "euc", 0, lambda s, t, j: 50.0, scenes=("B", "A", "C"))
    with pytest.raises(ReportError, match="different scene orders"):
        load_study([a, b])


# ---- reporting.capacity: Student t -----------------------------------------------------------


def test_t_quantiles_and_intervals_are_scipys() -> None:
    """The normal 1.96 used from 21 seeds on is 5.8 % below t(0.975, 21): too narrow an interval."""
    stats = pytest.importorskip("scipy.stats")
    from reporting.capacity import Interval, t975

    for df in range(1, 400):
        assert t975(df) == pytest.approx(stats.t.ppf(0.975, df), abs=5e-4), df
    rng = np.random.default_rng(3)
    for n in (2, 3, 5, 21, 25, 40):
        x = rng.normal(10, 3, size=n)
        iv = Interval.of(list(x))
        lo, hi = stats.t.interval(0.95, n - 1, loc=x.mean(), scale=x.std(ddof=1) / math.sqrt(n))
        assert iv.mean == pytest.approx(x.mean())
        # half-widths: the table's 3 decimals of t are within 2e-4 of scipy's
        assert iv.high - iv.mean == pytest.approx((hi - lo) / 2, rel=2e-4) and iv.mean - iv.low == pytest.approx((hi - lo) / 2, rel=2e-4), n


def test_no_difference_without_a_margin_names_no_points() -> None:
    # collisions per metre have no equivalence margin: equal on every seed is "no difference", not "within ±0 points"
    same = {s: 0.5 for s in range(5)}
    assert compare(same, dict(same), higher_is_better=False, margin=0.0).words() == "no difference"
    assert compare(same, dict(same), higher_is_better=True).words() == "no difference within ±2 points"
