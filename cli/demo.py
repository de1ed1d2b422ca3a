"""`hyperdcm-pipe demo`: the embedded study on simulator data, end to end.

Grows with the project: today it simulates the five scenes and runs every
stage that exists on them; each step is cached, so a rerun is quick.
"""

from __future__ import annotations

from pathlib import Path

import typer

from cli.session import Session
from pipeline.config import CONFIG_NAME
from pipeline.template import DEMO_SCENES, project_template


def run_demo(session: Session, data: Path, seed: int) -> None:
    from cli.progress import RichEvents
    from cli.render import print_status
    from cli.sim import progress_printer
    from sim.generate import generate_dataset

    config = session.config_path or Path(CONFIG_NAME)
    if not config.exists():
        config.write_text(project_template(demo=True, registry=session.registry))
        typer.echo(f"wrote {config}")
    session.config_path = config
    typer.echo(f"simulating scenes {','.join(DEMO_SCENES)} into {data} (seed {seed})")
    _, show = progress_printer(data)
    generate_dataset(data, DEMO_SCENES, seed=seed, progress=show)
    runner = session.runner()
    plan = runner.plan(runner.registry.names)
    with RichEvents() as events:
        summary = runner.run(plan, events)
    typer.echo(f"{len(summary.computed)} built, {len(summary.hits)} cached")
    print_status(runner)
