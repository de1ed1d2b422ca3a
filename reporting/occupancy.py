"""Replay-memory occupancy per stage, from the results' memory columns (``training.results``).

Equal budgets are part of the comparison: every replay method must hold
min(samples offered, capacity) items after each stage, or a difference
between methods mixes selection with memory size. One entry per replay
method and stage, over the method's seeds: the items held, the budget, the
samples offered, and whether every seed was at its expected occupancy.
"""

from __future__ import annotations

from dataclasses import dataclass

from continual.registry import replay_methods
from reporting.collect import MethodGroup, Study


@dataclass(frozen=True)
class StageOccupancy:
    held: tuple[int, ...]  #: per seed, items held after the stage
    expected: tuple[int, ...]  #: per seed, min(offered, capacity)
    capacity: int

    @property
    def full_budget(self) -> bool:
        return self.held == self.expected

    def text(self) -> str:
        lo, hi = min(self.held), max(self.held)
        held = str(lo) if lo == hi else f"{lo}–{hi}"
        mark = "" if self.full_budget else f" (below min(offered, capacity) = {min(self.expected)}–{max(self.expected)})"
        return f"{held}/{self.capacity}{mark}"


@dataclass(frozen=True)
class GroupOccupancy:
    group: MethodGroup
    stages: list[StageOccupancy | None]  #: None: a stage without the memory columns (runs before they were recorded)
    clusters: list[int] | None  #: items per cluster after the last stage, lowest seed

    @property
    def full_budget(self) -> bool:
        return all(s is not None and s.full_budget for s in self.stages)


def occupancy(study: Study) -> list[GroupOccupancy]:
    """Occupancy of every replay-method group, stage by stage (empty without replay runs)."""
    out = []
    n_stages = len(study.stage_labels)
    for g in study.groups:
        if g.method not in replay_methods():
            continue
        stages: list[StageOccupancy | None] = []
        for t in range(1, n_stages + 1):
            held, expected, caps = [], [], set()
            for run in sorted(g.runs, key=lambda r: r.seed):
                row = next((r for r in run.rows if int(r["stage"]) == t), None)
                if row is None or row.get("memory_capacity") is None or row.get("memory_offered") is None:
                    break
                held.append(int(row["memory_size"]))
                expected.append(min(int(row["memory_offered"]), int(row["memory_capacity"])))
                caps.add(int(row["memory_capacity"]))
            else:
                stages.append(StageOccupancy(tuple(held), tuple(expected), max(caps)) if held else None)
                continue
            stages.append(None)
        first = min(g.runs, key=lambda r: r.seed)
        last = [r for r in first.rows if int(r["stage"]) == n_stages]
        clusters = last[0].get("memory_clusters") if last else None
        out.append(GroupOccupancy(g, stages, list(clusters) if clusters is not None else None))
    return out
