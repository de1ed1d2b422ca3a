"""Answer a repeated ``run`` or ``status`` from a record of its last answer, without planning again.

A fully cached ``run`` and ``status`` print a pure function of what they
read: the config, the recordings' identities, glob matches and store
entries (:mod:`pipeline.plan_reads`), the code, and the command line. When
such a command succeeds, the CLI stores its output together with those
reads, keyed by the invocation (arguments, working directory, the
environment variables that steer it, whether stdout is a terminal, its
width and its encoding). The next identical invocation re-stats the reads
and, when nothing changed and the code is the same, prints the stored output
and exits, in a fraction of the time it takes to import the config models
and plan. Anything changed, missing or unreadable falls through to the full
command, which writes a fresh record.

The code is fingerprinted when the process starts (:func:`replay`), before
any of it is imported, and a record is only kept by such a process: code
saved while the command ran is then newer than its fingerprint. The modules
the command loaded from outside the interpreter's folders (plugins, the
modules they import, namespace packages) are recorded as reads too, and a
command that loaded one saved after it started keeps no record. A read file
that changed after the start, or within a clock tick before it, is kept as
never matching (:meth:`PlanReads.mark_racy`): a stat cannot tell a change
within its own tick.

Records live in the state directory beside the file-digest table (stat
identities mean nothing on another machine), one JSON file per
invocation and machine. A command that read anything on a network file
system (NFS, SMB, Ceph, Lustre, FUSE mounts) keeps no record: such a client
may return a stat from its attribute cache for up to a minute after another
machine changed the file. ``HYPERDCM_NO_RERUN_MEMO=1`` turns replay and recording off.
Standard library only: this runs before typer, pydantic or the stages load.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import shutil
import socket
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from pipeline.filehash import default_state_dir
from pipeline.plan_reads import PlanReads, racy, unchanged

#: bump when the record's layout or the meaning of its fields changes
MEMO_FORMAT = 2
DISABLE_ENV = "HYPERDCM_NO_RERUN_MEMO"
#: beyond HYPERDCM_*: what changes which code runs, where files are, or how output is drawn
_STEERING_ENV = (
    "HOME", "XDG_CACHE_HOME", "PYTHONPATH", "NO_COLOR", "FORCE_COLOR", "TERM", "COLUMNS", "LINES",
    "COLORTERM", "TTY_COMPATIBLE",  # rich reads both when it decides how a table is drawn
)
#: the project's own packages: their sources are the stages, schemas and keys a record was made with
_PROJECT_ROOT = Path(__file__).resolve().parents[1]


#: the distribution's top-level packages (pyproject's [tool.setuptools.packages.find] include)
_OWN_PACKAGES = (
    "cli", "continual", "evaluation", "exporting", "hyperbolic", "pipeline", "policies", "reporting",
    "schemas", "sim", "stages", "study", "training",
)


def _packages() -> list[Path]:
    """The project's package folders: in a checkout every package in it (the tests' toy stages too);
    installed, only its own, since the root is then site-packages, whose 25 000 files of other
    distributions made the fingerprint slower than planning (the sys.path listings cover them)."""
    if _PROJECT_ROOT.name not in ("site-packages", "dist-packages"):
        return sorted(p for p in _PROJECT_ROOT.iterdir() if (p / "__init__.py").is_file())
    return [p for p in (_PROJECT_ROOT / name for name in _OWN_PACKAGES) if (p / "__init__.py").is_file()]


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
                    try:  # the whole identity: an in-place edit whose mtime was set back still moves the ctime
                        st = os.stat(os.path.join(folder, name))
                        ident = f"{st.st_dev}\0{st.st_ino}\0{st.st_size}\0{st.st_mtime_ns}\0{st.st_ctime_ns}"
                    except OSError:  # gone while walked, or a dangling link (Emacs' lock ".#stage.py")
                        ident = "missing"
                    h.update(f"{folder}/{name}\0{ident}\n".encode("utf-8", "surrogateescape"))
    for entry in sys.path:  # site-packages: installing or removing a distribution changes its listing
        try:
            h.update(f"{entry}\0{os.stat(entry).st_mtime_ns}\n".encode("utf-8", "surrogateescape"))
        except OSError:
            continue
    return h.hexdigest()


#: the code's fingerprint as this process started, and when (taken by the first :func:`replay`)
_code_at_start: str | None = None
_started_ns = 0


def _start_fingerprint() -> str:
    global _code_at_start, _started_ns
    if _code_at_start is None:
        _started_ns = time.time_ns()
        _code_at_start = code_fingerprint()
    return _code_at_start


def _interpreter_dirs() -> tuple[str, ...]:
    """The standard library's folders and site-packages: the Python version and the fingerprint's sys.path
    listings stand for them. Not the whole prefix: a project may live below ``/usr/local`` or a conda root."""
    import sysconfig  # only the full command keeps a record: a replay never pays for this import

    paths = sysconfig.get_paths()
    return tuple(os.path.join(os.path.realpath(paths[k]), "") for k in ("stdlib", "platstdlib", "purelib", "platlib") if k in paths)


def _loaded_sources() -> tuple[list[str], list[str]]:
    """Files of the modules loaded now, outside the interpreter's folders: (all of them, those the project's
    packages do not hold: plugins, what they import, namespace packages, which no ``__init__.py`` finds)."""
    interpreter = _interpreter_dirs()
    project = tuple(os.path.join(os.path.realpath(p), "") for p in _packages())
    loaded, outside = set(), set()
    for module in list(sys.modules.values()):
        name = getattr(module, "__file__", None)
        if not isinstance(name, str) or not os.path.isabs(name):
            continue
        real = os.path.realpath(name)
        if not real.startswith(interpreter):
            loaded.add(name)
            if not real.startswith(project):  # the project's are in the code fingerprint
                outside.add(name)
    return sorted(loaded), sorted(outside)


def _saved_since_start(paths: Sequence[str]) -> bool:
    """True when one of ``paths`` changed after (or within a clock tick of) the start's fingerprint."""
    for p in paths:
        try:
            ctime = os.stat(p).st_ctime_ns
        except OSError:
            continue  # gone: recorded as missing, which the next call notices if it comes back
        if racy(ctime, _started_ns):  # after the start, or too close before it to tell
            return True
    return False


