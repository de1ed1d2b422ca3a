"""Forgetting metrics and paired statistics of the report, against references computed here.

The maths (:mod:`reporting.metrics`, :mod:`reporting.statistics`) is checked
against hand sums, analytically known intervals and an exact enumeration of
the bootstrap distribution; the report (bolding, the paired table, the
summary's decisions) against hand-built results tables of 6 paired seeds
whose per-seed differences are known here.
"""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from reporting.metrics import SRMatrix, run_metrics
from reporting.statistics import NULL_EXCLUSION, bootstrap_ci, compare, expanded_tail, paired_differences, sign_test_p

NAN = float("nan")


# ---- reporting.statistics -----------------------------------------------------------------


def reference_tail(n: int) -> float:
    """Hesterberg's expanded tail, alpha'/2 = Phi(-sqrt(n / (n - 1)) t(0.975, n - 1)), from scipy's t and normal."""
    from scipy import stats

    return float(stats.norm.cdf(-math.sqrt(n / (n - 1)) * stats.t.ppf(0.975, n - 1)))


def reference_bootstrap(d: np.ndarray, seed: int = 0, resamples: int = 10_000) -> tuple[float, float]:
    """One resample at a time, with the report's seed: the same stream, drawn independently, cut at the expanded tails."""
    rng = np.random.default_rng(seed)
    means = [d[rng.integers(0, len(d), size=len(d))].mean() for _ in range(resamples)]
    tail = 100.0 * expanded_tail(len(d))  # checked against scipy's below; its last digits move the cut
    lo, hi = np.percentile(means, [tail, 100.0 - tail])
    return float(lo), float(hi)


def exact_bootstrap_quantiles(d: np.ndarray) -> tuple[float, float]:
    """The expanded tails' points of the exact bootstrap distribution: all n^n equally likely resamples."""
    means = np.sort([float(np.mean(c)) for c in itertools.product(d, repeat=len(d))])
    tail = reference_tail(len(d))
    return float(np.quantile(means, tail)), float(np.quantile(means, 1.0 - tail))


@pytest.mark.parametrize("n", [2, 3, 5, 6, 8, 10, 20, 30, 31, 50])
def test_expanded_tail_against_scipy(n: int) -> None:
    # 5e-4 in t(0.975, df) (the table's digits) moves the tail by under 1 % of itself
    assert expanded_tail(n) == pytest.approx(reference_tail(n), rel=1e-2)
    assert expanded_tail(n) < 0.025  # always wider than the plain percentile interval


def test_two_equal_methods_are_called_different_about_as_often_as_the_table_says() -> None:
    """The plain percentile interval excluded 0 for two equal methods in 15.8 % of 5-seed draws; a 95 % interval should in 5 %."""
    rng = np.random.default_rng(7)
    draws = 1500
    rates = {}
    for n in (5, 8):
        hits = 0
        for _ in range(draws):
            lo, hi = bootstrap_ci(rng.normal(0.0, 5.0, n))
            hits += lo > 0 or hi < 0
        rates[n] = 100.0 * hits / draws
    se = 100.0 * math.sqrt(0.05 * 0.95 / draws)  # 0.56 points
    assert abs(rates[5] - NULL_EXCLUSION[5]) < 4 * se, rates
    assert rates[5] < 12.0 and rates[8] < 5.0 + 4 * se, rates  # the plain interval: 15.8 and 11.1


def test_bootstrap_of_equal_differences_is_that_point() -> None:
    lo, hi = bootstrap_ci(np.full(6, -2.5))
    assert lo == pytest.approx(-2.5, abs=1e-12) and hi == pytest.approx(-2.5, abs=1e-12)


@pytest.mark.parametrize("d", [[1.0, 4.0], [3.0, -2.0, 7.0]])
def test_bootstrap_of_two_or_three_values_is_their_range(d: list[float]) -> None:
    # the smallest (largest) value fills a whole resample with probability 1/n^n (1/4, 1/27), above the expanded tail
    assert bootstrap_ci(np.array(d)) == (min(d), max(d))


def test_bootstrap_matches_a_direct_resampling_and_the_exact_distribution() -> None:
    d = np.array([1.0, 2.0, 3.0, 5.0, 8.0, -1.0])
    lo, hi = bootstrap_ci(d)
    assert (lo, hi) == pytest.approx(reference_bootstrap(d), abs=1e-12)
    d5 = d[:5]
    exact = exact_bootstrap_quantiles(d5)  # 3125 resamples, every one once
    got = bootstrap_ci(d5)
    # Monte Carlo error of a 2.5 % quantile from 10,000 draws is a few hundredths of the spread here
    assert got == pytest.approx(exact, abs=0.1 * float(np.std(d5)))
    assert got[0] < np.mean(d5) < got[1]


def binom_two_sided(n: int, k: int) -> float:
    """By hand: 2 * P(X <= min(k, n-k)) for X ~ Binomial(n, 1/2), capped at 1."""
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(min(k, n - k) + 1)) / 2**n)


def test_sign_test_against_binomial_sums() -> None:
    assert sign_test_p(np.array([1.0] * 6)) == pytest.approx(2 / 64)
    assert sign_test_p(np.array([-1.0] * 6)) == pytest.approx(2 / 64)
    assert sign_test_p(np.array([1.0, 2, 3, 4, 5, -1])) == pytest.approx(2 * (1 + 6) / 64)
    assert sign_test_p(np.array([1.0, 1, 1, -1, -1, -1])) == 1.0
    assert sign_test_p(np.array([1.0, 1, 1, 1, 1, 0])) == pytest.approx(2 / 32)  # the zero is dropped
    d = np.array([3.0, 1, 2, 5, 1, 1, 4, -2, -1])
    assert sign_test_p(d) == pytest.approx(2 * (1 + 9 + 36) / 512) == pytest.approx(binom_two_sided(9, 7))
    assert sign_test_p(np.zeros(4)) == 1.0


