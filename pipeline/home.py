"""``~`` in the paths users write (config values, --artifacts, environment variables), expanded as a shell would."""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import ConfigError


def expand_home(path: str | Path, where: str) -> Path:
    """``path`` with a leading ``~`` or ``~user`` expanded; a ConfigError naming ``where`` when there is no such user.

    ``Path.expanduser`` raises a bare RuntimeError ("Could not determine home directory") for ``~nouser/...``,
    which reached users as an unexpected error.
    """
    try:
        return Path(path).expanduser()
    except RuntimeError:
        head = str(path).split("/", 1)[0]
        raise ConfigError(f"{where}: {str(path)!r}: there is no user {head[1:]!r} for {head!r} to stand for; write the path out in full") from None
