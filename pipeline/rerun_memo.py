"""Answer a repeated ``run`` or ``status`` from a record of its last answer, without planning again.

A fully cached ``run`` and ``status`` print a pure function of what they
read: the config, the recordings' identities, glob matches and store
entries (:mod:`pipeline.plan_reads`), the code, and the command line. When
such a command succeeds, the CLI stores its output together with those
reads, keyed by the invocation (arguments, working directory, the
environment variables that steer it, whether stdout is a terminal and its
width). The next identical invocation re-stats the reads and, when nothing
changed and the code is the same, prints the stored output and exits, in
a fraction of the time it takes to import the config models and plan.
Anything changed, missing or unreadable falls through to the full command,
which writes a fresh record.

Records live in the state directory beside the file-digest table (stat
identities mean nothing on another machine), one JSON file per
invocation. ``HYPERDCM_NO_RERUN_MEMO=1`` turns replay and recording off.
Standard library only: this runs before typer, pydantic or the stages load.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.filehash import default_state_dir
from pipeline.plan_reads import PlanReads, unchanged

#: bump when the record's layout or the meaning of its fields changes
MEMO_FORMAT = 1
DISABLE_ENV = "HYPERDCM_NO_RERUN_MEMO"
#: beyond HYPERDCM_*: what changes which code runs, where files are, or how output is drawn
_STEERING_ENV = ("HOME", "XDG_CACHE_HOME", "PYTHONPATH", "NO_COLOR", "FORCE_COLOR", "TERM", "COLUMNS", "LINES")
#: the project's own packages: their sources are the stages, schemas and keys a record was made with
_PROJECT_ROOT = Path(__file__).resolve().parents[1]


def _packages() -> list[Path]:
    return sorted(p for p in _PROJECT_ROOT.iterdir() if (p / "__init__.py").is_file())


def code_fingerprint() -> str:
    """Identity of the code that would answer: every project source file, the installed packages, Python.

    An edited stage, a bumped schema version or a ``pip install`` changes it.
    """
    h = hashlib.sha256(f"{sys.version}\0{sys.executable}\n".encode("utf-8", "surrogateescape"))
    for pkg in _packages():
        for folder, dirs, files in os.walk(pkg):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__")
            for name in sorted(files):
                if name.endswith(".py"):
                    st = os.stat(os.path.join(folder, name))
                    h.update(f"{folder}/{name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode("utf-8", "surrogateescape"))
    for entry in sys.path:  # site-packages: installing or removing a distribution changes its listing
        try:
            h.update(f"{entry}\0{os.stat(entry).st_mtime_ns}\n".encode("utf-8", "surrogateescape"))
        except OSError:
            continue
    return h.hexdigest()


def invocation_key(argv: Sequence[str]) -> str:
    """One invocation: its arguments, where it runs, the environment that steers it, how stdout is drawn."""
    env = {k: v for k, v in os.environ.items() if k.startswith("HYPERDCM_") or k in _STEERING_ENV}
    tty = sys.stdout.isatty()
    width = shutil.get_terminal_size().columns if tty else 0
    body = json.dumps(
        {"format": MEMO_FORMAT, "argv": list(argv), "cwd": os.getcwd(), "env": env, "tty": tty, "width": width},
        sort_keys=True,
    )
    return hashlib.sha256(body.encode()).hexdigest()


def _record_path(key: str) -> Path:
    return default_state_dir() / "rerun" / key[:2] / f"{key}.json"


def enabled() -> bool:
    return os.environ.get(DISABLE_ENV, "") in ("", "0")


def remember(argv: Sequence[str], reads: PlanReads, stdout: str, stderr: str = "") -> None:
    """Store an invocation's output with what it read (best effort: a record that cannot be written is skipped)."""
    if not enabled():
        return
    path = _record_path(invocation_key(argv))
    record = {"format": MEMO_FORMAT, "code": code_fingerprint(), "reads": reads.to_dict(), "stdout": stdout, "stderr": stderr}
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(record))
        os.replace(tmp, path)  # a concurrent reader sees the old record or the new one, never half
    except OSError:
        tmp.unlink(missing_ok=True)


def replay(argv: Sequence[str]) -> bool:
    """Print the stored output of this invocation and return True when it is still the answer; else False."""
    if not enabled():
        return False
    try:
        record = json.loads(_record_path(invocation_key(argv)).read_text())
        if record.get("format") != MEMO_FORMAT or record.get("code") != code_fingerprint():
            return False
        if not unchanged(PlanReads.from_dict(record["reads"])):
            return False
        out, err = str(record["stdout"]), str(record["stderr"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False  # no record, or one this version cannot read: the full command answers
    sys.stdout.write(out)
    sys.stdout.flush()
    if err:
        sys.stderr.write(err)
    return True