def test_decisions_better_worse_equivalent_inconclusive_undecided() -> None:
    seeds = range(6)
    base = {s: 50.0 for s in seeds}
    clearly = {s: 50.0 + 10 + (-1) ** s * 0.5 for s in seeds}
    c = compare(clearly, base, higher_is_better=True)
    assert c.decision == "better" and c.words() == "better" and c.separated
    assert c.diff == pytest.approx(10.0) and c.ci == pytest.approx(reference_bootstrap(np.array([10.5, 9.5] * 3)))
    assert c.p == pytest.approx(2 / 64)
    assert compare(clearly, base, higher_is_better=False).words() == "worse"  # say, a higher Drop
    close = {s: 50.0 + [0.3, -0.2, 0.1, -0.4, 0.2, 0.0][s] for s in seeds}
    e = compare(close, base, higher_is_better=True)
    assert e.decision == "equivalent" and e.words() == "no difference within ±2 points" and not e.separated
    assert compare(close, base, higher_is_better=True, margin=0.1).decision == "inconclusive"
    wide = {s: 50.0 + [-5.0, 6.0, -3.0, 8.0, -2.0, 4.0][s] for s in seeds}
    i = compare(wide, base, higher_is_better=True)
    lo, hi = reference_bootstrap(np.array([-5.0, 6.0, -3.0, 8.0, -2.0, 4.0]))
    assert i.ci == pytest.approx((lo, hi)) and lo < 0 < hi and hi > 2
    assert i.decision == "inconclusive" and i.words() == "inconclusive"
    assert i.p == pytest.approx(binom_two_sided(6, 3)) == 1.0
    # one seed, too few seeds, or no seed in common: no decision, whatever the values
    one = compare({0: 90.0}, {0: 10.0}, higher_is_better=True)
    assert one.decision == "undecided" and one.ci is None and one.p is None and "cannot be decided" in one.words()
    few = compare({s: clearly[s] for s in range(3)}, base, higher_is_better=True)
    assert few.n == 3 and few.decision == "undecided"
    apart = compare({0: 1.0, 1: 2.0}, {2: 1.0, 3: 2.0}, higher_is_better=True)
    assert apart.n == 0 and apart.words() == "cannot be decided (no seed in common)"
    # separated, but the whole CI inside the margin: still better (the bolding rule), said to be small
    slight = {s: 51.0 + (-1) ** s * 0.2 for s in seeds}
    sl = compare(slight, base, higher_is_better=True)
    assert sl.decision == "better" and sl.separated and sl.within_margin and sl.ci[1] < 2
    assert sl.words() == "better, by less than 2 points"
    assert compare(slight, base, higher_is_better=False).words() == "worse, by less than 2 points"
    assert not c.within_margin and not e.within_margin


def test_pairs_only_seeds_with_values_on_both_sides() -> None:
    a = {0: 5.0, 1: None, 2: NAN, 3: 7.0, 4: 1.0}
    b = {0: 1.0, 1: 2.0, 2: 3.0, 3: 2.0, 5: 9.0}
    assert paired_differences(a, b) == {0: 4.0, 3: 5.0}


# ---- reporting.metrics --------------------------------------------------------------------


def matrix_rows(R: dict[tuple[int, str], float | None]) -> list[dict[str, Any]]:
    return [{"stage": t, "eval_scene": s, "sr": v} for (t, s), v in R.items()]


R3 = {(1, "A"): 70.0, (2, "A"): 40.0, (2, "B"): 80.0, (3, "A"): 50.0, (3, "B"): 60.0, (3, "C"): 90.0}


def test_final_sr_forgetting_bwt_by_hand() -> None:
    m = SRMatrix.from_rows(matrix_rows(R3), ("A", "B", "C"))
    got = run_metrics(m)
    assert got["Final SR"] == pytest.approx((50 + 60 + 90) / 3)
    # Forgetting: A best before the end 70 (stage 1) -> 70 - 50; B best 80 -> 80 - 60
    assert got["Forgetting"] == pytest.approx(((70 - 50) + (80 - 60)) / 2)
    # BWT: A 50 - 70, B 60 - 80
    assert got["BWT"] == pytest.approx(((50 - 70) + (60 - 80)) / 2)
    # a scene that improved later forgets negatively; BWT positive
    up = SRMatrix.from_rows(matrix_rows({(1, "A"): 40.0, (2, "A"): 45.0, (2, "B"): 60.0}), ("A", "B"))
    assert run_metrics(up) == {"Final SR": pytest.approx(52.5), "Forgetting": pytest.approx(-5.0), "BWT": pytest.approx(5.0)}
    assert m.missing == ()


def test_the_train_summary_and_the_report_compute_one_forgetting() -> None:
    from training.results import forgetting

    def rows(R: dict[tuple[int, str], float | None], scenes: str) -> list[dict[str, Any]]:
        return [{**r, "stage_scene": scenes[int(r["stage"]) - 1]} for r in matrix_rows(R)]

    improved = {(1, "A"): 40.0, (2, "A"): 45.0, (2, "B"): 60.0}
    assert forgetting(rows(improved, "AB")) == pytest.approx(-5.0)  # best before the last stage, so it can be negative
    assert forgetting(rows(R3, "ABC")) == pytest.approx(run_metrics(SRMatrix.from_rows(matrix_rows(R3), ("A", "B", "C")))["Forgetting"])


def test_missing_sr_is_skipped_never_zero() -> None:
    for hole in (None, NAN):
        R = dict(R3)
        R[1, "A"] = hole  # A's own-stage SR is unknown
        m = SRMatrix.from_rows(matrix_rows(R), ("A", "B", "C"))
        got = run_metrics(m)
        assert m.missing == ((1, "A"),)
        assert got["Forgetting"] == pytest.approx(((40 - 50) + (80 - 60)) / 2)  # A's best before the end is now 40
        assert got["BWT"] == pytest.approx(60 - 80)  # only B has R[j, j]
        assert got["Final SR"] == pytest.approx((50 + 60 + 90) / 3)
    R = {k: v for k, v in R3.items() if k != (3, "B")}  # the row is absent altogether
    m = SRMatrix.from_rows(matrix_rows(R), ("A", "B", "C"))
    assert m.missing == ((3, "B"),)
    assert run_metrics(m) == {"Final SR": pytest.approx(70.0), "Forgetting": pytest.approx(20.0), "BWT": pytest.approx(-20.0)}