def invocation_key(argv: Sequence[str]) -> str:
    """One invocation: its arguments, where it runs, the environment that steers it, how stdout is drawn."""
    env = {k: v for k, v in os.environ.items() if k.startswith("HYPERDCM_") or k in _STEERING_ENV}
    tty = sys.stdout.isatty()
    width = shutil.get_terminal_size().columns if tty else 0
    # a table drawn for UTF-8 does not encode to ASCII or Latin-1 (PYTHONIOENCODING, LANG), where rich draws another
    encoding = [str(getattr(sys.stdout, "encoding", "")).lower(), str(getattr(sys.stdout, "errors", ""))]
    body = json.dumps(
        {
            "format": MEMO_FORMAT, "argv": list(argv), "cwd": os.getcwd(), "env": env, "tty": tty, "width": width, "encoding": encoding,
            # a home folder shared by several machines holds one state folder: a record is this machine's only
            "host": socket.gethostname(),
        },
        sort_keys=True,
    )
    return hashlib.sha256(body.encode()).hexdigest()


def _record_path(key: str) -> Path:
    return default_state_dir() / "rerun" / key[:2] / f"{key}.json"


def enabled() -> bool:
    return os.environ.get(DISABLE_ENV, "") in ("", "0")


def remember(argv: Sequence[str], reads: PlanReads, stdout: str, stderr: str = "") -> None:
    """Store an invocation's output with what it read (best effort: a record that cannot be written is skipped).

    Only a process whose code was fingerprinted at its start (by :func:`replay`) keeps one.
    """
    if not enabled() or _code_at_start is None:
        return
    tmp: Path | None = None
    try:
        loaded, plugins = _loaded_sources()
        if _saved_since_start(loaded):
            return  # what ran may be the older code: a record would vouch for the newer
        reads.add_files(plugins)
        if _on_network_file_system(reads):
            return  # another machine's change may not show in this one's stat for up to a minute
        reads.mark_racy(_started_ns)  # every read came after the start
        path = _record_path(invocation_key(argv))
        record = {"format": MEMO_FORMAT, "code": _code_at_start, "reads": reads.to_dict(), "stdout": stdout, "stderr": stderr}
        # a token of its own: processes on two machines sharing a home folder can have one pid
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(6).hex()}")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(record))
        os.replace(tmp, path)  # a concurrent reader sees the old record or the new one, never half
    except OSError:  # best effort: a state folder that is a file, or read-only, costs the memo, never the command
        if tmp is not None:
            with contextlib.suppress(OSError):  # missing_ok covers only FileNotFoundError, not "a file is in the way"
                tmp.unlink(missing_ok=True)


