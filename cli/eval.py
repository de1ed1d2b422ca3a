"""`hyperdcm-pipe eval online`: closed-loop evaluation in the simulator (the paper's Table II analog).

Mounted by :mod:`cli.app` as ``hyperdcm-pipe eval``; what makes the methods
of one call comparable (shared scenes and episodes) is
:mod:`evaluation.comparison`. Learned policies come from training run
directories (or run ids) through :mod:`evaluation.learned_policy`: each
run's results are written into
``<run_dir>/online/`` and reused by a rerun with the same settings
(``--force`` recomputes). The scripted reference policies (``--policy oracle,
still, straight``) need nothing but the simulator. Nothing here imports
torch unless a run is evaluated.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Optional

import typer

from evaluation.online_files import EPISODES_FILE, ONLINE_DIR, SUMMARY_FILE
from pipeline.errors import ConfigError

if TYPE_CHECKING:
    from evaluation.online import OnlineResults
    from training.run_dir import RunDir

eval_app = typer.Typer(help="Evaluate policies in closed loop in the built-in simulator.", no_args_is_help=True)


@eval_app.callback()
def _eval() -> None:
    """Evaluate policies in closed loop in the built-in simulator."""
    # a callback keeps `eval` a command group while it has a single command


def resolve_run(ctx: typer.Context | None, name: str) -> RunDir:
    """A RUN argument: a run directory, or a run id / unique prefix under the project's store."""
    from training.run_dir import RunDir, find_run

    p = Path(name)
    if p.exists():
        return RunDir(p)  # evaluation.learned_policy says what is wrong with it, if anything
    if p.is_absolute() or len(p.parts) > 1:
        return RunDir(p)  # a path that does not exist: reported as such
    from cli.session import Session
    from pipeline.errors import HyperdcmError

    session = ctx.obj if ctx is not None and isinstance(ctx.obj, Session) else Session()
    try:
        store = session.store()
    except HyperdcmError as exc:
        raise HyperdcmError(f"RUN {name!r} is not a directory, and no store to look it up in ({exc})") from None
    return find_run(store, name)