def test_relative_to_joint_per_scene() -> None:
    m = SRMatrix.from_rows(matrix_rows(R3), ("A", "B", "C"))
    joint = SRMatrix.from_rows(matrix_rows({**R3, (3, "A"): 62.5, (3, "B"): 0.0, (3, "C"): 90.0}), ("A", "B", "C"))
    assert m.relative_to(joint) == {"A": pytest.approx(80.0), "C": pytest.approx(100.0)}  # B: joint's SR is 0


# ---- the report ---------------------------------------------------------------------------

SCENES = ("A", "B", "C")
SEEDS = tuple(range(6))
# SR after stage t on scene j, before the per-seed offsets
BASE = {
    "joint": {(1, "A"): 60.0, (2, "A"): 61.0, (2, "B"): 62.0, (3, "A"): 62.0, (3, "B"): 63.0, (3, "C"): 64.0},
    "none": {(1, "A"): 66.0, (2, "A"): 30.0, (2, "B"): 70.0, (3, "A"): 20.0, (3, "B"): 30.0, (3, "C"): 70.0},
    "euc": {(1, "A"): 66.0, (2, "A"): 50.0, (2, "B"): 66.0, (3, "A"): 45.0, (3, "B"): 52.0, (3, "C"): 66.0},
    "hyp": {(1, "A"): 66.0, (2, "A"): 56.0, (2, "B"): 66.0, (3, "A"): 52.0, (3, "B"): 58.0, (3, "C"): 66.0},
    "tiny-er": {(1, "A"): 66.0, (2, "A"): 56.0, (2, "B"): 66.0, (3, "A"): 52.0, (3, "B"): 58.0, (3, "C"): 66.0},
}
# per seed: an offset on stage 1 and one on the later stages
STAGE1 = {"hyp": [0, 0.2, -0.2, 0.1, -0.1, 0], "euc": [0.1, 0, 0, -0.1, 0.1, -0.2]}
LATER = {"hyp": [0, 1, -1, 0.5, -0.5, 0], "euc": [0.5, -0.5, 1, -1, 0, 0.3], "none": [1, -1, 0, 0, 1, -1], "tiny-er": [8, -8, 6, -6, 7, -6]}
HOLE = ("hyp", 5, (2, "A"))  # this run's evaluation has no SR (NaN in results.parquet)


def sr(method: str, seed: int, stage: int, scene: str) -> float:
    if (method, seed, (stage, scene)) == HOLE:
        return NAN
    offset = (STAGE1 if stage == 1 else LATER).get(method, [0.0] * 6)[seed]
    return BASE[method][stage, scene] + offset


def expected(method: str, seed: int) -> dict[str, float]:
    """Drop, final SR, Forgetting, BWT of one run, by the definitions (NaN cells skipped)."""
    R = {k: sr(method, seed, *k) for k in BASE[method]}
    ok = {k: v for k, v in R.items() if not math.isnan(v)}
    seen = lambda t: np.mean([v for (s, _), v in ok.items() if s == t])  # noqa: E731
    final = [ok[3, j] for j in SCENES]
    forget = [max(ok[t, j] for t in range(1, 3) if (t, j) in ok) - ok[3, j] for j in SCENES[:2]]
    bwt = [ok[3, j] - ok[i, j] for i, j in enumerate(SCENES[:2], start=1) if (i, j) in ok]
    relative = np.mean([100 * ok[3, j] / sr("joint", seed, 3, j) for j in SCENES])
    return {"Drop": seen(1) - seen(3), "Final SR": np.mean(final), "Forgetting": np.mean(forget), "BWT": np.mean(bwt), "SR / joint's": relative}


def write_run(
    root: Path, method: str, seed: int, memory: dict[int, dict[str, Any]] | None = None,
    method_config: dict[str, Any] | None = None, sr_of: Any = None,
    n_cases: Any = lambda t, j: 96, scenes: tuple[str, ...] = SCENES, train: dict[str, Any] | None = None,
) -> Path:
    """One run's results; ``memory``: stage -> its memory columns (memory_size, memory_capacity, ...);
    ``sr_of(stage, scene)``: the SR matrix (default: this file's ``sr``); ``n_cases(stage, scene)``:
    the test cases of each evaluation."""
    from training.results import ResultsTable
    from training.run_dir import RunDir, RunSpec, write_json_atomic

    spec = RunSpec(
        method=method, scenes=scenes, preset="cpu", seed=seed, policy={"lr": 0.003}, train=train or {"eval_cases": 96},
        method_config=method_config or {}, inputs={s: ["0" * 64] for s in scenes},
    )  # fmt: skip
    value = sr_of or (lambda t, j: sr(method, seed, t, j))
    run = RunDir(root / spec.run_id)
    run.checkpoints.mkdir(parents=True)
    write_json_atomic(run.spec_path, {"run_id": spec.run_id, "spec": spec.to_dict()})
    results = ResultsTable(run.results_parquet, run.results_json)
    for t in range(1, len(scenes) + 1):
        results.add_stage(
            [
                {
                    "run_id": spec.run_id, "method": method, "seed": seed, "stage": t, "stage_scene": scenes[t - 1],
                    "eval_scene": j, "sr": value(t, j), "n_cases": n_cases(t, j), "gc_waypoint_cos": 0.9,
                    "gc_action_mse": 1.0, "train_loss": 0.1, "stage_seconds": 1.0, "stage_steps": 10, "eval_seconds": 0.1,
                    **(memory or {}).get(t, {}),
                }
                for j in scenes[:t]
            ]
        )  # fmt: skip
    return run.path


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, int], Path]:
    root = tmp_path_factory.mktemp("paired") / "runs"
    return {(m, s): write_run(root, m, s) for m in BASE for s in SEEDS}


def study_of(runs: dict[tuple[str, int], Path], methods: tuple[str, ...], seeds: tuple[int, ...] = SEEDS) -> Any:
    from reporting.collect import load_study

    return load_study([runs[m, s] for m in methods for s in seeds])


def reference(a: str, b: str, metric: str) -> tuple[float, tuple[float, float], float]:
    """Mean paired difference a - b, its bootstrap CI and sign-test p, from this file's own numbers."""
    d = np.array([expected(a, s)[metric] - expected(b, s)[metric] for s in SEEDS])
    return float(d.mean()), reference_bootstrap(d), binom_two_sided(int(np.count_nonzero(d)), int(np.sum(d > 0)))


