"""`hyperdcm-pipe cache ls | show | verify | gc`."""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from typing import Annotated, Optional

import typer

cache_app = typer.Typer(help="Inspect, verify and clean the artifact store.", no_args_is_help=True)


@cache_app.command("ls")
def ls(
    ctx: typer.Context,
    stage: Annotated[Optional[str], typer.Option("--stage", help="Only this stage.")] = None,
    fmt: Annotated[str, typer.Option("--format", help="table, or json (one document; on an error stdout stays empty; see the README).")] = "table",
    current: Annotated[bool, typer.Option("--current", help="Only the entries the current config reaches (what `export` reads); others may be superseded.")] = False,
    paths: Annotated[bool, typer.Option("--paths", help="Print each entry's data folder, one per line (a dataset for pandas, polars, duckdb, HF datasets).")] = False,
    scene: Annotated[Optional[list[str]], typer.Option("--scene", "-s", help="With --current: only these scenes.")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="With --current: config overrides, as for run.")] = None,
) -> None:
    """Every committed entry with its size, rows and what it was built from."""
    from rich.markup import escape
    from rich.table import Table

    from cli.progress import human_bytes
    from cli.render import stdout_console
    from pipeline.store import Entry

    if stage is not None and stage not in ctx.obj.registry.names:  # a typo, or a path such as ../..
        from pipeline.errors import UnknownStageError

        raise UnknownStageError(f"--stage {stage!r}: unknown stage; known: {', '.join(ctx.obj.registry.names)}")
    from cli.choices import one_of

    one_of(fmt, ("table", "json"))
    if paths and fmt == "json":
        raise typer.BadParameter("--paths prints folders, --format json a document; give one of them", param_hint="--paths")
    if (scene or set_) and not current:
        raise typer.BadParameter("--scene and --set choose the config of --current; add --current", param_hint="--scene/--set")
    rows = []
    damaged = []
    if current:
        from pipeline.current import plan_current

        ctx.obj.overrides = list(set_ or [])
        runner = ctx.obj.runner()
        store = runner.store
        nodes = plan_current(runner, scene)
        listed = [n.entry for n in nodes if n.status == "HIT" and n.entry is not None and (stage is None or n.stage == stage)]
    else:
        store = ctx.obj.store()
        listed = list(store.iter_entries(stage))
    for e in listed:
        if isinstance(e, Entry):
            unit = e.manifest.get("unit") or {}
            rows.append(
                {
                    "stage": e.stage,
                    "key": e.key,
                    "scene": unit.get("scene", ""),
                    "recording": unit.get("recording", ""),
                    "rows": e.num_rows,
                    "bytes": e.size_bytes,
                    "created": e.manifest.get("created", ""),
                    "path": e.location,
                    "data": e.data_location,
                }
            )
        else:
            damaged.append(str(e))
    if fmt == "json":
        body = {"store": store.location, "current": current, "entries": rows, "damaged": damaged}
        typer.echo(json.dumps(body, indent=2))
        return
    if paths:
        for r in rows:
            typer.echo(r["data"])
        return
    from cli.render import aligned_columns, into_pipe

    columns = ("stage", "key", "scene", "recording", "rows", "size", "created")
    cells = [[r["stage"], r["key"][:12], r["scene"], r["recording"], str(r["rows"]), human_bytes(r["bytes"]), r["created"][:19]] for r in rows]
    total = f"{len(rows)} entries, {human_bytes(sum(r['bytes'] for r in rows))}"
    if into_pipe():  # every cell whole on one line per entry, for `| grep` and `> file`, and fast on large stores
        typer.echo(f"artifact store {store.location}" + (" (current config)" if current else ""))
        typer.echo(aligned_columns(list(columns), cells, right=frozenset({4, 5})))
        typer.echo(total)
        for d in damaged:
            typer.echo(f"damaged {d}")
        return
    # names and paths are the user's and printed as they are: "run[1].mcap" is no markup for rich to eat
    table = Table(title=f"artifact store {escape(store.location)}" + (" (current config)" if current else ""))
    for col in columns:
        # on a narrow terminal a cell wraps or folds onto more lines, never cut to "…"
        table.add_column(col, justify="right" if col in ("rows", "size") else "left", overflow="fold")
    for c in cells:
        table.add_row(*[escape(v) for v in c])
    console = stdout_console()
    console.print(table)
    console.print(total)
    for d in damaged:
        console.print(f"[red]damaged[/] {escape(d)}")


