"""`hyperdcm-pipe eval online`: closed-loop evaluation in the simulator (the paper's Table II analog).

Mount in :mod:`cli.app`::

    from cli.eval import eval_app
    app.add_typer(eval_app, name="eval")

Until then ``python -m cli.eval eval online ...`` runs the full CLI with it
mounted. Learned policies come from training run directories through
:func:`load_run_policy`; the scripted reference policies (``--policy oracle,
still, straight``) need nothing but the simulator. Nothing here imports
torch unless a run is evaluated.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Optional

import typer

if TYPE_CHECKING:
    from evaluation.online import OnlineResults
    from evaluation.policy_api import OnlinePolicy

eval_app = typer.Typer(help="Evaluate policies in closed loop in the built-in simulator.", no_args_is_help=True)


@eval_app.callback()
def _eval() -> None:
    """Evaluate policies in closed loop in the built-in simulator."""
    # a callback keeps `eval` a command group while it has a single command


def load_run_policy(run_dir: Path, scene: str) -> OnlinePolicy:
    """The learned policy of a training run, for closed-loop evaluation in ``scene``.

    To be wired to the trainer's checkpoints: build the EMA NoMaD policy of
    the run's final stage, wrap its 10-step DDPM sampler (context (n, 4, H,
    W, 3) uint8 + goals (n, H, W, 3) uint8 -> (n, 8, 2) in waypoint-spacing
    units) in :class:`evaluation.policy_api.SpacingUnitsPolicy` with the
    scene's ``metric_waypoint_spacing``, named after the run's method.
    """
    from pipeline.errors import HyperdcmError

    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise HyperdcmError(f"{run_dir}: no such training run directory (give the directory `hyperdcm-pipe train` printed)")
    try:
        import training.checkpoint  # noqa: F401
        import policies.nomad  # noqa: F401
    except ImportError as exc:
        raise HyperdcmError(
            f"{run_dir}: learned-policy loading arrives with the training consumer, which is not importable here "
            f"({exc}); evaluate a scripted policy with --policy oracle|still|straight meanwhile"
        ) from None
    raise HyperdcmError(
        f"{run_dir}: learned-policy loading arrives with the training consumer and is not wired to its checkpoints "
        "yet; evaluate a scripted policy with --policy oracle|still|straight meanwhile"
    )


def _fmt(v: float | None, digits: int) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def print_table(results: OnlineResults, per_scene: bool = False) -> None:
    """The Table II analog as a rich table (and, optionally, per scene)."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    cfg = results.config.get("engine", {})
    title = f"online evaluation (success radius {cfg.get('success_radius_m', '?')} m)"
    t = Table(title=title)
    for col, just in (("Method", "left"), ("SR % ↑", "right"), ("SPL % ↑", "right"), ("Collision/m ↓", "right"), ("Episodes", "right")):
        t.add_column(col, justify=just)  # type: ignore[arg-type]
    for r in results.table():
        t.add_row(str(r["method"]), _fmt(r["sr"], 1), _fmt(r["spl"], 1), _fmt(r["collisions_per_m"], 2), str(r["episodes"]))
    console.print(t)
    if per_scene:
        s = Table(title="per scene")
        for col in ("Method", "Scene", "SR %", "SPL %", "Collision/m", "Episodes"):
            s.add_column(col)
        for r in results.per_scene():
            s.add_row(str(r["method"]), str(r["scene"]), _fmt(r["sr"], 1), _fmt(r["spl"], 1), _fmt(r["collisions_per_m"], 2), str(r["episodes"]))
        console.print(s)


