"""`hyperdcm-pipe study`: the full benchmark as one command (paired seeds, 288 test cases, optional capacity sweep).

Same pipeline as ``demo`` (simulate, extract, train every Table I method on a
pool of worker processes, closed loop, report) with the study's sizes
(:func:`study.plan.study_plan`): ``--seeds`` paired seeds, 288 test cases per
scene, ``--sweep capacity`` adds the replay methods at 64..1280 items (3
seeds, no closed loop), ``--scenes`` and ``--yaw-offsets`` choose the
simulator's worlds. Every combination has its own recordings and report
folder; every step is cached, so a rerun resumes where it stopped.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from pipeline.errors import ConfigError

if TYPE_CHECKING:
    from study.frontend import StudyFrontend

SWEEPS = ("capacity",)


def study_frontend() -> StudyFrontend:
    """The CLI's session type (rebuilt in each worker) and progress displays, lent to :func:`study.runner.run_study`."""
    from cli.progress import RichEvents
    from cli.session import Session
    from cli.sim import progress_printer
    from study.frontend import StudyFrontend

    return StudyFrontend(make_session=Session, sim_progress=lambda out: progress_printer(out)[1], extraction_events=RichEvents, echo=typer.echo)


def study(
    ctx: typer.Context,
    seeds: Annotated[int, typer.Option("--seeds", help="Paired seeds per method (5: the study; the sweep uses the first 3).")] = 5,
    sweep: Annotated[Optional[str], typer.Option("--sweep", help="'capacity': also train tiny-er, visfeat, euc, hyp at 64, 160, 320, 640, 1280 memory items.")] = None,
    sweep_methods: Annotated[Optional[str], typer.Option("--sweep-methods", help="Comma-separated replay methods the sweep trains (default: all four), e.g. euc,hyp for the flat control.")] = None,
    scenes: Annotated[str, typer.Option("--scenes", help="Simulator worlds: hierarchical (area > room > furniture > objects) or flat (the same worlds without containment).")] = "hierarchical",
    yaw_offsets: Annotated[str, typer.Option("--yaw-offsets", help="on: each platform's camera and odometry yaw offsets (conflicting action labels); off: scenes differ in content only.")] = "on",
    closed_loop: Annotated[bool, typer.Option("--closed-loop/--no-closed-loop", help="Evaluate every Table I run in the closed loop (the costliest part after training).")] = True,
    quick: Annotated[bool, typer.Option("--quick", help="The quick plan's sizes (small scenes, 2 epochs, 24 test cases, sweep on seed 0): a smoke look, not a result.")] = False,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Training processes in parallel, one torch thread each (0: one per core).")] = 0,
    out: Annotated[Optional[Path], typer.Option("--out", help="Report directory (default: report-<study name>/).")] = None,
    data: Annotated[Path, typer.Option("--data", help="Folder under which each study variant writes its recordings.")] = Path("data"),
) -> None:
    """The full benchmark: 5 paired seeds x 9 methods, 288 test cases per scene, optional capacity sweep, one report."""
    from pipeline.config import CONFIG_NAME
    from pipeline.template import project_template
    from sim.config import SCENE_STRUCTURES
    from study.plan import study_plan
    from study.runner import run_study

    if seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    if workers < 0:
        raise ConfigError(f"--workers {workers}: give a number of processes >= 1, or 0 for one per core")
    if sweep is not None and sweep not in SWEEPS:
        raise ConfigError(f"--sweep {sweep!r}: choose {', '.join(SWEEPS)}")
    if scenes not in SCENE_STRUCTURES:
        raise ConfigError(f"--scenes {scenes!r}: choose {' or '.join(SCENE_STRUCTURES)}")
    if yaw_offsets not in ("on", "off"):
        raise ConfigError(f"--yaw-offsets {yaw_offsets!r}: choose on or off")
    if sweep_methods is not None and sweep is None:
        raise ConfigError("--sweep-methods needs --sweep capacity")
    # the simulator names its own option (--out) when the recordings folder cannot be made, which is not this one
    blocked = next((p for p in (data, *data.parents) if p.exists() and not p.is_dir()), None)
    if blocked is not None:
        raise ConfigError(f"--data {data}: {blocked} is a file; name a folder for the recordings")
    chosen = tuple(m.strip() for m in sweep_methods.split(",") if m.strip()) if sweep_methods is not None else None
    plan = study_plan(seeds, sweep == "capacity", scenes, yaw_offsets == "on", data, quick, closed_loop, chosen)
    session = ctx.obj
    config = session.config_path or Path(CONFIG_NAME)
    if not config.exists():
        from pipeline.temporaries import write_atomic

        text = project_template(demo=True, registry=session.registry, demo_data=plan.data_dir.as_posix())
        write_atomic(config, lambda f: f.write(text.encode("utf-8")))  # a truncated one would load as no scenes
        typer.echo(f"wrote {config}")
    session.config_path = config
    n_main, n_sweep = len(plan.main_jobs()), len(plan.sweep_jobs())
    typer.echo(f"study {plan.name}: {n_main} Table I runs" + (f" + {n_sweep} capacity-sweep runs" if n_sweep else ""))
    report_dir = out or Path(f"report-{plan.name}")
    result = run_study(session, plan, report_dir, study_frontend(), workers=workers or None)
    typer.echo(f"done in {result.seconds.get('total', 0):.0f}s; open {result.report}")
