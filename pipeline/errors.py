"""Exception types of hyperdcm-pipe.

Every error a user can cause derives from :class:`HyperdcmError`. Its message
names the file, field or key at fault and says what to do; the CLI prints it
on one line and exits with :attr:`HyperdcmError.exit_code` instead of a
traceback.
"""

from __future__ import annotations


class HyperdcmError(Exception):
    """Base class: a problem the user can fix, with the fix in the message."""

    exit_code: int = 1


class ConfigError(HyperdcmError):
    """The project config, a stage config or a ``--set`` override is invalid."""

    exit_code = 2


class KeyArgumentError(ConfigError):
    """A key or prefix given to a command that names no single entry: the argument is wrong (a usage
    error, exit 2), the store is fine."""


class UnknownSceneError(ConfigError):
    """A scene id on the command line is not declared in the project config."""


class UnknownStageError(ConfigError):
    """A stage or target name is not registered."""


class SourceError(HyperdcmError):
    """A recording cannot be read: missing, empty, or in an unsupported format."""

    exit_code = 3


class StoreError(HyperdcmError):
    """The artifact store is unusable (layout, permissions, corrupt entry)."""

    exit_code = 4


class CorruptEntryError(StoreError):
    """A committed entry does not match its manifest."""


class LockTimeoutError(StoreError):
    """Another process held an entry's lock for longer than the wait limit."""


class BackendError(HyperdcmError):
    """A caption or triples backend (a model server or a local model) gave up: it failed on
    more inputs than the stage accepts, or answered a batch with the wrong number of results.

    Its own exit code, so a script can tell "the backend answered but kept failing; fix the
    model or retry later" from a stage that broke its output contract (5); a server that cannot
    be reached at all is a ConfigError (2: the URL is wrong). Rerunning resumes from the
    finished work. (6-9 are taken: MissingArtifactsError below, evaluation/policy_api.py,
    study/runner.py, evaluation/learned_policy.py.)
    """

    exit_code = 10


class MissingArtifactsError(HyperdcmError):
    """An artifact a consumer (training, evaluation, export) needs has not been built; the message has the
    command that builds it."""

    exit_code = 6


class StageError(HyperdcmError):
    """A stage produced output that breaks its declared contract."""

    exit_code = 5


# Failures of the machine rather than of hyperdcm-pipe, by what the user can do about them.
_WRITE = ("cannot write", "free space, lift the file-size limit or make the store writable")
_ACCESS = ("access denied", "its owner (or an admin) must give this user read and write access to it (in a group store: chmod -R g+rwX)")
_FILES = ("too many open files", "raise the open-files limit (ulimit -n)")
_ENVIRONMENT_ERRNOS = {
    "EROFS": _WRITE, "ENOSPC": _WRITE, "EFBIG": _WRITE, "EDQUOT": _WRITE,
    "EACCES": _ACCESS, "EPERM": _ACCESS, "EMFILE": _FILES, "ENFILE": _FILES,
}


def _ownership(path: str) -> str:
    """", owned by USER:GROUP, mode 0644" of ``path`` (or of the nearest folder above it that exists):
    who can grant the access, and what it is now; empty when even that cannot be read."""
    import grp
    import os
    import pwd
    from pathlib import Path

    for p in (Path(path), *Path(path).parents):
        try:
            st = os.stat(p)
        except OSError:
            continue
        try:
            user = pwd.getpwuid(st.st_uid).pw_name
        except KeyError:
            user = str(st.st_uid)
        try:
            group = grp.getgrgid(st.st_gid).gr_name
        except KeyError:
            group = str(st.st_gid)
        return f"; {'it' if p == Path(path) else p} is owned by {user}:{group}, mode {st.st_mode & 0o7777:04o}"
    return ""


def environment_failure(exc: OSError) -> StoreError | None:
    """A one-line :class:`StoreError` for a read-only, full or size-limited filesystem, a permission
    denied or too many open files (None: not one of those).

    pyarrow raises plain ``OSError`` with the system's message and no errno, so the
    message text is matched too. Recordings that cannot be read never get here: the
    runner reports those as :class:`SourceError` (exit 3).
    """
    import errno
    import os

    fixes = {getattr(errno, name): fix for name, fix in _ENVIRONMENT_ERRNOS.items() if hasattr(errno, name)}
    code = exc.errno if exc.errno in fixes else next((c for c in fixes if os.strerror(c) in str(exc)), None)
    if code is None:
        return None
    where = f"{exc.filename}: " if exc.filename else ""
    what = exc.strerror or str(exc)
    failed, fix = fixes[code]
    if code in (errno.EACCES, errno.EPERM) and exc.filename:
        what += _ownership(os.fsdecode(exc.filename))
    return StoreError(
        f"{where}{failed} ({what}); {fix} (or point --artifacts at another directory), then rerun: finished entries are kept"
    )


def path_failure(exc: BaseException) -> ConfigError | None:
    """A one-line :class:`ConfigError` for a path no file system can look up: a component longer than the
    file system allows, a loop of symbolic links, a NUL character (None: not one of those).

    Such a path comes from the user (a config value, an option, an environment variable), and every
    command that touches a path would otherwise need its own guard; this is the net under them all.
    """
    import errno

    if isinstance(exc, ValueError) and "embedded null byte" in str(exc):
        return ConfigError("a path given (in the config, an option or an environment variable) contains a NUL character; remove it")
    if not isinstance(exc, OSError) or exc.errno not in (errno.ENAMETOOLONG, errno.ELOOP):
        return None
    where = f"{exc.filename}: " if exc.filename else ""
    fix = (
        "shorten the path (a file system allows up to 255 bytes per name)"
        if exc.errno == errno.ENAMETOOLONG
        else "a symbolic link on the way points back at itself; fix or remove it"
    )
    return ConfigError(f"{where}{exc.strerror or exc}; {fix}")
