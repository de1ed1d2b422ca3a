"""The study report: Table I/II analogs, figures and provenance, computed only from result files.

* :mod:`reporting.collect`: run directories -> a validated :class:`~reporting.collect.Study`
  (runs grouped by method variant and seed);
* :mod:`reporting.metrics`: a run's SR matrix and its continual-learning metrics (final SR,
  Forgetting, BWT, SR relative to joint's);
* :mod:`reporting.statistics`: paired comparisons over seeds (bootstrap CI, sign test, decision);
* :mod:`reporting.tables`: Table I / Table II analogs and the forgetting metrics, mean ± std over
  seeds, a best per column only where it is separated from the runner-up;
* :mod:`reporting.summary`: the plain-language paragraph, in the decisions' words;
* :mod:`reporting.figures`: matplotlib figures (Agg) as PNG + SVG/PDF, styled by
  :mod:`reporting.style`; :mod:`reporting.embeddings` and
  :mod:`hyperbolic.maps` feed the embedding map;
* :mod:`reporting.document` / :mod:`reporting.render`: one block list, rendered to
  Markdown and self-contained HTML, written atomically;
* :mod:`reporting.paper`: the paper's labels and published numbers;
* :mod:`reporting.report`: :func:`write_report`, which ties them together.

Importing this package loads neither matplotlib nor torch.
"""

from __future__ import annotations

from reporting.errors import ReportError
from reporting.report import write_report

__all__ = ["ReportError", "write_report"]