def test_bold_only_where_the_best_is_separated(runs: dict[tuple[str, int], Path]) -> None:
    from reporting.tables import table_forgetting, table_one

    study = study_of(runs, ("joint", "none", "euc", "hyp"))
    t1 = table_one(study)
    keys = [r.group.key for r in t1.rows]
    drop = t1.column_index("Drop")
    # Drop: hyp best, euc runner-up, every paired difference about -4.3: bold
    sep = t1.separation[drop]
    assert (keys[sep.best], keys[sep.runner_up]) == ("hyp", "euc")
    diff, ci, p = reference("hyp", "euc", "Drop")
    assert sep.comparison.diff == pytest.approx(diff) and sep.comparison.ci == pytest.approx(ci) and sep.comparison.p == pytest.approx(p)
    assert ci[1] < 0 and t1.is_best(keys.index("hyp"), drop)
    assert sum(t1.is_best(i, drop) for i in range(len(keys))) == 1
    # 1~A: none, euc, hyp within a few tenths of each other on every seed: equivalent, so no bold
    assert t1.separation[0].comparison.words() == "no difference within ±2 points"
    assert not any(t1.is_best(i, 0) for i in range(len(keys)))
    # a fifth method whose Drop swings ±7 around hyp's: best by mean, but inconclusive: Drop loses its bold
    study5 = study_of(runs, ("joint", "none", "euc", "hyp", "tiny-er"))
    t5 = table_one(study5)
    keys5 = [r.group.key for r in t5.rows]
    sep5 = t5.separation[drop]
    assert (keys5[sep5.best], keys5[sep5.runner_up]) == ("tiny-er", "hyp")
    diff, ci, _ = reference("tiny-er", "hyp", "Drop")
    assert sep5.comparison.ci == pytest.approx(ci) and ci[0] < 0 < ci[1]
    assert sep5.comparison.decision == "inconclusive"
    assert not any(t5.is_best(i, drop) for i in range(len(keys5)))
    # the forgetting table follows the same rule
    tf = table_forgetting(study)
    f = tf.column_index("Forgetting")
    assert [r.group.key for r in tf.rows][tf.separation[f].best] == "hyp" and tf.separation[f].comparison.separated


def _md_table(text: str, heading: str) -> list[list[str]]:
    section = text.split(heading, 1)[1]
    rows = []
    for ln in section.splitlines()[1:]:
        if rows and not ln.startswith("|"):
            break
        if ln.startswith("|") and not set(ln) <= set("|:- "):
            rows.append([c.strip().replace("\\~", "~") for c in ln.strip().strip("|").split("|")])
    return rows


@pytest.fixture(scope="module")
def report(runs: dict[tuple[str, int], Path], tmp_path_factory: pytest.TempPathFactory) -> str:
    from reporting import write_report

    out = tmp_path_factory.mktemp("paired-report")
    return write_report([runs[m, s] for m in ("joint", "none", "euc", "hyp", "tiny-er") for s in SEEDS], out).read_text()


def test_paired_table_numbers_and_decisions(report: str) -> None:
    rows = _md_table(report, "## Paired comparisons")
    header, body = rows[0], rows[1:]
    assert header == ["Other method", "id", "Metric", "n", "hyp − other", "95% CI", "sign test p", "Decision"]
    got = {(r[1].strip("`"), r[2].split(" (")[0]): r for r in body}
    assert {k[0] for k in got} == {"joint", "none", "euc", "tiny-er"}
    for other in ("joint", "none", "euc", "tiny-er"):
        metrics = (("Drop", False), ("Final SR", True), ("Forgetting", False), ("BWT", True), ("SR / joint's", True))
        for metric, up in metrics if other != "joint" else metrics[:-1]:
            diff, (lo, hi), p = reference("hyp", other, metric)
            row = got[other, metric]
            assert row[3] == "6"
            assert row[4] == f"{diff:+.1f}" and row[5] == f"[{lo:+.1f}, {hi:+.1f}]", (other, metric)
            assert row[6] == f"{p:.3g}"
            want = ("better" if (lo > 0) == up else "worse") if lo > 0 or hi < 0 else ("no difference within ±2 points" if -2 <= lo and hi <= 2 else "inconclusive")
            assert row[7] == want, (other, metric)
    assert got["euc", "Drop"][7] == "better" and got["tiny-er", "Drop"][7] == "inconclusive" and got["joint", "Drop"][7] == "worse"


def test_methods_trained_with_other_settings_are_neither_bold_nor_decided(tmp_path: Path) -> None:
    """hyp's Drop is separated from euc's (the bold test above) when both train alike; trained 12 epochs a scene
    against euc's default, the same numbers measure the epochs as much as the method."""
    from reporting import write_report
    from reporting.collect import load_study
    from reporting.tables import table_one

    root = tmp_path / "runs"
    paths = [
        write_run(root, m, s, train={"eval_cases": 96, "epochs_per_scene": 12} if m == "hyp" else None)
        for m in ("joint", "none", "euc", "hyp") for s in SEEDS
    ]  # fmt: skip
    t1 = table_one(load_study(paths))
    drop = t1.column_index("Drop")
    sep = t1.separation[drop]
    assert [r.group.key for r in t1.rows][sep.best] == "hyp" and not sep.bold
    assert sep.comparison.words() == "not decided (trained with other `train.epochs_per_scene`)"
    assert sep.comparison.diff == pytest.approx(reference("hyp", "euc", "Drop")[0])  # the numbers stay
    md = write_report(paths, tmp_path / "out").read_text()
    paired = _md_table(md, "## Paired comparisons")
    assert len(paired) > 1 and all(r[-1] == "not decided (trained with other `train.epochs_per_scene`)" for r in paired[1:]), paired
    summary = md.split("## Summary", 1)[1].split("\n## ", 1)[0]
    assert "better than" not in summary and "worse than" not in summary, summary
    for heading in ("## Table I analog", "## Forgetting metrics"):
        hyp = next(r for r in _md_table(md, heading) if r[1] == "`hyp`")
        assert not any("**" in c for c in hyp), hyp
    assert "Drop (`hyp` against `euc`: not decided (trained with other `train.epochs_per_scene`))" in md