@eval_app.command("online")
def online(
    runs: Annotated[Optional[list[Path]], typer.Argument(help="Training run directories to evaluate (learned policies).", show_default=False)] = None,
    policy: Annotated[Optional[list[str]], typer.Option("--policy", "-p", help="Scripted policy: oracle, still or straight (repeatable).")] = None,
    scenes: Annotated[str, typer.Option("--scenes", "-s", help="Scenes, e.g. A,B,C or ABCDE.")] = "A,B,C,D,E",
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes per scene.")] = 10,
    seed: Annotated[int, typer.Option("--seed", help="Simulator seed: use the one the training recordings were made with.")] = 0,
    episode_seed: Annotated[int, typer.Option("--episode-seed", help="Pick another seeded episode set in the same worlds.")] = 0,
    success_radius: Annotated[float, typer.Option("--success-radius", help="Success when this close to the goal (m).")] = 1.0,
    step_factor: Annotated[float, typer.Option("--step-factor", help="Step limit: this many times the shortest path's duration at top speed.")] = 3.0,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Write online_episodes.parquet and online_summary.json here.")] = None,
    per_scene: Annotated[bool, typer.Option("--per-scene", help="Also print SR/SPL/collisions per scene.")] = False,
    fmt: Annotated[str, typer.Option("--format", help="table or json")] = "table",
) -> None:
    """Drive each policy from start poses to goal images in every scene; print SR, SPL and collisions per metre."""
    from evaluation.episodes import EpisodeConfig, make_episodes
    from evaluation.online import OnlineConfig, OnlineResults, evaluate_online
    from evaluation.policy_api import SCRIPTED_POLICIES, scripted_policy
    from pipeline.errors import ConfigError
    from sim.generate import parse_scenes

    if fmt not in ("table", "json"):
        raise ConfigError(f"--format must be table or json, got {fmt!r}")
    names = [n.strip() for p in (policy or []) for n in p.split(",") if n.strip()]
    for n in names:
        if n not in SCRIPTED_POLICIES:
            raise ConfigError(f"--policy {n!r}: choose one of {', '.join(SCRIPTED_POLICIES)}")
    runs = list(runs or [])
    if not names and not runs:
        raise ConfigError("nothing to evaluate: give training run directories (RUN ...) or --policy oracle|still|straight")
    scene_ids = parse_scenes(scenes)
    ecfg = EpisodeConfig(episodes_per_scene=episodes, seed=seed, episode_seed=episode_seed)
    cfg = OnlineConfig(success_radius_m=success_radius, step_limit_factor=step_factor)

    # load every run's policy for the first scene before any work, so a bad RUN fails fast
    first: dict[Path, Any] = {r: load_run_policy(r, scene_ids[0]) for r in runs}

    def run_factory(r: Path) -> Any:
        def make(scene: str) -> Any:
            return first.pop(r) if scene == scene_ids[0] and r in first else load_run_policy(r, scene)

        return make

    sets = {s: make_episodes(s, ecfg) for s in scene_ids}
    methods: list[tuple[str, Any]] = [(n, lambda scene, n=n: scripted_policy(n)) for n in names]
    run_names = [r.name for r in runs]
    methods += [(r.name if run_names.count(r.name) == 1 else str(r), run_factory(r)) for r in runs]
    results = OnlineResults()
    for label, factory in methods:
        res = evaluate_online(factory, scene_ids, method=label, episodes=ecfg, config=cfg, episode_sets=sets)
        results.extend(res)
    if fmt == "json":
        typer.echo(json.dumps({"table": results.table(), "per_scene": results.per_scene()}, indent=2))
    else:
        print_table(results, per_scene)
        typer.echo(f"{len(results.rows)} episodes in {results.seconds:.1f} s ({results.episodes_per_second:.1f} episodes/s)")
    if out is not None:
        paths = results.write(out)
        if fmt != "json":
            typer.echo(f"wrote {paths['parquet']} and {paths['summary']}")


def _standalone() -> None:
    """`python -m cli.eval ...`: the full CLI with `eval` mounted (until cli.app mounts it)."""
    from cli import app as app_module

    if "eval" not in {g.name for g in app_module.app.registered_groups}:
        app_module.app.add_typer(eval_app, name="eval")
    app_module.main()


if __name__ == "__main__":
    _standalone()