def _fmt(v: float | None, digits: int) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def print_table(results: OnlineResults, per_scene: bool = False) -> None:
    """The Table II analog as a rich table (and, optionally, per scene)."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = Console()
    cfg = results.config.get("engine", {})
    title = f"online evaluation (success radius {cfg.get('success_radius_m', '?')} m)"
    t = Table(title=title)
    for col, just in (("Method", "left"), ("SR % ↑", "right"), ("SPL % ↑", "right"), ("Collision/m ↓", "right"), ("Episodes", "right")):
        t.add_column(col, justify=just)  # type: ignore[arg-type]
    for r in results.table():
        t.add_row(escape(str(r["method"])), _fmt(r["sr"], 1), _fmt(r["spl"], 1), _fmt(r["collisions_per_m"], 2), str(r["episodes"]))
    console.print(t)
    if per_scene:
        s = Table(title="per scene")
        for col in ("Method", "Scene", "SR %", "SPL %", "Collision/m", "Episodes"):
            s.add_column(col)
        for r in results.per_scene():
            s.add_row(escape(str(r["method"])), escape(str(r["scene"])), _fmt(r["sr"], 1), _fmt(r["spl"], 1), _fmt(r["collisions_per_m"], 2), str(r["episodes"]))
        console.print(s)


@eval_app.command("online")
def online(
    ctx: typer.Context,
    runs: Annotated[Optional[list[str]], typer.Argument(help="Training runs to evaluate (learned policies): run directories, run ids or unique id prefixes.", show_default=False)] = None,
    policy: Annotated[Optional[list[str]], typer.Option("--policy", "-p", help="Scripted policy: oracle, still or straight (repeatable).")] = None,
    scenes: Annotated[Optional[str], typer.Option("--scenes", "-s", help="Scenes, e.g. A,B,C or ABCDE (default: the runs' training scenes, else A..E).", show_default=False)] = None,
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes per scene.")] = 10,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Simulator seed of the worlds (default: the one the runs' recordings were made with, else 0).", show_default=False)] = None,
    episode_seed: Annotated[int, typer.Option("--episode-seed", help="Pick another seeded episode set in the same worlds.")] = 0,
    success_radius: Annotated[float, typer.Option("--success-radius", help="Success when this close to the goal (m).")] = 1.0,
    step_factor: Annotated[float, typer.Option("--step-factor", help="Step limit: this many times the shortest path's duration at top speed.")] = 3.0,
    subgoal_spacing: Annotated[float, typer.Option("--subgoal-spacing", min=0.0, help="Seconds of driving between subgoal images along the route (the study's protocol: 2); 0: the goal image alone.")] = 0.0,
    subgoal_radius: Annotated[float, typer.Option("--subgoal-radius", min=0.0, help="The next subgoal image is handed over within this distance (m) of the current one.")] = 0.5,
    waypoint: Annotated[int, typer.Option("--waypoint", "-w", min=0, max=7, help="Index of the predicted waypoint the controller drives to (NoMaD's deployment: 2).")] = 1,
    goal_guidance: Annotated[float, typer.Option("--goal-guidance", min=0.0, help="How learned policies weigh the goal image: 1 as NoMaD deploys, 0 masked (its exploration mode), above 1 classifier-free guidance (at most 100).")] = 1.0,
    stage: Annotated[Optional[int], typer.Option("--stage", help="Evaluate the runs' checkpoint after this stage (1-based; default: the final stage).", show_default=False)] = None,
    policy_seed: Annotated[int, typer.Option("--policy-seed", help="Seed of the learned policies' diffusion noise.")] = 0,
    force: Annotated[bool, typer.Option("--force", help="Recompute runs' results even when <run>/online/ holds them for these settings.")] = False,
    threads: Annotated[int, typer.Option("--threads", min=1, help="torch CPU threads (not part of the results' settings).")] = 1,
    device: Annotated[str, typer.Option("--device", help="torch device of the learned policies, e.g. cpu or cuda.")] = "cpu",
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Also write the combined online_episodes.parquet and online_summary.json here.")] = None,
    per_scene: Annotated[bool, typer.Option("--per-scene", help="Also print SR/SPL/collisions per scene.")] = False,
    fmt: Annotated[str, typer.Option("--format", help="table or json")] = "table",
    protocol: Annotated[str, typer.Option("--protocol", help="default (the options' values), or study: the benchmark's closed loop (`hyperdcm-pipe study`: 8 episodes per scene on 6-10 s routes at least 1 m apart, a subgoal image every 2 s, 0.5 m radii), which then sets --episodes, --success-radius, --subgoal-spacing and --subgoal-radius.")] = "default",
) -> None:
    """Drive each policy from start poses to goal images in every scene; print SR, SPL and collisions per metre.

    Each RUN's results go to <run>/online/ and are reused by a rerun with the
    same settings; all methods of one call drive the same episodes.
    """
    from evaluation.comparison import comparison_scenes, plan_comparison, run_comparison
    from evaluation.episodes import EpisodeConfig
    from evaluation.online import OnlineConfig

    from cli.choices import one_of

    one_of(fmt, ("table", "json"))
    names = _scripted_names(policy)
    run_args = list(runs or [])
    if not names and not run_args:
        raise ConfigError("nothing to evaluate: give training runs (RUN ...: directories or run ids) or --policy oracle|still|straight")
    if stage is not None and not run_args:
        raise ConfigError(f"--stage {stage} picks a training run's checkpoint, and no RUN is given; drop --stage or name the runs")
    if out is not None:
        _check_out(out)
    one_of(protocol, ("default", "study"), option="--protocol")
    if protocol == "study":
        episodes, template, cfg = _study_protocol(ctx, step_factor, waypoint, goal_guidance)
    else:
        cfg = OnlineConfig(success_radius_m=success_radius, step_limit_factor=step_factor, subgoal_radius_m=subgoal_radius, target_waypoint=waypoint,
                           goal_guidance=goal_guidance)
        template = EpisodeConfig(subgoal_spacing_s=subgoal_spacing)  # the routes' other settings stay the defaults
    say = (lambda m: None) if fmt == "json" else (lambda m: typer.echo(m, err=True))
    dirs = _distinct_runs([(r, resolve_run(ctx, r).path) for r in run_args])
    if out is not None and any(_same_path(out, d / ONLINE_DIR) for d in dirs):
        raise ConfigError(
            f"--out {out} is a run's own {ONLINE_DIR}/ folder, which holds that run's results alone (and their reuse key); "
            "pass another --out"
        )
    plan = plan_comparison(
        dirs, names, comparison_scenes(dirs, scenes), episodes, cfg, template,
        stage=stage, seed=seed, episode_seed=episode_seed, policy_seed=policy_seed, device=device,
    )
    # warnings go to stderr in either format: JSON on stdout stays parseable, and is not silently trusted
    done = run_comparison(plan, force=force, threads=threads, say=say, warn=lambda m: typer.echo(m, err=True))
    _show(done.results, done.reused, fmt, per_scene, out)


#: the options ``--protocol study`` sets, by parameter name
_STUDY_SETS = {"episodes": "--episodes", "success_radius": "--success-radius", "subgoal_spacing": "--subgoal-spacing", "subgoal_radius": "--subgoal-radius"}


def _study_protocol(ctx: typer.Context, step_factor: float, waypoint: int, goal_guidance: float) -> tuple[int, Any, Any]:
    """Episodes per scene, episode template and engine config of the study's closed loop, with the engine options given."""
    import dataclasses

    from study.plan import OnlineProtocol

    # by the source's name: typer's Context may be its own copy of click's, with its own ParameterSource enum
    given = [flag for name, flag in _STUDY_SETS.items() if getattr(ctx.get_parameter_source(name), "name", "") == "COMMANDLINE"]
    if given:
        raise ConfigError(f"--protocol study sets {', '.join(given)} itself; drop {'it' if len(given) == 1 else 'them'}, or leave out --protocol study")
    study = OnlineProtocol()
    engine = dataclasses.replace(study.engine_config(), step_limit_factor=step_factor, target_waypoint=waypoint, goal_guidance=goal_guidance)
    return study.episodes_per_scene, study.episode_config(), engine