def test_report_marks_the_run_without_an_sr_and_notes_the_bold_rule(report: str) -> None:
    rows = _md_table(report, "## Forgetting metrics")
    hyp = next(r for r in rows if r[1] == "`hyp`")
    # only Forgetting reads R[2, A]; Drop, final SR and BWT (R[1, A], R[3, A]) do not
    assert [c.endswith("†") for c in hyp[3:7]] == [False, False, True, False]
    relative = _md_table(report, "percentage of the joint run's")
    assert relative[0][-4:] == ["A", "B", "C", "mean"] and not any(c.endswith("†") for r in relative for c in r)
    mean_forget = np.mean([expected("hyp", s)["Forgetting"] for s in SEEDS])
    std_forget = np.std([expected("hyp", s)["Forgetting"] for s in SEEDS], ddof=1)
    assert re.sub(r"[*†]", "", hyp[5]).strip() == f"{mean_forget:.1f} ± {std_forget:.1f}"
    section = report.split("## Forgetting metrics", 1)[1].split("## Paired comparisons", 1)[0]
    assert "stage 2 on A" in section and "never counted as 0" in section
    table_one = report.split("## Table I analog", 1)[1].split("## Forgetting metrics", 1)[0]
    assert "1~A (`none` against `tiny-er`: +0.0 [95% CI +0.0, +0.0], no difference within ±2 points)" in table_one.replace("\\~", "~")
    assert "Drop (`tiny-er` against `hyp`" in table_one and "inconclusive" in table_one
    assert "binomial std of up to 5.1 points with 96 test cases" in report


def test_summary_speaks_only_in_decisions(report: str, runs: dict[tuple[str, int], Path]) -> None:
    from reporting.summary import summary_paragraph
    from reporting.tables import table_forgetting, table_one

    para = report.split("## Summary", 1)[1].strip().split("\n\n")[0]
    assert "Best mean Drop: TinyER (`tiny-er`)" in para and ": inconclusive." in para
    diff, (lo, hi), _ = reference("hyp", "none", "Drop")
    assert f"better than NoMaD-CL (`none`) ({diff:+.1f} [95% CI {lo:+.1f}, {hi:+.1f}])" in para
    assert "training without replay forgets more than joint retraining" in para
    # no bare gap: 3 best-vs-runner-up, 3 x 3 hyp-vs-other, 1 none-vs-joint differences, each with its CI;
    # with the means (m ± s) and the differences with their CI taken out, no signed number is left
    rest = re.sub(r"-?\d+\.\d ± \d+\.\d", "<mean>", para)
    rest, n_diffs = re.subn(r"[+-]\d+\.\d \[95% CI [+-]\d+\.\d, [+-]\d+\.\d\]", "<diff>", rest)
    assert n_diffs == 3 + 3 * 3 + 1 and not re.search(r"[+-]\d", rest), rest
    # one seed: nothing can be decided, and no difference is quoted
    s1 = study_of(runs, ("joint", "none", "euc", "hyp"), seeds=(0,))
    one = summary_paragraph(s1, table_one(s1), table_forgetting(s1))
    assert "cannot be decided" in one and "95% CI" not in one and "is better" not in one


def test_per_scene_sr_relative_to_joint_in_the_report(report: str) -> None:
    """Each cell: mean ± std over seeds of 100 * final SR / joint's final SR on that scene, same seed."""
    rows = _md_table(report, "Final SR on each scene as a percentage")
    assert rows[0] == ["Method", "id", "n", *SCENES, "mean"]
    got = {r[1].strip("`"): r for r in rows[1:]}
    assert set(got) == {"none", "euc", "hyp", "tiny-er"}  # joint is the reference, not a row
    for method, row in got.items():
        per_seed = np.array([[100 * sr(method, s, 3, j) / sr("joint", s, 3, j) for j in SCENES] for s in SEEDS])
        cells = [*per_seed.T, per_seed.mean(axis=1)]
        for cell, values in zip(row[3:], cells):
            assert cell == f"{values.mean():.1f} ± {values.std(ddof=1):.1f}", (method, row)
    # scene C: every method ends above joint there (it was just trained), which the ratio shows as > 100
    assert all(float(r[5].split(" ")[0]) > 100 for r in got.values())


def test_occupancy_table_flags_a_memory_below_its_budget(tmp_path: Path) -> None:
    """tiny-er at min(offered, 50) on every stage; euc one item short after stage 3 on seed 1."""
    from reporting import write_report

    def memory(held3: int) -> dict[int, dict[str, Any]]:
        offered = {1: 30, 2: 60, 3: 90}
        held = {1: 30, 2: 50, 3: held3}
        return {t: {"memory_size": held[t], "memory_capacity": 50, "memory_offered": offered[t], "memory_clusters": [held[t] - 20, 20] if t > 1 else [30]} for t in offered}

    root = tmp_path / "runs"
    paths = [write_run(root, "joint", s) for s in (0, 1)]
    paths += [write_run(root, "tiny-er", s, memory(50)) for s in (0, 1)]
    paths += [write_run(root, "euc", 0, memory(50)), write_run(root, "euc", 1, memory(49))]
    md = write_report(paths, tmp_path / "out").read_text()
    rows = _md_table(md, "## Replay memory occupancy")
    assert rows[0][:6] == ["Method", "id", "n", "1~A", "1~B", "1~C"]
    got = {r[1].strip("`"): r for r in rows[1:]}
    assert set(got) == {"tiny-er", "euc"}  # joint keeps no memory
    assert got["tiny-er"][3:7] == ["30/50", "50/50", "50/50", "30, 20"]
    assert got["euc"][3:5] == ["30/50", "50/50"]
    assert got["euc"][5] == "49–50/50 (below min(offered, capacity) = 50–50)"
    assert "Not at the full budget on every stage and seed (or not recorded): `euc`" in md


