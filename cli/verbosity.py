"""What the global ``-q/--quiet`` and ``-v/--verbose`` change.

Three levels, the same for every command:

* ``QUIET`` (``-q``): stdout holds only the command's result (its table,
  JSON, or the one summary line of ``run``); no progress bars and no line
  per entry. Warnings are not printed one by one: ``run``'s summary counts
  them and names the entries, whose manifests keep them
  (``hyperdcm-pipe cache show KEY``). ``cache verify`` prints only damaged
  entries and its summary; ``train`` behaves as ``train -q``. Errors are
  printed as always.
* ``NORMAL``: progress bars (stderr), one line per entry built, verified or
  removed, every warning.
* ``VERBOSE`` (``-v``): also one line per cached entry and, before
  building, why each entry is built (the dry run's reason).
"""

from __future__ import annotations

from enum import IntEnum

from pipeline.errors import ConfigError


class Verbosity(IntEnum):
    QUIET = -1
    NORMAL = 0
    VERBOSE = 1


def verbosity_from_flags(verbose: bool, quiet: bool) -> Verbosity:
    if verbose and quiet:
        raise ConfigError("-v/--verbose and -q/--quiet contradict each other; pass one of them")
    return Verbosity.VERBOSE if verbose else Verbosity.QUIET if quiet else Verbosity.NORMAL
