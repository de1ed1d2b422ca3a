"""The report's exception type: a problem with the runs given, with the fix in the message."""

from __future__ import annotations

from pipeline.errors import HyperdcmError


class ReportError(HyperdcmError):
    """The runs cannot be reported together (not run directories, no results, mixed scene orders...)."""