def test_capacity_sweep_table_and_figure(tmp_path: Path) -> None:
    """Forgetting by memory size: mean over seeds and the 95 % t interval, from hand-made SR matrices."""
    from reporting import write_report

    # forgetting of a run = mean over A, B of (best - final): final SR on A and B is 60 - f, best 60
    def matrix(f: float) -> Any:
        return lambda t, j: 60.0 if t < 3 or j == "C" else 60.0 - f

    forgetting = {
        ("tiny-er", 64): [20.0, 24.0, 22.0], ("tiny-er", 1280): [10.0, 12.0, 14.0], ("euc", 1280): [9.0, 10.0, 11.0],
        ("hyp", 64): [12.0, 13.0, 14.0], ("hyp", 1280): [8.0, 8.0, 8.0],
    }  # fmt: skip
    root = tmp_path / "runs"
    main, sweep = [write_run(root, "joint", s) for s in range(3)], []
    for (method, cap), values in forgetting.items():
        for seed, f in enumerate(values):
            path = write_run(root, method, seed, method_config={"memory_size": cap, "replay_ratio": 0.5}, sr_of=matrix(f))
            (main if cap == 1280 else sweep).append(path)
    md = write_report(main, tmp_path / "out", sweep_runs=sweep).read_text()
    rows = _md_table(md, "## Capacity sweep")
    assert rows[0] == ["Method", "id", "64", "1280"]
    got = {r[1].strip("`"): r for r in rows[1:4]}
    # tiny-er at 64: mean 22, s = 2, t(0.975, 2) = 4.303: 22 +- 4.303 * 2 / sqrt(3) = 22 +- 4.97
    assert got["tiny-er"][2] == "22.0 [17.0, 27.0]"
    assert got["tiny-er"][3] == "12.0 [7.0, 17.0]"
    assert got["hyp"][2] == "13.0 [10.5, 15.5]" and got["hyp"][3] == "8.0 [8.0, 8.0]"
    # euc was not swept: its one point, dashes elsewhere, and the report says why
    assert got["euc"][2:] == ["–", "10.0 [7.5, 12.5]"]
    assert "`euc` has a point at one size only: not swept" in md
    # paired by seed, hyp - tiny-er: at 64 d = (-8, -11, -8), mean -9, s = sqrt(3): -9 +- 4.303 (apart, bold);
    # at 1280 d = (-2, -4, -6), mean -4, s = 2: -4 +- 4.97 (not apart); hyp - euc at 1280: d = (-1, -2, -3): -2 +- 2.48
    diff = {r[1].strip("`"): r[2:] for r in _md_table(md, "Forgetting (negative")[1:]}
    assert diff == {"tiny-er": ["**-9.0 [-13.3, -4.7]**", "-4.0 [-9.0, +1.0]"], "euc": ["–", "-2.0 [-4.5, +0.5]"]}
    assert "The paired t interval excludes 0 at: `tiny-er` at 64 (less forgetting for `hyp`)." in md
    assert (tmp_path / "out" / "figures" / "capacity.png").stat().st_size > 1000
    # the sweep runs at 64 items enter no other table: Table I has one tiny-er row and one hyp row
    t1 = _md_table(md, "## Table I analog")
    assert all([r[1] for r in t1[1:]].count(f"`{m}`") == 1 for m in ("tiny-er", "hyp", "euc"))


def test_capacity_sweep_refuses_two_settings_at_one_size_and_seed_and_takes_a_run_given_twice_once(
    tmp_path: Path,
) -> None:
    """A second run of one method, size and seed is another setting, not a replicate: picking either would be silent."""
    from reporting import write_report
    from reporting.errors import ReportError

    root = tmp_path / "runs"
    main = [write_run(root, "joint", s) for s in range(2)]
    sweep = [write_run(root, "tiny-er", s, method_config={"memory_size": 64, "replay_ratio": 0.5}) for s in range(2)]
    # the same runs passed twice (a study folder and the sweep's runs overlap) are one point of 2 seeds
    md = write_report(main + sweep, tmp_path / "out", sweep_runs=sweep).read_text()
    rows = {r[1].strip("`"): r for r in _md_table(md, "## Capacity sweep")[1:]}
    assert rows["tiny-er"][2].count("[") == 1, "two seeds give an interval"
    other = write_run(root, "tiny-er", 1, method_config={"memory_size": 64, "replay_ratio": 0.25})
    with pytest.raises(ReportError) as err:
        write_report(main, tmp_path / "out2", sweep_runs=[*sweep, other])
    text = str(err.value)
    assert "memory_size 64 and seed 1" in text and str(other) in text and str(sweep[1]) in text
    assert "replay_ratio=0.5" in text and "replay_ratio=0.25" in text


def test_table_one_marks_the_sr_and_drop_cells_computed_without_an_evaluation(tmp_path: Path) -> None:
    """hyp seed 1 has no SR on B after stage 3: SR(1~C) and Drop (and the Drop beside Forgetting) get †, 1~A and 1~B do not."""
    from reporting import write_report
    from reporting.tables import table_forgetting, table_one

    hole = (3, "B")
    root = tmp_path / "runs"
    runs = {(m, s): write_run(root, m, s) for m in ("none", "euc", "hyp") for s in (0, 1) if (m, s) != ("hyp", 1)}
    runs["hyp", 1] = write_run(root, "hyp", 1, sr_of=lambda t, j: None if (t, j) == hole else sr("hyp", 1, t, j))
    study = study_of(runs, ("none", "euc", "hyp"), (0, 1))
    t1 = table_one(study)
    hyp = t1.row_of("hyp")
    assert hyp is not None and [hyp.is_partial(j) for j in range(len(t1.columns))] == [False, False, True, True]
    assert not any(r.is_partial(j) for r in t1.rows if r is not hyp for j in range(len(t1.columns)))
    # the Drop of seed 1 is SR(1~A) minus the mean of the two SRs that exist after stage 3: skipped, never 0
    after3 = np.mean([sr("hyp", 1, 3, "A"), sr("hyp", 1, 3, "C")])
    assert hyp.values[t1.column_index("Drop")][1] == pytest.approx(sr("hyp", 1, 1, "A") - after3)
    tf = table_forgetting(study)
    tf_hyp = tf.row_of("hyp")
    assert tf_hyp is not None and tf_hyp.is_partial(tf.column_index("Drop"))
    md = write_report(list(runs.values()), tmp_path / "out").read_text()
    rows = _md_table(md, "## Table I analog")
    assert rows[0][3:7] == ["1~A", "1~B", "1~C", "Drop ↓"]
    cells = next(r for r in rows if r[1] == "`hyp`")[3:7]
    assert [c.strip("*").endswith("†") for c in cells] == [False, False, True, True]
    table_one_text = md.split("## Table I analog", 1)[1].split("## Forgetting metrics", 1)[0]
    assert "†: averaged without an evaluation that has no SR" in table_one_text
    assert "stage 3 on B" in md.split("## Forgetting metrics", 1)[1]


