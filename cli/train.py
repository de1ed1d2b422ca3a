"""`hyperdcm-pipe train` and `hyperdcm-pipe memory show`: the training consumer's commands.

Mount in :mod:`cli.app`::

    from cli.train import memory_app, train
    app.command("train")(train)
    app.add_typer(memory_app, name="memory")

Both read the global ``--config`` / ``--artifacts`` options through the
:class:`cli.session.Session` the app callback puts in ``ctx.obj``. Heavy
imports (torch, diffusers) happen inside the command bodies.
"""

from __future__ import annotations

import json
from typing import Annotated, Optional

import typer

memory_app = typer.Typer(help="Inspect the replay memory of a training run.", no_args_is_help=True)


@memory_app.callback()
def _memory() -> None:
    """Inspect the replay memory of a training run."""


def train(
    ctx: typer.Context,
    method: Annotated[str, typer.Option("--method", "-m", help="none, ewc, si, lwf, tiny-er, visfeat, euc, hyp or joint.")],
    scenes: Annotated[Optional[list[str]], typer.Option("--scenes", "-s", help="Scene order, comma-separated (default: as declared in hyperdcm.toml).")] = None,
    preset: Annotated[str, typer.Option("--preset", help="Policy sizes: 'cpu' (2-core demo) or 'paper' (NoMaD's, for GPUs).")] = "cpu",
    epochs_per_scene: Annotated[Optional[int], typer.Option("--epochs-per-scene", help="Epochs per scene (default: 12 for cpu, 20 for paper).")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of initialisation, sampling and replay.")] = 0,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="policy.FIELD=V, train.FIELD=V, method.FIELD=V (or a project-config override).")] = None,
    threads: Annotated[int, typer.Option("--threads", help="torch CPU threads (1 is fastest on a shared 2-core machine; not part of the run id).")] = 1,
    device: Annotated[str, typer.Option("--device", help="torch device, e.g. cpu or cuda (not part of the run id).")] = "cpu",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only the final table.")] = False,
) -> None:
    """Train a policy scene after scene with a continual-learning METHOD; rerun the same command to resume."""
    import torch

    from training.launch import prepare, split_overrides
    from training.results import format_summary

    train_over, project_over = split_overrides(set_ or [])
    session = ctx.obj
    session.overrides = project_over
    runner = session.runner()
    torch.set_num_threads(max(1, threads))
    log = (lambda s: None) if quiet else (lambda s: typer.echo(s))
    prepared = prepare(runner, method, scenes, preset, epochs_per_scene, seed, train_over, device=device, log=log)
    done = prepared.trainer.results.stages_done()
    if len(done) == len(prepared.spec.scenes):
        typer.echo(f"run {prepared.spec.run_id} is complete; results in {prepared.run_dir.path}")
    else:
        typer.echo(f"run {prepared.spec.run_id} in {prepared.run_dir.path}")
        prepared.trainer.run()
    typer.echo(format_summary(prepared.trainer.results.rows))
    typer.echo(f"results: {prepared.run_dir.results_parquet}")


@memory_app.command("show")
def memory_show(
    ctx: typer.Context,
    run: Annotated[str, typer.Argument(help="Run id (or a unique prefix) under <store>/runs, or a run directory.")],
    stage: Annotated[Optional[int], typer.Option("--stage", help="Show the memory after this stage (1-based; default: latest checkpoint).")] = None,
    fmt: Annotated[str, typer.Option("--format", help="text or json")] = "text",
) -> None:
    """Clusters, their sizes, the scenes each holds and the centre norms of a run's memory."""
    from pipeline.errors import HyperdcmError
    from training.checkpoint import latest_checkpoint, load_checkpoint, stage_checkpoints
    from training.memory_view import memory_from_checkpoint, render_memory
    from training.run_dir import find_run

    session = ctx.obj
    run_dir = find_run(session.store(), run)
    spec = run_dir.spec()
    if stage is not None:
        paths = [p for p in stage_checkpoints(run_dir.checkpoints) if p.name.startswith(f"stage-{stage:02d}-")]
        if not paths:
            raise HyperdcmError(f"run {run_dir.run_id} has no checkpoint for stage {stage}")
        path = paths[0]
    else:
        path = latest_checkpoint(run_dir.checkpoints)
        if path is None:
            raise HyperdcmError(f"run {run_dir.run_id} has no checkpoint yet")
    summary = memory_from_checkpoint(load_checkpoint(path), spec)
    if fmt == "json":
        typer.echo(json.dumps(summary, indent=2))
    else:
        typer.echo(render_memory(summary, run_dir.run_id, path.name))


def _standalone() -> None:
    """`python -m cli.train ...`: the full CLI with these commands mounted (until cli.app mounts them)."""
    from cli import app as app_module

    commands = {c.name or (c.callback.__name__ if c.callback else "") for c in app_module.app.registered_commands}
    if "train" not in commands:
        app_module.app.command("train")(train)
    if "memory" not in {g.name for g in app_module.app.registered_groups}:
        app_module.app.add_typer(memory_app, name="memory")
    app_module.main()


if __name__ == "__main__":
    _standalone()
