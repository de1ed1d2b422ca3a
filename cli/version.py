"""`hyperdcm-pipe --version`: the installed package's version, read from its metadata.

Nothing of the project is loaded, so the answer comes before any config,
store or model library (like ``git --version``). The version is read from
the name of the installed ``hyperdcm_pipe-<version>.dist-info`` folder (the
wheel format names it so), which costs a directory listing;
:mod:`importlib.metadata`, which reads the same record, takes longer to
import than the rest of ``--version`` and is only the fallback.
"""

from __future__ import annotations

import sys
from pathlib import Path

DIST_NAME = "hyperdcm-pipe"
_DIST_INFO_PREFIX = "hyperdcm_pipe-"


def _from_dist_info() -> str | None:
    for entry in sys.path:
        folder = Path(entry or ".")
        try:
            names = [p.name for p in folder.glob(f"{_DIST_INFO_PREFIX}*.dist-info")]
        except OSError:
            continue
        if len(names) == 1:
            return names[0][len(_DIST_INFO_PREFIX) : -len(".dist-info")]
        if names:  # several installs in one folder: let importlib.metadata pick, as pip would
            return None
    return None


def package_version() -> str:
    found = _from_dist_info()
    if found is not None:
        return found
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(DIST_NAME)
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed; `pip install -e .` records it)"


def version_line() -> str:
    """``hyperdcm-pipe 0.1.0``: the version pip installed (``pyproject.toml``'s)."""
    return f"{DIST_NAME} {package_version()}"
