"""`hyperdcm-pipe sim ...`: the built-in simulator's commands.

Mounted by :mod:`cli.app` as the ``sim`` sub-command. Errors are raised as
:class:`pipeline.errors.HyperdcmError` subclasses; the top-level ``main``
prints them as one line and exits with their code.
"""

from __future__ import annotations

import time
from pathlib import Path
from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated, Any, Optional

import typer

if TYPE_CHECKING:
    from sim.generate import GenerationEvent

sim_app = typer.Typer(help="The built-in simulator: procedural scenes A..E recorded as ROS 2 MCAP files.", no_args_is_help=True)


@sim_app.callback()
def _sim() -> None:
    """The built-in simulator: procedural scenes A..E recorded as ROS 2 MCAP files."""
    # a callback keeps `sim` a command group even while it has a single command


def progress_printer(out: Path) -> tuple[dict[str, int], Callable[[GenerationEvent], None]]:
    """A progress callback for generate_dataset that prints one line per file, and its counts."""
    counts = {"written": 0, "skipped": 0}

    def show(ev: GenerationEvent) -> None:
        rel = ev.path.relative_to(out) if ev.path.is_relative_to(out) else ev.path
        if ev.status == "written":
            counts["written"] += 1
            typer.echo(f"[{ev.done}/{ev.total}] wrote {out / rel} ({ev.frames} frames, {ev.seconds:.1f} s)")
        elif ev.status == "skipped":
            counts["skipped"] += 1
            typer.echo(f"[{ev.done}/{ev.total}] up to date {out / rel}")
        else:
            typer.echo(f"warning: {out / rel} is not produced by these settings (left in place)", err=True)

    return counts, show


@sim_app.command("generate")
def generate(
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory to write <scene>/rec_NN.mcap into.")],
    scenes: Annotated[str, typer.Option("--scenes", "-s", help="Comma-separated scene ids.")] = "A,B,C,D,E",
    seed: Annotated[int, typer.Option("--seed", help="Seed of worlds and trajectories.")] = 0,
    trajectories: Annotated[Optional[int], typer.Option("--trajectories", "-t", help="Trajectories (stop-to-stop legs) per scene (default 14).")] = None,
    recordings: Annotated[Optional[int], typer.Option("--recordings", "-r", help="MCAP files per scene (default 2).")] = None,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Parallel processes (0: one per core).")] = 0,
    detour: Annotated[float, typer.Option("--detour", help="Largest sideways excursion off the route, in m, each followed by a return onto it (off-route states with corrective labels; 0: none).")] = 0.0,
) -> None:
    """Simulate the scenes and write their recordings; files already up to date are kept."""
    from pipeline.errors import ConfigError
    from sim.config import SimConfig
    from sim.generate import generate_dataset, parse_scene_ids

    scene_ids = parse_scene_ids(scenes)
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    base = SimConfig()
    kwargs: dict[str, Any] = {"workers": workers, "detour_m": detour}
    if trajectories is not None:
        if trajectories < 1:
            raise ConfigError(f"--trajectories must be >= 1, got {trajectories}")
        kwargs["trajectories_per_scene"] = trajectories
    if recordings is not None:
        if recordings < 1:
            raise ConfigError(f"--recordings must be >= 1, got {recordings}")
        kwargs["recordings_per_scene"] = recordings
    n_rec = kwargs.get("recordings_per_scene", base.recordings_per_scene)
    n_traj = kwargs.get("trajectories_per_scene", base.trajectories_per_scene)
    if n_traj < n_rec:
        if recordings is not None:
            # an explicit file count is honoured or refused, never quietly cut to fewer files
            raise ConfigError(
                f"--recordings {recordings} is more than the {n_traj} trajectories per scene, and every recording holds at "
                f"least one: raise --trajectories to {recordings} or more, or lower --recordings"
            )
        # fewer trajectories than the default file count: one file per trajectory
        kwargs["recordings_per_scene"] = n_traj
    config = SimConfig(**kwargs)  # type: ignore[arg-type]

    counts, show = progress_printer(out)
    t0 = time.perf_counter()
    result = generate_dataset(out, scene_ids, seed=seed, config=config, progress=show)
    files = sum(len(v) for v in result.values())
    typer.echo(
        f"{files} recordings for scenes {','.join(result)} in {out} "
        f"({counts['written']} written, {counts['skipped']} up to date, {time.perf_counter() - t0:.1f} s)"
    )