@cache_app.command("show")
def show(ctx: typer.Context, key: Annotated[str, typer.Argument(help="Key or unique prefix (>= 4 hex digits).")]) -> None:
    """The manifest of one entry: provenance, config, inputs, files, counters."""
    entry = ctx.obj.store().find(key)
    typer.echo(json.dumps({"path": entry.location, **entry.manifest}, indent=2, sort_keys=True))


@cache_app.command("verify")
def verify(
    ctx: typer.Context,
    keys: Annotated[Optional[list[str]], typer.Argument(help="Keys or prefixes; default every entry.")] = None,
    keep: Annotated[bool, typer.Option("--keep-damaged", help="Report only; leave damaged entries in place.")] = False,
) -> None:
    """Re-hash every part file against its manifest. Damaged entries are taken out
    of the store (moved to .trash); entries built from them keep their sound bytes
    and are marked, so the next `run` rebuilds both."""
    from pipeline.errors import CorruptEntryError
    from pipeline.store import Entry

    store = ctx.obj.store()
    if keys:
        targets: list = []
        for k in keys:
            try:
                targets.append(store.find(k))
            except CorruptEntryError:
                # its manifest is unreadable: find's advice is to run verify, which is this command,
                # so the damaged entry itself is the target (reported, moved out, traced like any other)
                unreadable = [e for e in store.iter_entries() if not isinstance(e, Entry) and e.key.startswith(k)]
                if len(unreadable) != 1:
                    raise
                targets.append(unreadable[0])
    else:
        targets = list(store.iter_entries())
    from rich.console import Console
    from rich.progress import track

    damaged: list[tuple[str, str]] = []  # (stage, key), moved out only once everything built from them is marked
    for e in track(targets, description="verifying", console=Console(stderr=True), transient=True):
        if not isinstance(e, Entry):  # manifest itself unreadable
            damaged.append((e.stage, e.key))
            typer.echo(f"DAMAGED {e}")
            continue
        problems = store.verify(e)
        if problems:
            damaged.append((e.stage, e.key))
            typer.echo(f"DAMAGED {e.stage}/{e.key}: " + "; ".join(problems))
        elif ctx.obj.verbosity >= 0:  # -q: damaged entries and the summary only
            typer.echo(f"ok      {e.stage}/{e.key[:12]} ({len(e.manifest['files'])} files)")
    bad = [key for _, key in damaged]
    # Entries built from a damaged one keep their own (sound) bytes: they are marked, not moved, and
    # `run` rebuilds them in place from the rebuilt inputs; until then they stay readable.
    downstream = store.built_from(bad) if bad else []
    for e, source in downstream:
        typer.echo(f"REBUILD {e.stage}/{e.key}: built from damaged {source[:12]}")
    if not keep:
        # Marks first, moves second: a verify stopped in between (Ctrl-C, a crash) leaves the damaged
        # entries in place for the next verify to find again. Moved out first, the next verify would
        # find nothing to trace the marks from, and the entries built from the damage would stay hits.
        store.mark_for_rebuild(downstream)
        for stage_name, key in damaged:
            store.quarantine(stage_name, key)
    rebuild = {e.key for e, _ in downstream}
    target_keys = {e.key for e in targets}
    for mark in store.rebuild_marks().values():  # marked by an earlier verify, not rebuilt yet
        if mark.key not in rebuild and mark.key not in bad and (not keys or mark.key in target_keys):
            typer.echo(f"REBUILD {mark.stage}/{mark.key}: built from damaged {mark.source[:12]} (marked earlier)")
            rebuild.add(mark.key)
    checked_ok = len(target_keys - rebuild) - len(bad)
    moved = "" if keep or not bad else "damaged ones moved out"
    marked = "" if keep or not downstream else "those built from them marked"
    done = ", ".join(w for w in (moved, marked) if w)
    typer.echo(
        f"{checked_ok} ok, {len(bad)} damaged"
        + (f", {len(rebuild)} built from damaged ones" if rebuild else "")
        + (f" ({done}; `run` rebuilds them)" if done else "")
    )
    if bad:
        sys.exit(1)


