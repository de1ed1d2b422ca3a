"""The export folder: written beside ``--out`` and moved into place when whole, and ``export.json`` saying what was exported.

An export is written into a hidden sibling (``.<name>.partial-<host>-<pid>-<rand>``)
and renamed onto ``--out`` only after its last file (``export.json``), so a
killed or failed export never leaves ``--out`` holding part of a dataset that
reads as the whole of it (a Parquet folder with some of its parts, an HF
folder without some rows). A sibling left by a killed export is removed by the
next export to the same folder, after a whole export among them is put back on
``--out`` if a kill left none there.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import uuid
from pathlib import Path
from typing import Any

from pipeline.current import SceneEntries
from pipeline.errors import ConfigError
from pipeline.locks import pid_alive

RECEIPT = "export.json"
_PARTIAL = "partial"
_OLD = "old"


def unwritable(out: Path, exc: OSError) -> ConfigError:
    return ConfigError(f"--out {out}: cannot write the export there ({exc.strerror or exc}); name a folder on a writable filesystem")


def _sibling(out: Path, kind: str) -> Path:
    return out.parent / f".{out.name}.{kind}-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def _remove_abandoned(out: Path) -> None:
    """Siblings of ``out`` that an export killed on this host left behind (a live one's are kept).

    Killed between :func:`publish`'s two renames, an export leaves no ``out`` at all: its finished folder
    (holding its receipt) and the earlier export beside it. The finished one is moved onto ``out``, else the
    earlier one back, before the rest is removed: neither is lost, whatever the next export does.
    """
    host = socket.gethostname()
    dead: dict[str, list[Path]] = {_PARTIAL: [], _OLD: []}
    for kind in dead:
        for p in sorted(out.parent.glob(f".{out.name}.{kind}-*")):
            try:
                owner, pid, _ = p.name[len(f".{out.name}.{kind}-") :].rsplit("-", 2)
                if owner == host and not pid_alive(int(pid)) and p.is_dir() and not p.is_symlink():
                    dead[kind].append(p)
            except ValueError:  # not a name this module writes
                continue
    if not out.exists():
        whole = [p for p in dead[_PARTIAL] if (p / RECEIPT).is_file()] or dead[_OLD]
        if whole:
            os.rename(whole[0], out)
            dead[_PARTIAL if whole[0] in dead[_PARTIAL] else _OLD].remove(whole[0])
    for p in dead[_PARTIAL] + dead[_OLD]:
        shutil.rmtree(p, ignore_errors=True)


def prepare(out: Path, force: bool) -> Path:
    """Check ``--out`` and return the fresh folder to write the export into; :func:`publish` moves it onto ``out``."""
    if out.is_symlink():  # the final rename would replace the link, not fill what it points to
        raise ConfigError(f"--out {out}: is a symbolic link; name the folder itself")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: is a file; name a new or empty folder")
    if out.exists() and any(out.iterdir()):
        earlier = (out / RECEIPT).is_file()
        if not force:
            # --force is offered only where it would be taken: over an earlier export
            fix = "pass --force to replace it" if earlier else "move this one away yourself"
            what = "holds an earlier export" if earlier else "is not empty"
            raise ConfigError(f"--out {out}: {what}; name a new folder, or {fix}")
        # --force deletes the folder: only one this command wrote, never a project or a home directory named by mistake
        if not earlier:
            raise ConfigError(
                f"--out {out}: holds no {RECEIPT}, so it is not an earlier export and --force does not replace it; "
                "name a new folder, or move this one away yourself"
            )
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        _remove_abandoned(out)
        staging = _sibling(out, _PARTIAL)
        staging.mkdir()
    except (FileExistsError, NotADirectoryError):
        raise ConfigError(f"--out {out}: a folder above it is a file; name a folder whose parents are folders") from None
    except OSError as exc:
        raise unwritable(out, exc) from None
    return staging


def publish(staging: Path, out: Path) -> None:
    """Move the finished export in ``staging`` onto ``out`` (an earlier export there is replaced)."""
    old = None
    try:
        if out.is_dir() and any(out.iterdir()):  # prepare allowed this only for --force over an earlier export
            old = _sibling(out, _OLD)
            os.rename(out, old)
        os.replace(staging, out)  # rename(2) replaces an empty directory in one step
    except OSError as exc:
        if old is not None and not out.exists():
            os.rename(old, out)  # put the earlier export back rather than leave nothing
        raise unwritable(out, exc) from None
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def discard(staging: Path) -> None:
    shutil.rmtree(staging, ignore_errors=True)


def write_receipt(out: Path, fmt: str, entries: SceneEntries, stages: list[str], extra: dict[str, Any] | None = None) -> None:
    """Which entries (keys) the export read, so a reader can tell configurations apart."""
    body = {
        "format": fmt,
        "scene": entries.scene,
        "stages": {s: [{"key": e.key, "recording": (e.manifest.get("unit") or {}).get("recording")} for e in entries.built[s]] for s in stages},
        **(extra or {}),
    }
    (out / RECEIPT).write_text(json.dumps(body, indent=2) + "\n")
