"""Paired comparisons of two methods over seeds: bootstrap CI, exact sign test, and the decision they allow.

Seeds are paired across methods: seed s fixes the initialisation, the sample
order and the evaluation noise of every method, so method a on seed s is
compared with method b on the same seed s, and the unit of evidence is the
per-seed difference d_s = a_s - b_s.

* the mean difference with a 95 % *expanded* percentile bootstrap interval
  (Hesterberg, "What Teachers Should Know About the Bootstrap", The American
  Statistician 2015): resample the n differences with replacement
  ``resamples`` times (seeded, so a report is reproducible) and take the
  percentiles of the resampled means at alpha'/2 and 1 - alpha'/2, where
  alpha'/2 = Phi(-sqrt(n / (n - 1)) t(0.975, n - 1)). The plain percentile
  interval (Efron & Tibshirani's 2.5th and 97.5th percentiles) is too narrow
  for few values: it divides the spread by n instead of n - 1 and uses the
  normal quantile instead of t's. For two equal methods with normal per-seed
  differences it excludes 0 in 15.8 % of draws at 5 seeds, 14.0 % at 6 and
  11.1 % at 8 instead of 5 %; the expanded interval in 8.3 %, 6.5 % and 4.7 %
  (:data:`NULL_EXCLUSION`). Skewed differences raise both (13.7 % at 5 seeds
  for a centred exponential), as they do a t interval's;
* an exact two-sided sign test: under "no difference" each non-zero d_s is
  positive with probability 1/2, so p = min(1, 2 * sum_{i <= min(k, m-k)}
  C(m, i) / 2^m) with m non-zero differences of which k are positive;
* the decision, read off the interval only: "better" or "worse" when it
  excludes 0 (with ", by less than margin points" when it also lies inside
  the margin: separated, but smaller than a difference that counts), "no
  difference within ±margin" when it lies inside [-margin, +margin],
  otherwise "inconclusive"; and "cannot be decided" with fewer than
  ``min_pairs`` paired seeds.

Why ``min_pairs`` = 5 by default: a bootstrap of n <= 4 values is close to
their range (with n = 3 the smallest value is the whole resample with
probability 1/27, far above the expanded tail), so it excludes 0 whenever all
differences share a sign -- which two equal methods do with probability 1/4
at n = 3. From 5 pairs on that chance is 1/16, and it falls by half per pair.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

#: half-width (points) inside which a difference counts as none: a documented choice, not a law
EQUIVALENCE_MARGIN = 2.0
#: the fewest paired seeds a decision is drawn from (see the module docstring)
MIN_PAIRS = 5
RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
LEVEL = 0.95
#: paired seeds -> % of draws in which the interval of two equal methods (normal per-seed differences) excludes 0,
#: measured (4000 draws each, seed 2026; tests/test_report_stats.py checks them); from 8 pairs on it is within about
#: a point of 5 % (4.7, 5.8 and 5.6 % at 8, 9 and 10 pairs; one standard error is 0.34 points)
NULL_EXCLUSION: dict[int, float] = {5: 8.3, 6: 6.5, 7: 6.0}
#: a per-seed difference or CI end closer to 0 than this is 0: float noise, far below any SR or rate resolution
ZERO_TOLERANCE = 1e-9


def _snap(x: float) -> float:
    """``x``, or 0.0 (never -0.0) when it is within :data:`ZERO_TOLERANCE` of 0."""
    return 0.0 if abs(x) < ZERO_TOLERANCE else x


def binomial_std(n_cases: int, p: float = 0.5) -> float:
    """Std (SR points) of one scene's SR over ``n_cases`` test cases at success rate ``p``; largest at 0.5."""
    return 100.0 * math.sqrt(p * (1 - p) / n_cases) if n_cases > 0 else float("nan")


def paired_differences(a: Mapping[int, float | None], b: Mapping[int, float | None]) -> dict[int, float]:
    """Seed -> a_s - b_s over the seeds both have a finite value for (within :data:`ZERO_TOLERANCE` of 0: 0).

    Why snapped to 0: the values are means (of scenes, of episodes) and the same
    numbers summed in another order differ in the last bit (two methods with
    the same final SRs on permuted scenes: 7e-15 apart). Unrounded, five such
    "differences" of one sign give a CI of [+7e-15, +1.4e-14] that excludes 0,
    and the report would call one method better and bold it.
    """
    ok = lambda v: v is not None and math.isfinite(v)  # noqa: E731
    return {
        s: _snap(float(a[s]) - float(b[s]))
        for s in sorted(set(a) & set(b))
        if ok(a[s]) and ok(b[s])  # type: ignore[arg-type]
    }


