"""`hyperdcm-pipe`: the command line.

Commands import what they use inside their bodies, so `--help`, `status`,
`cache ...` and a fully cached `run` never load torch or transformers.
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Optional

import typer

from cli.cache import cache_app
from pipeline.errors import HyperdcmError, environment_failure, path_failure

if TYPE_CHECKING:
    from cli.session import Session
    from pipeline.plan_reads import PlanReads
    from pipeline.runner import Runner

app = typer.Typer(
    name="hyperdcm-pipe",
    help="Continual learning for diffusion navigation policies with a hyperbolic scene-graph memory (HyperDCM).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    # typer's own completion options guess the shell (shellingham) and ignore a shell named after
    # them, so `--show-completion zsh` run from bash would print bash's script: ours take the shell
    add_completion=False,
    # -h beside --help; click hands help_option_names down to every subcommand's context
    context_settings={"help_option_names": ["-h", "--help"]},
    # help text is printed as written: rich markup would swallow "[ray]" and "[executor]",
    # markdown would swallow "<store>"; every subcommand inherits this from the root
    rich_markup_mode=None,
)
config_app = typer.Typer(help="Show the project config.", no_args_is_help=True)
app.add_typer(cache_app, name="cache")
app.add_typer(config_app, name="config")


def _mount_subcommands() -> None:
    from cli.embed import embed_app
    from cli.eval import eval_app
    from cli.report import report
    from cli.sim import sim_app
    from cli.demo import demo
    from cli.export import export
    from cli.study import study
    from cli.train import memory_app, train

    app.command("demo")(demo)
    app.command("study")(study)
    app.command("train")(train)
    app.add_typer(memory_app, name="memory")
    app.add_typer(sim_app, name="sim")
    app.add_typer(embed_app, name="embed")
    app.add_typer(eval_app, name="eval")
    app.command("report")(report)
    app.command("export")(export)


_mount_subcommands()

SceneOpt = Annotated[Optional[list[str]], typer.Option("--scene", "-s", help="Scene id(s): repeat, comma-separate, or A..C (a range in the config's order); default all.")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="Override a config value: stages.decode.rate_hz=2 (or decode.rate_hz=2).")]
FORMATS = ("table", "json")
FormatOpt = Annotated[str, typer.Option("--format", help="table (for people) or json (for scripts: one document with stable keys, nothing else on stdout; on an error stdout stays empty and the exit code is not 0; see the README).")]


def _check_format(fmt: str) -> str:
    from cli.choices import one_of

    return one_of(fmt, FORMATS)


class Shell(str, Enum):
    bash = "bash"
    zsh = "zsh"
    fish = "fish"
    powershell = "powershell"
    pwsh = "pwsh"


def _completion(ctx: typer.Context, param: typer.CallbackParam, value: Optional[Shell]) -> None:
    # eager, like --version; typer's callbacks do the work once they are handed the shell by name
    if value is None or ctx.resilient_parsing:
        return
    from typer import completion

    (completion.show_callback if param.name == "show_completion" else completion.install_callback)(ctx, param, value.value)


def _print_version(value: bool) -> None:
    # eager: answered before the callback below opens a config or a store
    if value:
        from cli.version import version_line

        typer.echo(version_line())
        raise typer.Exit()


@app.callback()
def _global(
    ctx: typer.Context,
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="Project config (default: hyperdcm.toml here or above).", envvar="HYPERDCM_CONFIG")] = None,
    artifacts: Annotated[Optional[str], typer.Option("--artifacts", help="Artifact store: a directory, or s3://bucket/prefix.", envvar="HYPERDCM_ARTIFACTS")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Also a line per cached entry and why each entry is built.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only the result and errors: no progress, no line per entry; warnings counted in the summary.")] = False,
    version: Annotated[bool, typer.Option("--version", help="Print the version and exit.", is_eager=True, callback=_print_version)] = False,
    install_completion: Annotated[Optional[Shell], typer.Option("--install-completion", metavar="SHELL", help="Install TAB completion for SHELL (bash, zsh, fish, powershell) and exit.", is_eager=True, callback=_completion, expose_value=False)] = None,
    show_completion: Annotated[Optional[Shell], typer.Option("--show-completion", metavar="SHELL", help="Print SHELL's completion script (to install it yourself) and exit.", is_eager=True, callback=_completion, expose_value=False)] = None,
) -> None:
    from cli.session import Session
    from cli.verbosity import verbosity_from_flags

    ctx.obj = Session(config_path=config, artifacts=artifacts, verbosity=verbosity_from_flags(verbose, quiet))


def _session(ctx: typer.Context, overrides: list[str] | None = None) -> Session:
    s: Session = ctx.obj
    s.overrides = list(overrides or [])
    return s


@app.command()
def run(
    ctx: typer.Context,
    target: Annotated[str, typer.Argument(help="Stage or target to build (e.g. decode, extract).")],
    scene: SceneOpt = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", "-n", help="Show each stage's key, HIT/MISS and why; run nothing.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Rebuild TARGET's own entries even when cached (upstream is reused).")] = False,
    set_: SetOpt = None,
    executor: Annotated[Optional[str], typer.Option("--executor", help="local, or ray: per-frame stages on Ray Data (pip install 'hyperdcm-pipe[ray]'). Default: [executor] kind.")] = None,
    ray_address: Annotated[Optional[str], typer.Option("--ray-address", help="Ray cluster to join ('auto': the running one; ray://host:10001). Default: a local Ray instance.")] = None,
    fmt: FormatOpt = "table",
) -> None:
    """Build TARGET for the scenes, and whatever upstream it needs that is missing."""
    from cli.verbosity import Verbosity
    from pipeline.executors import executor_for_run

    from pipeline.plan_reads import recording

    if _check_format(fmt) == "json" and not dry_run:
        raise typer.BadParameter("json is for --dry-run (the plan); a build reports on stdout in one summary line", param_hint="--format")
    session = _session(ctx, set_)
    summary = None
    with recording() as reads:  # what a fully cached rerun depends on (pipeline.rerun_memo)
        runner = session.runner()
        ex = executor_for_run(runner.config, runner.registry.names, executor, ray_address)
        plan = runner.plan(target, scene, force=force)
        all_cached = not plan.misses()
        if not dry_run and all_cached and session.verbosity < Verbosity.VERBOSE:
            with ex:  # nothing to build or draw: the progress display (and rich) is never loaded
                summary = runner.run(plan, executor=ex)  # its pins are reads too: a replay must find them as left
    if dry_run:
        from cli.render import plan_json, print_plan

        if fmt == "json":
            typer.echo(json.dumps(plan_json(plan, runner.store.location), indent=2))
        else:
            print_plan(plan)
        return
    hidden = ""
    if summary is None:
        from cli.progress import RichEvents
        from cli.render import print_plan_lines

        with ex, RichEvents(verbosity=session.verbosity) as events:
            if session.verbosity >= Verbosity.VERBOSE:
                print_plan_lines(plan, events.console)
            summary = runner.run(plan, events, executor=ex)
        hidden = events.hidden_warnings_note()
    out = (
        f"{len(summary.computed)} built, {len(summary.reused)} reused from another process, "
        f"{len(summary.hits)} cached; store {runner.store.location}\n"
    )
    # one per scene, so printed under -q too
    err = "".join(f"WARNING {line}\n" for line in runner.scene_summaries(plan)) + (f"{hidden}\n" if hidden else "")
    typer.echo(out, nl=False)
    typer.echo(err, nl=False, err=True)
    if all_cached and not force and session.verbosity < Verbosity.VERBOSE:
        _remember(session, runner, reads, out, err)


@app.command()
def status(ctx: typer.Context, set_: SetOpt = None, fmt: FormatOpt = "table") -> None:
    """Table of stages x scenes: how many recordings each stage has built."""
    from cli.render import console, print_status, status_grid, status_json
    from pipeline.plan_reads import recording

    _check_format(fmt)
    session = _session(ctx, set_)
    with recording() as reads:
        runner = session.runner()
        grid = status_grid(runner)
    if fmt == "json":
        out = json.dumps(status_json(grid), indent=2) + "\n"
    else:
        with console.capture() as drawn:  # drawn for this terminal, as printing would
            print_status(grid)
        out = drawn.get()
    typer.echo(out, nl=False)
    _remember(session, runner, reads, out)  # a scene's error too is a function of what planning read


#: the arguments of the process's own command line, set by :func:`main` (None under typer's test runner)
_INVOCATION: list[str] | None = None


def _remember(session: Session, runner: Runner, reads: PlanReads, out: str, err: str = "") -> None:
    """Keep this answer for an identical rerun (pipeline.rerun_memo), where one can vouch for it."""
    if _INVOCATION is None or runner.store.remote:  # an object store's entries are no files to stat here
        return
    from pipeline.rerun_memo import remember

    reads.add_files(session.plugin_sources())
    remember(_INVOCATION, reads, out, err)


@app.command()
def init(
    ctx: typer.Context,
    demo: Annotated[bool, typer.Option("--demo", help="Point scenes A..E at the built-in simulator's recordings.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing hyperdcm.toml.")] = False,
) -> None:
    """Write a hyperdcm.toml in the current directory."""
    from pipeline.errors import ConfigError
    from pipeline.template import project_template

    s = ctx.obj
    path = s.config_path or Path("hyperdcm.toml")
    named = f"--config {path}" if s.config_path else str(path)
    if path.is_dir():  # --force would not help: it replaces a file, never a folder
        raise ConfigError(f"{named}: is a directory; name the config file to write, e.g. {path / 'hyperdcm.toml'}")
    if path.exists() and not force:
        raise ConfigError(f"{path} exists; pass --force to overwrite it")
    if not path.parent.is_dir():
        raise ConfigError(f"{named}: its folder {path.parent} does not exist; create it first, or name a config in an existing folder")
    text = project_template(demo=demo, registry=s.registry)
    try:
        from pipeline.temporaries import write_atomic

        # whole or not at all: `init --force` killed midway must not leave a truncated config that loads as no scenes
        write_atomic(path, lambda f: f.write(text.encode("utf-8")))
    except OSError as exc:  # a read-only project folder, a full disk: the store's advice would not fit
        raise ConfigError(f"{path}: cannot write the config ({exc.strerror or exc}); run init in a folder you can write to, or pass --config PATH") from None
    typer.echo(f"wrote {path}")


@config_app.command("show")
def config_show(
    ctx: typer.Context,
    fmt: Annotated[str, typer.Option("--format", help="toml or json")] = "toml",
    set_: SetOpt = None,
) -> None:
    """Print the resolved config: the file, overrides applied, every default filled in."""
    import tomli_w

    from cli.choices import one_of

    one_of(fmt, ("toml", "json"))
    runner = _session(ctx, set_).runner()
    cfg = runner.config.config.model_dump(mode="json", exclude={"stages"})
    cfg["store"]["path"] = runner.store.location
    cfg["stages"] = runner.resolved_configs()
    typer.echo(json.dumps(cfg, indent=2) if fmt == "json" else tomli_w.dumps(_drop_none(cfg)))


def _drop_none(d: object) -> object:
    # TOML has no null: an unset optional is simply absent
    if isinstance(d, dict):
        return {k: _drop_none(v) for k, v in d.items() if v is not None}
    if isinstance(d, list):
        return [_drop_none(v) for v in d]
    return d




#: exit status of an unexpected exception (sysexits' EX_SOFTWARE)
EXIT_INTERNAL = 70
_KEEP_TRACEBACKS = 20


def _save_traceback() -> Path | None:
    """Write the current exception's traceback under the state dir; the newest few are kept."""
    import os
    import time
    import traceback

    from pipeline.filehash import default_state_dir

    try:
        folder = default_state_dir() / "errors"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{os.getpid()}.txt"
        path.write_text(f"hyperdcm-pipe {' '.join(sys.argv[1:])}\n\n{traceback.format_exc()}")
        for old in sorted(folder.glob("*.txt"))[:-_KEEP_TRACEBACKS]:
            old.unlink(missing_ok=True)
        return path
    except OSError:
        return None


