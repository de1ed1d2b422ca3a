"""Quality shares of a model-answered entry (captions, triples): counted parts of a counted whole,
a manifest field each, and a warning when a share is above the stage's ``quality_warn_above``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Share:
    part: str  #: counter of the bad cases
    whole: str  #: counter they are a share of
    name: str  #: its field in the manifest's ``info.quality``
    what: str  #: the bad cases in words, for the warning


@dataclass(frozen=True)
class QualityShares:
    stage: str
    shares: tuple[Share, ...]
    fix: str  #: what to do when a share is too high

    def fractions(self, counters: Mapping[str, int]) -> dict[str, float | None]:
        return {s.name: _fraction(counters.get(s.part, 0), counters.get(s.whole, 0)) for s in self.shares}

    def over(self, counters: Mapping[str, int], limit: float) -> list[str]:
        out = []
        for s in self.shares:
            n, d = counters.get(s.part, 0), counters.get(s.whole, 0)
            if d and n / d > limit:
                out.append(f"{n} of {d} ({n / d:.0%}) {s.what}")
        return out

    def record(self, info: dict[str, Any], counters: Mapping[str, int], warn_above: float) -> list[str]:
        """Write ``info["quality"]``; the entry's warnings (none when every share is at most ``warn_above``)."""
        info["quality"] = {**self.fractions(counters), "warn_above": warn_above}
        over = self.over(counters, warn_above)
        return [f"{self.stage}: {', '.join(over)}, more than quality_warn_above = {warn_above:g}; {self.fix}"] if over else []

    def summary(self, reports: Sequence[Mapping[str, Any]]) -> str | None:
        """One line for a scene's entries whose shares are above their limit; None when none is."""
        counters: dict[str, int] = {}
        limits = []
        for r in reports:
            for name, n in r.get("counters", {}).items():
                counters[name] = counters.get(name, 0) + int(n)
            limit = r.get("info", {}).get("quality", {}).get("warn_above")
            if limit is not None:
                limits.append(float(limit))
        if not limits:  # entries made before the counters existed
            return None
        over = self.over(counters, min(limits))
        return f"{', '.join(over)}; {self.fix}" if over else None


def _fraction(part: int, whole: int) -> float | None:
    # a share of nothing is not measured: null in the manifest, never a clean-looking 0.0
    return round(part / whole, 4) if whole else None