def test_the_paired_section_warns_where_the_sign_test_cannot_reach_five_percent(
    runs: dict[tuple[str, int], Path], report: str, tmp_path: Path
) -> None:
    """5 pairs: the smallest two-sided sign-test p is 2 / 2^5 = 0.0625, and the report says so; with 6 (0.031) it does not."""
    from reporting import write_report

    five = write_report([runs[m, s] for m in ("none", "hyp") for s in SEEDS[:5]], tmp_path / "five").read_text()
    paired = five.split("## Paired comparisons", 1)[1].split("\n## ", 1)[0]
    assert "Caution: with 5 pairs the exact sign test cannot go below p = 0.0625" in paired
    assert "Caution: with" not in report.split("## Paired comparisons", 1)[1].split("\n## ", 1)[0]


def test_methods_without_every_seed_are_named_beside_their_means(runs: dict[tuple[str, int], Path], report: str, tmp_path: Path) -> None:
    """A row averaged over fewer seeds than the others differs in more than the method: Table I and the summary say which seeds it lacks."""
    from reporting import write_report

    given = {"hyp": SEEDS, "euc": SEEDS[:3], "none": SEEDS[-1:]}
    md = write_report([runs[m, s] for m, seeds in given.items() for s in seeds], tmp_path / "gaps").read_text()
    lacking = {m: [s for s in SEEDS if s not in seeds] for m, seeds in given.items() if len(seeds) < len(SEEDS)}
    expected = "; ".join(f"`{m}` lacks seeds {', '.join(map(str, lacking[m]))}" for m in ("none", "euc"))  # the report's row order
    caution = f"Caution: not every method has a complete run of every seed ({', '.join(map(str, SEEDS))}): {expected}."
    summary = md.split("## Summary", 1)[1].split("\n## ", 1)[0]
    table_one_text = md.split("## Table I analog", 1)[1].split("## Forgetting metrics", 1)[0]
    assert caution in summary and caution in table_one_text
    rows = _md_table(md, "## Table I analog")
    assert {r[1].strip("`"): int(r[2]) for r in rows if r[1].strip("`") in given} == {m: len(s) for m, s in given.items()}  # n per row
    assert "Caution: not every method" not in report  # every method of the shared report has all six seeds


def test_a_cell_over_fewer_seeds_than_its_row_says_so_and_ties_lower_the_sign_tests_floor(tmp_path: Path) -> None:
    """A seed whose first evaluation had no test case has no Drop: the row said n = 6 over a mean of 5 seeds.

    And a tie (a zero difference) leaves the sign test 5 signs of 6 pairs, whose floor 0.0625 the caution now names.
    """
    from reporting import write_report
    from reporting.collect import load_study
    from reporting.report import _few_pairs_caution
    from reporting.tables import table_one

    scenes = ("A", "B")
    root = tmp_path / "runs"
    for method, off in (("joint", 0), ("none", -20), ("hyp", -5), ("euc", -8)):
        for s in range(6):
            def sr_of(t: int, j: str, off: int = off, s: int = s) -> float:
                return 80.0 + (off + s if (t, j) == (2, "A") else 0)

            cases = (lambda t, j: 0 if (t, j) == (1, "A") else 96) if (method, s) == ("hyp", 0) else (lambda t, j: 96)
            write_run(root, method, s, sr_of=sr_of, scenes=scenes, n_cases=cases)
    t1 = table_one(load_study([root]))
    hyp = next(r for r in t1.rows if r.group.key == "hyp")
    drop = t1.column_index("Drop")
    assert hyp.n_seeds == 6 and hyp.cells[drop].n == 5
    md = write_report([root], tmp_path / "report", figure_formats=("png",)).read_text()
    row = next(line for line in md.splitlines() if line.startswith("| ") and "`hyp`" in line and "| 6 |" in line)
    assert "(n=5)" in row and "(n=K) after a cell" in md
    assert "(n=" not in next(line for line in md.splitlines() if line.startswith("| ") and "`euc`" in line and "| 6 |" in line)

    words = _few_pairs_caution(6, 5)
    assert "1 of them tied" in words and "p = 0.0625" in words
    assert _few_pairs_caution(6).count("sign test") == 0 and "6.5 %" in _few_pairs_caution(6)  # 6 signs: p can reach 0.031
    assert _few_pairs_caution(10) == ""


def test_the_margin_of_sr_relative_to_joints_is_named_in_its_own_unit() -> None:
    seeds = range(6)
    base = {s: 90.0 for s in seeds}
    close = {s: 90.0 + [0.3, -0.2, 0.1, -0.4, 0.2, 0.0][s] for s in seeds}
    assert compare(close, base, True, unit="% of joint's").words() == "no difference within ±2 % of joint's"
    assert compare(close, base, True).words() == "no difference within ±2 points"


