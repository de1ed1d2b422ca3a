"""Tables the commands print (rich)."""

from __future__ import annotations

from collections import defaultdict

from rich.console import Console
from rich.table import Table

from pipeline.errors import HyperdcmError
from pipeline.runner import Plan, Runner

console = Console()


def print_plan(plan: Plan) -> None:
    table = Table(title="plan (dry run)", show_lines=False)
    for col in ("stage", "scene", "recording", "key", "status", "why"):
        table.add_column(col, overflow="fold")
    for n in plan.nodes:
        status = "[green]HIT[/]" if n.status == "HIT" else "[yellow]MISS[/]"
        table.add_row(n.stage, n.unit.scene, n.unit.recording, n.key[:12], status, n.reason)
    console.print(table)
    misses = len(plan.misses())
    console.print(f"{len(plan.nodes) - misses} HIT, {misses} MISS")


def print_status(runner: Runner) -> None:
    registry = runner.registry
    order = registry.upstream_order(registry.names)
    scenes = runner.config.scene_ids()
    runner.resolved_configs()  # a bad stage config is the user's error, not one scene's
    cells: dict[tuple[str, str], str] = {}
    for scene in scenes:
        try:
            nodes = runner.plan(order, [scene]).nodes
        except HyperdcmError as exc:
            console.print(f"[red]scene {scene}[/]: {exc}")
            for stage in order:
                cells[(stage, scene)] = "[red]no data[/]"
            continue
        counts: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        for n in nodes:
            counts[n.stage][1] += 1
            counts[n.stage][0] += n.status == "HIT"
        for stage in order:
            hit, total = counts[stage]
            colour = "green" if hit == total else ("yellow" if hit else "dim")
            cells[(stage, scene)] = f"[{colour}]{hit}/{total}[/]"
    table = Table(title=f"built recordings per stage and scene  (store {runner.store.root})")
    table.add_column("stage")
    for scene in scenes:
        table.add_column(scene, justify="center")
    for stage in order:
        table.add_row(stage, *(cells[(stage, s)] for s in scenes))
    console.print(table)