def _from_interrupt(exc: BaseException) -> bool:
    seen: set[int] = set()
    link: BaseException | None = exc
    while link is not None and id(link) not in seen:
        if isinstance(link, KeyboardInterrupt):
            return True
        seen.add(id(link))
        link = link.__cause__ or link.__context__
    return False


def _say_interrupted() -> None:
    typer.echo("interrupted; finished entries are kept and the next run resumes from them", err=True)
    sys.exit(130)


def _one_line_warnings(python_form: Any) -> Any:
    """A ``warnings.showwarning`` printing our own warnings as one ``warning:`` line, like every other message;
    a library's keep Python's form (``python_form``)."""
    ours = Path(__file__).resolve().parents[1]

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int, file: Any = None, line: str | None = None) -> None:
        if "site-packages" not in filename and Path(filename).resolve().is_relative_to(ours):
            typer.echo(f"warning: {message}", err=True)
        else:
            python_form(message, category, filename, lineno, file, line)

    return show


def main() -> None:
    import os
    import warnings

    warnings.showwarning = _one_line_warnings(warnings.showwarning)

    if os.environ.get("_HYPERDCM_PIPE_COMPLETE"):  # a TAB press asks for completions (the script's call)
        from typer.completion import completion_init

        completion_init()  # registers typer's bash/zsh/fish/powershell completers with click
    global _INVOCATION
    _INVOCATION = sys.argv[1:]
    try:
        app(prog_name="hyperdcm-pipe")
    except HyperdcmError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        _say_interrupted()
    except SystemExit as exc:
        if _from_interrupt(exc):  # typer turns Ctrl-C into a silent exit 130
            _say_interrupted()
        raise
    except Exception as exc:  # a bug or a failure nobody foresaw: one line here, the traceback kept for the report
        machine = (environment_failure(exc) if isinstance(exc, OSError) else None) or path_failure(exc)
        if machine is not None:
            typer.echo(f"error: {machine}", err=True)
            sys.exit(machine.exit_code)
        if os.environ.get("HYPERDCM_DEBUG"):
            raise
        saved = _save_traceback()
        where = f"its traceback is in {saved}" if saved else "its traceback could not be saved"
        typer.echo(
            f"error: unexpected {type(exc).__name__}: {exc}\n"
            f"  This is a bug in hyperdcm-pipe or a failure it does not handle yet; {where} "
            "(HYPERDCM_DEBUG=1 prints it here). Finished entries are kept; the next run resumes from them.",
            err=True,
        )
        sys.exit(EXIT_INTERNAL)


if __name__ == "__main__":
    main()