def test_a_scene_where_joint_scores_0_is_left_out_of_the_relative_mean_and_the_cell_says_so(tmp_path: Path) -> None:
    """SR relative to joint's has no value where joint's final SR is 0: the mean over scenes is then over fewer, marked †."""
    from reporting import write_report

    def joint_sr(seed: int) -> Any:
        return lambda t, j: 0.0 if (seed, t, j) == (1, 3, "B") else sr("joint", seed, t, j)

    root = tmp_path / "runs"
    seeds = range(3)
    paths = [write_run(root, "joint", s, sr_of=joint_sr(s)) for s in seeds] + [write_run(root, "hyp", s) for s in seeds]
    md = write_report(paths, tmp_path / "report").read_text()
    rows = _md_table(md, "Final SR on each scene as a percentage")
    row = next(r for r in rows[1:] if r[1] == "`hyp`")
    per_seed = [[100 * sr("hyp", s, 3, j) / joint_sr(s)(3, j) for j in SCENES if joint_sr(s)(3, j)] for s in seeds]
    assert [len(v) for v in per_seed] == [3, 2, 3]
    means = np.array([np.mean(v) for v in per_seed])
    assert row[-1] == f"{means.mean():.1f} ± {means.std(ddof=1):.1f} †", row
    assert "†" not in row[3] and "(n=2)" in row[4]  # scene B's own cell: one seed fewer, counted as such
    note = md.split("joint's final SR is 0 on these scenes", 1)[1].split("\n\n", 2)[1]
    assert note.strip() == f"- `{paths[1].name}` (seed 1): scene B"  # paths[1]: joint, seed 1


def test_the_summary_carries_the_marks_of_the_numbers_it_quotes(tmp_path: Path) -> None:
    """A final SR computed without a scene (no test cases there) is † in the table; the summary quoted it bare."""
    from reporting.collect import load_study
    from reporting.summary import summary_paragraph
    from reporting.tables import PARTIAL, cell_text, table_forgetting, table_one

    root = tmp_path / "runs"

    def hyp_sr(seed: int) -> Any:
        return lambda t, j: NAN if (seed, t, j) == (0, 3, "A") else sr("hyp", seed, t, j)

    paths = [write_run(root, m, s) for m in ("joint", "none") for s in SEEDS] + [write_run(root, "hyp", s, sr_of=hyp_sr(s)) for s in SEEDS]
    study = load_study(paths)
    t1, tf = table_one(study), table_forgetting(study)
    para = summary_paragraph(study, t1, tf)
    final = tf.column_index("Final SR")
    hyp = next(i for i, r in enumerate(tf.rows) if r.group.key == "hyp")
    quoted = cell_text(tf, hyp, final)
    assert quoted.endswith(PARTIAL) and f"({quoted})" in para, para  # as the table prints it
    assert f"{PARTIAL}: computed without an evaluation that has no SR" in para


def test_a_sweep_point_over_fewer_seeds_says_which_run_is_missing_and_a_partial_one_is_marked(tmp_path: Path) -> None:
    """An unfinished sweep run vanished from its point, and a value computed without a scene was shown bare."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from reporting import write_report

    def matrix(f: float, hole: bool = False) -> Any:
        return lambda t, j: NAN if hole and (t, j) == (2, "A") else (60.0 if t < 3 or j == "C" else 60.0 - f)

    root = tmp_path / "runs"
    main = [write_run(root, "joint", s) for s in range(3)]
    main += [write_run(root, "hyp", s, method_config={"memory_size": 1280}, sr_of=matrix(8.0)) for s in range(3)]
    sweep = [write_run(root, "hyp", s, method_config={"memory_size": 64}, sr_of=matrix(12.0 + s, hole=s == 1)) for s in range(3)]
    unfinished = sweep[2]
    results = pq.read_table(unfinished / "results.parquet").to_pylist()
    pq.write_table(pa.Table.from_pylist([r for r in results if r["stage"] < 3], schema=pq.read_schema(unfinished / "results.parquet")), unfinished / "results.parquet")
    md = write_report(main, tmp_path / "out", sweep_runs=sweep).read_text()
    rows = _md_table(md, "## Capacity sweep")
    (hyp,) = [r for r in rows[1:3] if r[1] == "`hyp`"]
    assert hyp[2].endswith(" † (n=2)") and "(n=" not in hyp[3], hyp  # seeds 0 and 1 at 64; seed 1 lacks (2, A)
    assert "Left out of the sweep (1 run)" in md and f"`{unfinished.name}` (hyp, memory_size 64, seed 2): 2 of 3 stages done" in md


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"scenes": ["C", "B", "A"]}, "scene order C,B,A"),
        ({"train": {"eval_cases": 96, "epochs_per_scene": 50}}, "train.epochs_per_scene"),
        ({"method_config": {"memory_size": 64, "replay_ratio": 0.25}}, "method.replay_ratio"),
        ({"inputs": {s: ["f" * 64] for s in SCENES}}, "different recordings"),
    ],
)
def test_capacity_sweep_runs_differ_from_the_study_in_memory_size_only(tmp_path: Path, change: dict[str, Any], named: str) -> None:
    """Sweep runs of hyp trained in another scene order, for other epochs, with another replay ratio or on other
    recordings were points of "Forgetting against memory size" ("every other setting is the study's"), and their
    paired differences against tiny-er were bold."""
    import json

    from reporting import write_report
    from reporting.errors import ReportError

    def matrix(f: float) -> Any:
        return lambda t, j: 60.0 if t < 3 or j == "C" else 60.0 - f

    root = tmp_path / "runs"
    main, sweep = [write_run(root, "joint", s) for s in range(3)], []
    for method, f in (("hyp", 8.0), ("tiny-er", 12.0)):
        for s in range(3):
            main.append(write_run(root, method, s, method_config={"memory_size": 1280, "replay_ratio": 0.5}, sr_of=matrix(f + s)))
            sweep.append(write_run(root, method, s, method_config={"memory_size": 64, "replay_ratio": 0.5}, sr_of=matrix(2 * f + s)))
    odd = [p for p in sweep if p.name.startswith("hyp-")][1]
    body = json.loads((odd / "run.json").read_text())
    body["spec"].update(change)
    (odd / "run.json").write_text(json.dumps(body))
    if "scenes" in change:  # its results as a run of that order writes them
        import pyarrow as pa
        import pyarrow.parquet as pq

        swap = {"A": "C", "C": "A", "B": "B"}
        table = pq.read_table(odd / "results.parquet")
        rows = [{**r, "stage_scene": swap[r["stage_scene"]], "eval_scene": swap[r["eval_scene"]]} for r in table.to_pylist()]
        pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), odd / "results.parquet")
    with pytest.raises(ReportError, match=named) as info:
        write_report(main, tmp_path / "out", sweep_runs=sweep, figure_formats=("png",))
    assert odd.name in str(info.value)
    assert not (tmp_path / "out" / "REPORT.md").exists()
