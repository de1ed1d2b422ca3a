"""What `run --dry-run` and `status` print: rich tables for people, JSON for scripts.

Both formats come from one computation (:class:`StatusGrid`, the plan's
nodes), so they never disagree. The JSON keys are documented in the README
("Output for scripts") and kept stable: new keys may be added, existing ones
are not renamed or removed.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from pipeline.errors import HyperdcmError
from pipeline.runner import Plan, Runner

#: the width of a table written to a file or a pipe: wide enough that no cell is cut or wrapped
_UNBOUNDED = 100_000


def stdout_console() -> Console:
    """A console for tables on stdout: the terminal's width on a terminal; into a pipe or a file, as wide as the rows.

    rich draws for 80 columns when stdout is no terminal, and a table that does
    not fit cuts its cells ("data/sim/B/rec_…", "2026-12-24…"): `cache ls > file`
    or `| grep` would lose what the table is for. ``COLUMNS`` still sets a width.
    """
    wide = not sys.stdout.isatty() and not os.environ.get("COLUMNS")
    return Console(width=_UNBOUNDED if wide else None)


console = stdout_console()


def into_pipe() -> bool:
    """stdout is a pipe or a file and ``COLUMNS`` sets no width: a listing is for grep, sort or a file, not a reader."""
    return not sys.stdout.isatty() and not os.environ.get("COLUMNS")


def aligned_columns(header: list[str], rows: list[list[str]], right: frozenset[int] = frozenset()) -> str:
    """``header`` and ``rows`` as whitespace-aligned columns (as ``docker image ls`` prints), cells whole.

    For a listing into a pipe: rich measures every cell of a table (about 1.3 ms a row on this machine, 1.3 s
    for a store of 1000 entries); this is one pass (6 ms for 1000). ``right``: columns aligned right.
    """
    widths = [max([len(header[j]), *(len(r[j]) for r in rows)]) for j in range(len(header))]

    def line(cells: list[str]) -> str:
        return "  ".join(c.rjust(w) if j in right else c.ljust(w) for j, (c, w) in enumerate(zip(cells, widths))).rstrip()

    return "\n".join([line(header), *(line(r) for r in rows)])


def plan_json(plan: Plan, store_location: str) -> dict[str, Any]:
    """``run --dry-run --format json``: every entry of the plan in dependency order."""
    entries = [
        {
            "stage": n.stage,
            "scene": n.unit.scene,
            "recording": n.unit.recording,
            "key": n.key,
            "status": n.status,
            "reason": n.reason,
        }
        for n in plan.nodes
    ]
    misses = len(plan.misses())
    return {"targets": list(plan.targets), "store": store_location, "entries": entries, "hits": len(entries) - misses, "misses": misses}


def print_plan(plan: Plan) -> None:
    table = Table(title="plan (dry run)", show_lines=False)
    for col in ("stage", "scene", "recording", "key", "status", "why"):
        table.add_column(col, overflow="fold")
    for n in plan.nodes:
        status = "[green]HIT[/]" if n.status == "HIT" else "[yellow]MISS[/]"
        # recording names and reasons (config diffs such as "[8, 16] -> [4]") are text, never rich markup
        table.add_row(n.stage, n.unit.scene, escape(n.unit.recording), n.key[:12], status, escape(n.reason))
    console.print(table)
    misses = len(plan.misses())
    console.print(f"{len(plan.nodes) - misses} HIT, {misses} MISS")


def print_plan_lines(plan: Plan, out: Console) -> None:
    """``run -v``: one line per entry before building, cached or why it is built."""
    for n in plan.nodes:
        if n.status == "HIT":
            out.print(f"[dim]cached[/] {escape(n.label)} [dim]{n.key[:12]}[/]")
        else:
            out.print(f"[yellow]build[/]  {escape(n.label)} [dim]{n.key[:12]}[/]: {escape(n.reason)}")


@dataclass
class StatusGrid:
    store: str
    stages: list[str]  #: dependency order
    scenes: list[str]
    #: (stage, scene) -> (entries built, entries the config asks for); planned scenes only
    counts: dict[tuple[str, str], tuple[int, int]] = field(default_factory=dict)
    #: scene -> why it could not be planned (e.g. a missing recording)
    errors: dict[str, str] = field(default_factory=dict)


def status_grid(runner: Runner) -> StatusGrid:
    registry = runner.registry
    order = registry.upstream_order(registry.names)
    runner.resolved_configs()  # a bad stage config is the user's error, not one scene's
    grid = StatusGrid(runner.store.location, list(order), list(runner.config.scene_ids()))
    for scene in grid.scenes:
        try:
            nodes = runner.plan(order, [scene]).nodes
        except HyperdcmError as exc:
            grid.errors[scene] = str(exc)
            continue
        for stage in order:
            mine = [n for n in nodes if n.stage == stage]
            grid.counts[(stage, scene)] = (sum(n.status == "HIT" for n in mine), len(mine))
    return grid


def status_json(grid: StatusGrid) -> dict[str, Any]:
    cells = []
    for stage in grid.stages:
        for scene in grid.scenes:
            if (stage, scene) in grid.counts:
                built, total = grid.counts[(stage, scene)]
                cells.append({"stage": stage, "scene": scene, "built": built, "total": total})
    errors = [{"scene": s, "error": e} for s, e in grid.errors.items()]
    return {"store": grid.store, "stages": grid.stages, "scenes": grid.scenes, "cells": cells, "errors": errors}


def print_status(grid: StatusGrid) -> None:
    for scene, error in grid.errors.items():
        console.print(f"[red]scene {scene}[/]: {escape(error)}")
    table = Table(title=f"built recordings per stage and scene  (store {escape(grid.store)})")
    table.add_column("stage")
    for scene in grid.scenes:
        table.add_column(scene, justify="center")
    for stage in grid.stages:
        row = []
        for scene in grid.scenes:
            if scene in grid.errors:
                row.append("[red]no data[/]")
                continue
            hit, total = grid.counts[(stage, scene)]
            colour = "green" if hit == total else ("yellow" if hit else "dim")
            row.append(f"[{colour}]{hit}/{total}[/]")
        table.add_row(stage, *row)
    console.print(table)
