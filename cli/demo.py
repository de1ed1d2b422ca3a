"""`hyperdcm-pipe demo`: the embedded study on simulator data, end to end.

Simulates the five demo scenes, extracts them, trains every Table I method
(``--seeds N`` seeds each) with the ``cpu`` preset on a pool of worker
processes, evaluates each run offline and in closed loop, and writes the
report (``REPORT.md``, ``REPORT.html``, figures). ``--quick`` runs the same
pipeline on small scenes with 2 epochs per scene, as a smoke look. Every
step is cached, so rerunning the command only re-renders the report.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from pipeline.errors import ConfigError


def demo(
    ctx: typer.Context,
    quick: Annotated[bool, typer.Option("--quick", help="Small scenes, 2 epochs per scene, 1 online episode per scene: a smoke look (a few minutes).")] = False,
    seeds: Annotated[int, typer.Option("--seeds", help="Seeds per method (the report decides comparisons from 5 paired seeds on; `hyperdcm-pipe study` is the benchmark).")] = 1,
    methods: Annotated[Optional[str], typer.Option("--methods", help="Comma-separated subset of the Table I methods (default: all nine).")] = None,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Training processes in parallel, one torch thread each (0: one per core).")] = 0,
    out: Annotated[Optional[Path], typer.Option("--out", help="Report directory (default: report/ or report-quick/).")] = None,
    data: Annotated[Optional[Path], typer.Option("--data", help="Where the simulator writes recordings (default: data/sim or data/sim-quick).")] = None,
    online_episodes: Annotated[Optional[int], typer.Option("--online-episodes", help="Closed-loop episodes per scene and run (0: skip).")] = None,
) -> None:
    """The embedded study: simulate scenes A..E, extract, train all nine methods, evaluate, write the report."""
    from dataclasses import replace

    from continual.registry import table_i_methods
    from pipeline.config import CONFIG_NAME
    from cli.study import study_frontend
    from pipeline.template import project_template
    from study.plan import demo_plan, quick_plan
    from study.runner import run_study

    session = ctx.obj
    if seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    if workers < 0:
        raise ConfigError(f"--workers {workers}: give a number of processes >= 1, or 0 for one per core")
    plan = quick_plan(data) if quick and data else quick_plan() if quick else demo_plan(data) if data else demo_plan()
    plan = plan.with_seeds(seeds)
    if methods is not None:
        chosen = tuple(m.strip() for m in methods.split(",") if m.strip())
        rows = table_i_methods()
        unknown = [m for m in chosen if m not in rows]
        if unknown or not chosen:  # an empty list would silently mean all nine, or no run at all
            raise ConfigError(f"--methods: {'unknown ' + ', '.join(unknown) if unknown else 'no method given'}; choose from {', '.join(rows)}")
        plan = replace(plan, methods=tuple(m for m in rows if m in chosen))
    if online_episodes is not None:
        if online_episodes < 0:
            raise ConfigError("--online-episodes must be >= 0")
        plan = replace(plan, online=replace(plan.online, episodes_per_scene=online_episodes))
    config = session.config_path or Path(CONFIG_NAME)
    if not config.exists():
        from pipeline.temporaries import write_atomic

        text = project_template(demo=True, registry=session.registry, demo_data=plan.data_dir.as_posix())
        write_atomic(config, lambda f: f.write(text.encode("utf-8")))  # a truncated one would load as no scenes
        typer.echo(f"wrote {config}")
    session.config_path = config
    report_dir = out or Path("report-quick" if quick else "report")
    result = run_study(session, plan, report_dir, study_frontend(), workers=workers or None)
    typer.echo(f"done in {result.seconds.get('total', 0):.0f}s; open {result.report}")
