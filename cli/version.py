"""`hyperdcm-pipe --version`: the installed package's version, read from its metadata.

Only :mod:`importlib.metadata` is imported, so the answer comes before any
config, store or model library is loaded (like ``git --version``).
"""

from __future__ import annotations

DIST_NAME = "hyperdcm-pipe"


def version_line() -> str:
    """``hyperdcm-pipe 0.1.0``: the version pip installed (``pyproject.toml``'s)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version(DIST_NAME)
    except PackageNotFoundError:  # run from a source tree that was never installed
        v = "unknown (not installed; `pip install -e .` records it)"
    return f"{DIST_NAME} {v}"
