"""Quality counters of a triples entry: how much of it is a reading of its captions.

Over the frames whose caption was made (``frames_with_caption``):

* ``empty_answers``: the answer was read and held no triple;
* ``rejected_frames``: the answers only echoed the prompt or its placeholders
  (stored as failures, see :mod:`stages.triples.answer_checks`);
* ``unparsed``: the answers could not be read as triples even after the retry
  (``parsed = false``; counted by the stage);

and over the stored triples, ``unknown_predicates``: predicates outside
:data:`stages.triples.vocab.PREDICATES` (kept as written). Their shares go in
the manifest (``info.quality``); a share above
``stages.triples.quality_warn_above`` is a warning in the manifest and one
line per scene on the run's summary.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from pipeline.stage import StageReport
from stages.llm_client.quality_shares import QualityShares, Share
from stages.triples.vocab import PREDICATES

SHARES = QualityShares(
    stage="triples",
    shares=(
        Share("empty_answers", "frames_with_caption", "empty_fraction", "answers with no triple"),
        Share("rejected_frames", "frames_with_caption", "placeholder_fraction", "answers that only echo the prompt or placeholders"),
        Share("unknown_predicates", "triples", "unknown_predicate_fraction", "triples with a predicate outside the vocabulary"),
        # counted by the stage before these: answers that were no triples even after the retry (parsed = false)
        Share("unparsed", "frames_with_caption", "unparsed_fraction", "answers that could not be read as triples"),
    ),
    fix="check the model and prompt (stages.triples.<backend>.prompt, .structured), or set stages.triples.quality_warn_above",
)


def answer_quality(keys: Sequence[str], rows: Sequence[dict[str, Any]], report: StageReport, warn_above: float) -> list[str]:
    """Count the entry's quality into ``report``; the warnings to give (none when all shares are at most ``warn_above``)."""
    vocab = set(PREDICATES)
    with_caption = empty = rejected = unknown = 0
    for k, r in zip(keys, rows):
        if not k:  # the caption failed upstream: counted as caption_failed
            continue
        with_caption += 1
        if r.get("rejected"):
            rejected += 1
        elif r["parsed"] and not r["triples"]:
            empty += 1
        unknown += sum(1 for t in r["triples"] if t["predicate"] not in vocab)
    report.count("frames_with_caption", with_caption)
    report.count("empty_answers", empty)
    report.count("rejected_frames", rejected)
    report.count("unknown_predicates", unknown)
    return SHARES.record(report.info, report.counters, warn_above)
