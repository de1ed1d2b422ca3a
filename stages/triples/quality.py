"""Quality counters of a triples entry: how much of it is a reading of its captions.

Over the frames whose caption was made (``frames_with_caption``):

* ``empty_answers``: the answer was read and held no triple;
* ``rejected_frames``: the answers only echoed the prompt or its placeholders
  (stored as failures, see :mod:`stages.triples.answer_checks`);
* ``unparsed``: the answers could not be read as triples even after the retry
  (``parsed = false``; counted by the stage);

* ``unfounded_answers``: the answer held triples, and none of them names a
  thing the caption mentions (the head word of neither entity is in it): what
  a stuck server, one answering from a cache, or a model that ignores the
  caption gives; paraphrases ("sofa" for "couch") make a few of these, so it
  is a warning when more than ``quality_warn_above`` of the frames are (a
  counter and a warning of its own, outside ``info.quality``, whose fields
  readers of older entries rely on);

and over the stored triples, ``unknown_predicates``: predicates outside
:data:`stages.triples.vocab.PREDICATES` (kept as written). Their shares go in
the manifest (``info.quality``); a share above
``stages.triples.quality_warn_above`` is a warning in the manifest and one
line per scene on the run's summary.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from pipeline.stage import StageReport
from stages.llm_client.quality_shares import QualityShares, Share
from stages.triples.rules import tokens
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
    fix=(
        "with a model backend, check the model and prompt (stages.triples.<backend>.prompt, .structured); with the "
        "offline rules backend, the captions it reads (a caption backend that names objects and their relations); "
        "or set stages.triples.quality_warn_above"
    ),
)


def founded(triples: Sequence[dict[str, Any]], caption: str) -> bool:
    """Whether any of ``triples`` names a thing ``caption`` mentions (a substring test, so words of
    scripts written without spaces match, and "cup" is found in "cups")."""
    said = " ".join(tokens(caption))
    return any(e.split()[-1] in said for t in triples for e in (t["subject"], t["object"]) if e.split())


def answer_quality(
    keys: Sequence[str],
    rows: Sequence[dict[str, Any]],
    report: StageReport,
    warn_above: float,
    captions: Mapping[str, str],
) -> list[str]:
    """Count the entry's quality into ``report``; the warnings to give (none when all shares are at most
    ``warn_above``). ``captions``: each caption key's text."""
    vocab = set(PREDICATES)
    with_caption = empty = rejected = unknown = unfounded = 0
    verdicts: dict[str, bool] = {}  # by caption: frames repeat captions
    for k, r in zip(keys, rows):
        if not k:  # the caption failed upstream: counted as caption_failed
            continue
        with_caption += 1
        if r.get("rejected"):
            rejected += 1
        elif r["parsed"] and not r["triples"]:
            empty += 1
        elif r["triples"]:
            if k not in verdicts:
                verdicts[k] = founded(r["triples"], captions.get(k, ""))
            unfounded += not verdicts[k]
        unknown += sum(1 for t in r["triples"] if t["predicate"] not in vocab)
    report.count("frames_with_caption", with_caption)
    report.count("empty_answers", empty)
    report.count("rejected_frames", rejected)
    report.count("unknown_predicates", unknown)
    report.count("unfounded_answers", unfounded)
    warnings = SHARES.record(report.info, report.counters, warn_above)
    if with_caption and unfounded / with_caption > warn_above:
        warnings.append(
            f"triples: {unfounded} of {with_caption} ({unfounded / with_caption:.0%}) answers name nothing their caption "
            f"mentions, more than quality_warn_above = {warn_above:g}: a stuck server, or a model that ignores the "
            f"caption, answers so; {SHARES.fix}"
        )
    return warnings