@cache_app.command("gc")
def gc(
    ctx: typer.Context,
    dry_run: Annotated[bool, typer.Option("--dry-run", "-n", help="List what would be removed.")] = False,
    keep_latest: Annotated[int, typer.Option("--keep-latest", min=0, help="Also keep the N newest entries of each stage and recording.")] = 0,
    grace_s: Annotated[float, typer.Option("--grace", min=0.0, help="Never remove entries or staging dirs younger than this (seconds).")] = 3600.0,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Do not ask for confirmation.")] = False,
    ignore_other_projects: Annotated[
        bool, typer.Option("--ignore-other-projects", help="Do not keep what other projects sharing the store last ran.")
    ] = False,
) -> None:
    """Remove entries the project config no longer reaches (data and manifest together),
    dead writers' staging dirs and the trash. Pinned keys (training runs, and the entries
    other projects sharing the store last ran), entries a live lease names (a reader or
    writer in another process or machine) and entries younger than --grace are kept."""
    from datetime import datetime, timezone

    from cli.progress import human_bytes
    from pipeline.errors import ConfigError, HyperdcmError, StoreError
    from pipeline.store import Entry

    runner = ctx.obj.runner()
    store = runner.store
    registry = runner.registry
    # this project's own run pins are left out (its current config decides), other projects' are kept
    live: set[str] = set(store.pinned_keys(exclude_prefix="project-" if ignore_other_projects else runner.project_pin_prefix))
    others = live - store.pinned_keys(exclude_prefix="project-")
    planned_keys: set[str] = set()
    for scene in runner.config.scene_ids():
        try:
            planned = runner.plan(registry.names, [scene]).nodes
            planned_keys.update(n.key for n in planned)
        except (StoreError, ConfigError):
            # an unusable store, or a config typo (e.g. in one scene's [scenes.X.stages] table):
            # which entries are live would be a guess, and a wrong guess deletes paid-for work
            raise
        except HyperdcmError as exc:
            # e.g. a recording missing because its disk is not mounted: the scene's entries would all
            # look unreachable and be deleted, captions and embeddings included. Nothing is removed
            # until every scene plans; a recording that is gone for good is dropped from the config.
            refusal = HyperdcmError(
                f"cache gc: scene {scene} cannot be planned ({exc}), so gc cannot tell which of its entries "
                "the config still reaches and removes nothing; make its recordings readable, or remove them "
                "(or the scene) from the project config if their entries should go, then rerun gc"
            )
            refusal.exit_code = exc.exit_code  # a missing recording still exits 3
            raise refusal from None
    by_unit: dict[tuple, list[Entry]] = defaultdict(list)
    entries = [e for e in store.iter_entries() if isinstance(e, Entry)]
    for e in entries:
        u = e.manifest.get("unit") or {}
        by_unit[(e.stage, u.get("scene"), u.get("recording"))].append(e)
    live |= planned_keys
    others -= planned_keys
    for group in by_unit.values():
        group.sort(key=lambda e: e.manifest.get("created", ""), reverse=True)
        live.update(e.key for e in group[:keep_latest])
    leases = store.leases()
    leased = {k for rec in leases for k in rec.keys}
    now = datetime.now(timezone.utc)
    doomed = []
    held = 0
    for e in entries:
        if e.key in live:
            continue
        created = datetime.fromisoformat(e.manifest.get("created", now.isoformat()))
        if (now - created).total_seconds() < grace_s:
            continue
        if e.key in leased or store.lock(e.key).held_by_other():
            held += 1
            continue
        doomed.append(e)
    staging = store.stale_staging(grace_s)
    size = sum(e.size_bytes for e in doomed)
    for e in doomed:
        typer.echo(f"{'would remove' if dry_run else 'remove'} {e.stage}/{e.key[:12]} {human_bytes(e.size_bytes)}")
    for p in staging:
        typer.echo(f"{'would remove' if dry_run else 'remove'} staging leftover {p.name}")
    note = f" ({held} unreachable ones kept: leased or being written by {len(leases)} live holder(s))" if held else ""
    shared = sum(1 for e in entries if e.key in others)
    if shared:
        note += f" ({shared} kept because other projects sharing this store ran them; --ignore-other-projects removes them)"
    typer.echo(
        f"{len(doomed)} entries ({human_bytes(size)}) and {len(staging)} staging dirs; "
        f"{len(entries) - len(doomed)} entries kept{note}"
    )
    if dry_run or not (doomed or staging):
        if not dry_run:
            store.empty_trash()
            store.prune_leases()
        return
    if not yes:
        if not sys.stdin.isatty():
            typer.echo("error: refusing to delete without confirmation; pass --yes (or --dry-run to look)", err=True)
            sys.exit(2)
        typer.confirm("remove them?", abort=True, err=True)  # the question on stderr: stdout may be piped to a log
    for e in doomed:
        if not store.remove_unless_leased(e.stage, e.key):
            typer.echo(f"kept {e.stage}/{e.key[:12]}: a lease on it appeared while gc ran")
    for p in staging:
        store.remove_leftover(p)
    store.empty_trash()
    store.prune_leases()
