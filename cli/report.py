"""`hyperdcm-pipe report RUNS... --out DIR`: the study report from training runs' result files.

Mount in :mod:`cli.app`::

    from cli.report import report
    app.command("report")(report)

RUNS are run directories, folders of them (``<store>/runs``), or run ids
(unique prefixes) looked up in the store; with none, every run in the store
is reported. The store (for run ids and the embedding map) is the one of
``--artifacts`` / the project config; failing that, the store the run
directories live in (``<store>/runs/<id>``). Nothing heavy is imported until
the command runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

if TYPE_CHECKING:
    from pipeline.store import ArtifactStore


def _store_of(ctx: typer.Context) -> ArtifactStore | None:
    """The session's store, if it has been created; None otherwise."""
    session = ctx.obj
    if session is None:
        return None
    store = session.store()
    return store if store.exists() else None


def _store_around(paths: list[Path]) -> ArtifactStore | None:
    """The store a run directory was written into (its runs work area holds it, or is it)."""
    from pipeline.store import store_holding
    from training.run_dir import RUNS_DIR

    for p in paths:
        store = store_holding(p, RUNS_DIR)
        if store is not None:
            return store
    return None


def resolve_runs(names: list[str], store: ArtifactStore | None) -> list[Path]:
    """Paths for the RUNS arguments: existing paths as given, else run ids in the store."""
    from pipeline.errors import HyperdcmError
    from training.run_dir import find_run, runs_root

    if not names:
        if store is None or not runs_root(store).is_dir():
            raise HyperdcmError("no runs given and no store with runs found; pass run directories (RUNS...) or --artifacts DIR")
        return [runs_root(store)]
    out = []
    for n in names:
        p = Path(n)
        if p.exists() or store is None:
            out.append(p)
        else:
            out.append(find_run(store, n).path)
    return out


def report(
    ctx: typer.Context,
    runs: Annotated[Optional[list[str]], typer.Argument(help="Run directories, <store>/runs, or run ids; default: every run in the store.", show_default=False)] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for REPORT.md, REPORT.html and figures/.")] = Path("report"),
    no_store: Annotated[bool, typer.Option("--no-store", help="Do not read the artifact store's entries (no embedding map); its runs are still found.")] = False,
    figure_format: Annotated[str, typer.Option("--figure-format", help="Comma-separated: png, svg, pdf. PNG is always written (the pages show it); SVG/PDF for papers and slides.")] = "png,svg",
) -> None:
    """Write the study report (Table I/II analogs, figures, provenance) from training runs' result files."""
    import sys
    import time

    from reporting import write_report
    from reporting.style import parse_formats

    try:
        formats = parse_formats(figure_format)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--figure-format") from None
    t0 = time.perf_counter()
    names = list(runs or [])
    # the store still names the runs (ids, or all of them when none are given); --no-store only keeps
    # the report from reading its entries (the embedding map), and run directories need no store at all
    listing = None if (no_store and names and all(Path(n).exists() for n in names)) else _store_of(ctx)
    paths = resolve_runs(names, listing)
    store = None if no_store else listing or _store_around(paths)
    md = write_report(paths, out, store=store, provenance={"command": " ".join(["hyperdcm-pipe", *sys.argv[1:]])}, figure_formats=formats)
    typer.echo(f"wrote {md} and {md.with_name('REPORT.html')} ({time.perf_counter() - t0:.1f} s)")