def _scripted_names(policy: list[str] | None) -> list[str]:
    """The --policy values (repeatable, comma-separated), each a scripted policy."""
    from evaluation.policy_api import SCRIPTED_POLICIES

    names = [n.strip() for p in (policy or []) for n in p.split(",") if n.strip()]
    for n in names:
        if n not in SCRIPTED_POLICIES:
            raise ConfigError(f"--policy {n!r}: choose one of {', '.join(SCRIPTED_POLICIES)}")
    distinct = list(dict.fromkeys(names))
    if len(distinct) < len(names):
        # driven twice under one label, its rows would count every episode twice in the table
        twice = sorted({n for n in names if names.count(n) > 1})
        typer.echo(f"warning: --policy {', '.join(twice)} given more than once: evaluated once", err=True)
    return distinct


def _same_path(a: Path, b: Path) -> bool:
    return a.expanduser().resolve() == b.expanduser().resolve()


def _distinct_runs(resolved: list[tuple[str, Path]]) -> list[Path]:
    """The run directories, each once: a run named twice (a path and its id) would fill the table with its episodes twice."""
    out: list[Path] = []
    first: dict[Path, str] = {}
    for name, path in resolved:
        real = path.expanduser().resolve()
        if real in first:
            typer.echo(f"warning: RUN {name} is the same run as {first[real]}: evaluated once", err=True)
            continue
        first[real] = name
        out.append(path)
    return out


def _check_out(out: Path) -> None:
    """ConfigError now, before the episodes are driven, unless ``--out`` is (or can become) a directory."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; it names the directory that gets {EPISODES_FILE} and {SUMMARY_FILE}: pass a directory")
    for parent in out.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"--out {out}: {parent} is a file, not a directory; pass another --out")
            break


def _show(results: OnlineResults, reused: int, fmt: str, per_scene: bool, out: Path | None) -> None:
    """Print the table (or JSON) and write the combined results to ``out`` when asked."""
    if fmt == "json":
        typer.echo(json.dumps({"table": results.table(), "per_scene": results.per_scene()}, indent=2))
    else:
        print_table(results, per_scene)
        note = f"; {reused} of them reused from the runs' online/ results, with their stored timing" if reused else ""
        # no measured time (stored results without timing): a rate would print as nan
        rate = f" ({results.episodes_per_second:.1f} episodes/s)" if results.seconds > 0 else ""
        typer.echo(f"{len(results.rows)} episodes in {results.seconds:.1f} s{rate}{note}")
    if out is not None:
        paths = results.write(out)
        if fmt != "json":
            typer.echo(f"wrote {paths['parquet']} and {paths['summary']}")