#: file system types whose clients cache what stat returns (NFS's attribute cache holds it for up to 60 s by
#: default), or that other machines write to behind this one's back
NETWORK_FS_TYPES = frozenset(
    {"nfs", "nfs4", "cifs", "smb3", "smbfs", "9p", "ceph", "lustre", "glusterfs", "gpfs", "beegfs", "afs", "ocfs2", "gfs2"}
)


#: the mount table :func:`network_devices` reads (Linux; absent elsewhere)
MOUNT_TABLE = Path("/proc/self/mountinfo")


def network_devices(mountinfo: str | None = None) -> set[int]:
    """``st_dev`` of every mounted network file system (Linux ``/proc/self/mountinfo``; empty elsewhere).

    A FUSE file system counts too (sshfs, s3fs, rclone, gcsfuse, juicefs): it is most often a remote one."""
    if mountinfo is None:
        try:
            # errors="replace": the table holds mount points' bytes as they are (a USB stick's Latin-1 label), and
            # a UnicodeDecodeError here escaped remember() after the command had printed its answer
            mountinfo = MOUNT_TABLE.read_text(errors="replace")
        except OSError:
            return set()
    devices = set()
    for line in mountinfo.splitlines():
        fields, sep, rest = line.partition(" - ")
        parts, kind = fields.split(), rest.split()
        if not sep or len(parts) < 3 or not kind or ":" not in parts[2]:
            continue
        fs_type = kind[0]
        if fs_type in NETWORK_FS_TYPES or fs_type == "fuse" or fs_type.startswith("fuse."):
            major, _, minor = parts[2].partition(":")
            if major.isdigit() and minor.isdigit():
                devices.add(os.makedev(int(major), int(minor)))
    return devices


def _fixed_prefix(pattern: str) -> str:
    parts = []
    for part in pattern.split(os.sep):
        if glob.has_magic(part):
            break
        parts.append(part)
    return os.sep.join(parts) or "."


def _device_of(path: str) -> int | None:
    """``st_dev`` of ``path``, or of its nearest ancestor that exists: a file missing on NFS may be there on the
    server already, and whether it is shows through the same attribute cache as its folder's."""
    p = Path(path).absolute()
    for candidate in (p, *p.parents):
        try:
            return os.stat(candidate).st_dev
        except (OSError, ValueError):
            continue
    return None


def _on_network_file_system(reads: PlanReads) -> bool:
    """True when any file, pattern or folder ``reads`` looked at, there or missing, lies on a network file system."""
    remote = network_devices()
    if not remote:
        return False
    # a pattern's folder is the part before its first wildcard ("data/*/x.mcap" -> "data")
    folders = [*reads.listings, *(_fixed_prefix(p) for p in reads.globs)]
    for name, ident in reads.files.items():
        if (ident[0] if ident is not None else _device_of(name)) in remote:
            return True
    return any(_device_of(folder) in remote for folder in folders)


def replay(argv: Sequence[str]) -> bool:
    """Print the stored output of this invocation and return True when it is still the answer; else False."""
    if not enabled():
        return False
    try:
        code = _start_fingerprint()
        record = json.loads(_record_path(invocation_key(argv)).read_text())
        if record.get("format") != MEMO_FORMAT or record.get("code") != code:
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
