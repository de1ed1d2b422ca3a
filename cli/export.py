"""`hyperdcm-pipe export`: a scene's current artifacts as one dataset (Parquet, HF datasets, LeRobot)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

FORMATS = ("parquet", "hf", "lerobot")


def export(
    ctx: typer.Context,
    scene: Annotated[str, typer.Option("--scene", "-s", help="The scene to export.")],
    fmt: Annotated[str, typer.Option("--format", help="parquet (OUT/data/*.parquet), hf (datasets.load_from_disk), or lerobot (v3.0 layout).")] = "parquet",
    out: Annotated[Path, typer.Option("--out", help="A new or empty folder to write the dataset into.")] = Path("export"),
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Config overrides, as for run: export the entries that configuration reaches.")] = None,
    waypoints: Annotated[int, typer.Option("--waypoints", min=1, max=64, help="lerobot: future poses per action (dx, dy, dyaw each).")] = 1,
    force: Annotated[bool, typer.Option("--force", help="Replace an earlier export in --out (a folder holding export.json).")] = False,
) -> None:
    """Write SCENE's artifacts of the current config (never entries another config left in the store) as one dataset.

    Every per-frame stage built for all the scene's recordings is joined on
    (scene, recording, trajectory, frame); stages not built are named on stderr.
    """
    import time

    from pipeline.current import scene_entries
    from exporting.frame_table import FRAMES_STAGE, joinable_stages, require_frames
    from exporting.output import discard, prepare, publish, unwritable, write_receipt

    from cli.choices import one_of

    one_of(fmt, FORMATS)
    session = ctx.obj
    session.overrides = list(set_ or [])
    runner = session.runner()
    scenes = runner.config.scene_ids([scene])
    if len(scenes) != 1:
        from pipeline.errors import ConfigError

        raise ConfigError(f"--scene {scene}: export writes one scene at a time; run it once per scene")
    scene = scenes[0]
    t0 = time.perf_counter()
    entries = scene_entries(runner, scene)
    require_frames(entries)
    if fmt == "lerobot":
        stages = [FRAMES_STAGE]
    else:
        stages = joinable_stages(entries)
        for stage, recordings in entries.missing.items():
            if recordings and stage in runner.registry.names and stage != FRAMES_STAGE:
                typer.echo(f"note: {stage} not exported: not built for {len(recordings)} recording(s) of scene {scene} "
                           f"under this config (`hyperdcm-pipe run {stage} --scene {scene}`)", err=True)
    staging = prepare(out, force)
    try:
        if fmt == "parquet":
            from exporting.parquet import write_parquet

            rows = write_parquet(entries, stages, staging)
        elif fmt == "hf":
            from exporting.hf import write_hf

            rows = write_hf(entries, stages, staging)
        else:
            from exporting.lerobot import write_lerobot

            rows = int(write_lerobot(entries, staging, waypoints)["total_frames"])
        write_receipt(staging, fmt, entries, [FRAMES_STAGE, *(s for s in stages if s != FRAMES_STAGE)])
        publish(staging, out)
    except OSError as exc:  # a full disk or quota while writing: one line, and no half export left behind
        raise unwritable(out, exc) from None
    finally:
        discard(staging)  # gone already once published
    typer.echo(f"exported scene {scene}: {rows} frames, stages {', '.join([FRAMES_STAGE, *(s for s in stages if s != FRAMES_STAGE)])} "
               f"as {fmt} to {out} in {time.perf_counter() - t0:.1f} s")
