"""`hyperdcm-pipe export`: a scene's current artifacts as one dataset (Parquet, HF datasets, LeRobot)."""

from __future__ import annotations

from pathlib import Path
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Annotated, Optional

import typer

if TYPE_CHECKING:
    from pipeline.current import SceneEntries
    from pipeline.store import ArtifactStore, Lease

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
    from cli.choices import one_of

    one_of(fmt, FORMATS)
    session = ctx.obj
    session.overrides = list(set_ or [])
    runner = session.runner()
    from pipeline.errors import ConfigError

    if not scene.strip():
        raise ConfigError(f"--scene {scene!r}: names no scene; pass one scene id (declared: {', '.join(runner.config.config.scenes)})")
    scenes = list(dict.fromkeys(runner.config.scene_ids([scene])))  # A,A is one scene
    if len(scenes) != 1:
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
    with _read_lease(runner.store, entries, scene):
        # planned before the lease was taken: a `cache gc` in between (under another config, which does not
        # reach these entries) may have removed one, and then the scene is planned again under the lease
        if any(runner.store.get(e.stage, e.key) is None for built in entries.built.values() for e in built):
            entries = scene_entries(runner, scene)
            require_frames(entries)
            stages = [s for s in stages if s == FRAMES_STAGE or entries.complete(s)]
        rows = _write(fmt, entries, stages, out, force, waypoints)
    typer.echo(f"exported scene {scene}: {rows} frames, stages {', '.join([FRAMES_STAGE, *(s for s in stages if s != FRAMES_STAGE)])} "
               f"as {fmt} to {out} in {time.perf_counter() - t0:.1f} s")


def _read_lease(store: ArtifactStore, entries: SceneEntries, scene: str) -> AbstractContextManager[object]:
    """A read lease on the entries being exported, so a `cache gc` meanwhile keeps them.

    A store this user may only read (a read-only mount, a bucket without write access) still exports,
    unprotected, with a note: refusing would take away the one thing such a store is for.
    """
    from contextlib import nullcontext

    from pipeline.errors import StoreError

    lease = store.lease([e.key for built in entries.built.values() for e in built], holder=f"export {scene}")
    try:
        lease.__enter__()
    except (OSError, StoreError) as exc:
        typer.echo(f"note: no lease taken on {store.location} ({getattr(exc, 'strerror', None) or exc}); "
                   "a `cache gc` running meanwhile could remove entries this export reads", err=True)
        return nullcontext()
    return _Held(lease)


class _Held:
    def __init__(self, lease: Lease) -> None:
        self.lease = lease

    def __enter__(self) -> Lease:
        return self.lease

    def __exit__(self, *exc: object) -> None:
        self.lease.release()


def _write(fmt: str, entries: SceneEntries, stages: list[str], out: Path, force: bool, waypoints: int) -> int:
    """Write the export beside ``out`` and move it into place; returns the frames written."""
    from exporting.frame_table import FRAMES_STAGE
    from exporting.output import discard, prepare, publish, unwritable, write_receipt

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
    return rows