def bootstrap_ci(diffs: np.ndarray, level: float = LEVEL, resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """Expanded percentile bootstrap interval of the mean of ``diffs`` (Hesterberg 2015; see the module docstring)."""
    if level != LEVEL:
        raise ValueError(f"bootstrap_ci widens by t(0.975, n - 1): it gives {100 * LEVEL:g} % intervals only, not {100 * level:g} %")
    n = len(diffs)
    if n < 2:
        raise ValueError(f"a bootstrap interval needs at least 2 differences, got {n}")
    rng = np.random.default_rng(seed)
    means = diffs[rng.integers(0, n, size=(resamples, n))].mean(axis=1)
    tail = 100.0 * expanded_tail(n)
    lo, hi = np.percentile(means, [tail, 100.0 - tail])
    # a resampled mean that is 0 in exact arithmetic (0.1 + 0.2 - 0.3) is 5e-17 in floats: the CI end that
    # decides must read 0 there, not "excludes 0"
    return _snap(float(lo)), _snap(float(hi))


def expanded_tail(n: int) -> float:
    """alpha'/2 = Phi(-sqrt(n / (n - 1)) t(0.975, n - 1)): the tail each end of the expanded 95 % interval leaves (n >= 2)."""
    z = math.sqrt(n / (n - 1)) * t975(n - 1)
    return 0.5 * math.erfc(z / math.sqrt(2.0))


#: t(0.975, df) for df = 1..30, from standard tables (scipy.stats.t.ppf agrees to 5e-4)
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
         2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
         2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip
_Z975 = 1.959963984540054


def t975(df: int) -> float:
    """t(0.975, df); beyond the table the Cornish-Fisher expansion in 1/df (within 1e-5 from df = 30 on).

    Why not the normal 1.96 beyond the table: at df = 21 it is 5.8 % below t, so an interval of 22 seeds
    would be too narrow (and could exclude 0 where the t interval does not); scipy is no dependency.
    """
    if df < 1:
        raise ValueError("a t interval needs at least 2 values")
    if df <= len(_T975):
        return _T975[df - 1]
    z = _Z975
    terms = (
        (z**3 + z) / 4,
        (5 * z**5 + 16 * z**3 + 3 * z) / 96,
        (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384,
        (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / 92160,
    )
    return z + sum(g / df ** (k + 1) for k, g in enumerate(terms))


def sign_test_p(diffs: np.ndarray) -> float:
    """Exact two-sided sign test (zero differences dropped); 1.0 when none is left.

    ValueError on a NaN or infinite difference: NaN is "nonzero" and not "> 0", so it would count as a negative.
    """
    diffs = np.asarray(diffs, dtype=float)
    if not bool(np.isfinite(diffs).all()):
        raise ValueError(f"sign test needs finite differences, got {diffs.tolist()}; pair with paired_differences, which drops them")
    m, k = int(np.count_nonzero(diffs)), int(np.sum(diffs > 0))
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(min(k, m - k) + 1))
    return min(1.0, 2.0 * tail / 2**m)


@dataclass(frozen=True)
class Comparison:
    """a against b on one metric, paired by seed; ``diff`` = mean of a_s - b_s."""

    seeds: tuple[int, ...]
    diff: float | None
    ci: tuple[float, float] | None
    p: float | None
    decision: str  #: "better", "worse", "equivalent", "inconclusive" or "undecided" (a's view)
    margin: float
    min_pairs: int
    #: paired seeds whose difference is not 0: the sign test's sample (it drops ties)
    nonzero: int = 0
    #: what ``margin`` is counted in
    unit: str = "points"
    #: settings (dotted names) the two methods were trained with differently: the difference measures them as
    #: much as the methods, so nothing is decided (``decision`` "undecided")
    confound: tuple[str, ...] = ()

    @property
    def n(self) -> int:
        return len(self.seeds)

    @property
    def separated(self) -> bool:
        return self.decision in ("better", "worse")

    @property
    def within_margin(self) -> bool:
        """Separated, yet the whole CI inside ±margin: a difference smaller than the one that counts."""
        return self.separated and self.ci is not None and -self.margin <= self.ci[0] and self.ci[1] <= self.margin

    @property
    def size_note(self) -> str:
        """"by less than 2 points" when :attr:`within_margin`, else empty."""
        return f"by less than {self.margin:g} {self.unit}" if self.within_margin else ""

    def words(self) -> str:
        """The decision as the report prints it."""
        if self.within_margin:
            return f"{self.decision}, {self.size_note}"
        if self.decision == "equivalent":
            # margin 0 (a rate, not points): only identical values on every seed get here
            return f"no difference within ±{self.margin:g} {self.unit}" if self.margin else "no difference"
        if self.decision == "undecided":
            if self.confound:
                return f"not decided (trained with other {', '.join(f'`{k}`' for k in self.confound)})"
            if self.n == 0:
                return "cannot be decided (no seed in common)"
            return f"cannot be decided (needs at least {self.min_pairs} paired seeds)"
        return self.decision

    def interval(self, digits: int = 1) -> str:
        """E.g. "-3.6 [95% CI -10.1, 2.9]"; the difference alone when there is no interval."""
        if self.diff is None:
            return "–"
        if self.ci is None:
            return f"{self.diff:+.{digits}f}"
        return f"{self.diff:+.{digits}f} [95% CI {self.ci[0]:+.{digits}f}, {self.ci[1]:+.{digits}f}]"


def compare(
    a: Mapping[int, float | None],
    b: Mapping[int, float | None],
    higher_is_better: bool,
    margin: float = EQUIVALENCE_MARGIN,
    min_pairs: int = MIN_PAIRS,
    unit: str = "points",
) -> Comparison:
    """a against b paired by seed (a and b: seed -> value): the mean difference, its CI, p and the decision.

    ``unit``: what ``margin`` is counted in (SR points; "% of joint's" for SR relative to joint's).
    """
    paired = paired_differences(a, b)
    seeds, d = tuple(paired), np.array(list(paired.values()), dtype=float)
    if len(d) == 0:
        return Comparison(seeds, None, None, None, "undecided", margin, min_pairs, unit=unit)
    if len(d) < 2:
        return Comparison(seeds, _snap(float(d.mean())), None, None, "undecided", margin, min_pairs, int(np.count_nonzero(d)), unit)
    lo, hi = bootstrap_ci(d)
    if len(d) < min_pairs:
        decision = "undecided"
    elif lo > 0 or hi < 0:
        decision = "better" if (lo > 0) == higher_is_better else "worse"
    elif -margin <= lo and hi <= margin:
        decision = "equivalent"
    else:
        decision = "inconclusive"
    return Comparison(seeds, _snap(float(d.mean())), (lo, hi), sign_test_p(d), decision, margin, min_pairs, int(np.count_nonzero(d)), unit)
