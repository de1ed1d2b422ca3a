"""One answer for many different inputs: what a stuck model server (a cached reply, a crashed vision
tower, a proxy answering from its cache) looks like from the client.

Every such answer is a well-formed caption, so nothing else catches it; a model does repeat itself on
near-identical frames, so it is a counted warning, never a failure, and only over enough distinct inputs.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

from pipeline.stage import StageReport

#: fewer distinct inputs than this say too little (a short clip of a still scene)
MIN_DISTINCT = 8
#: warn when one answer is more than this share of the distinct inputs' answers
MAX_SHARE = 0.5


def same_answer(stage: str, answers: Sequence[str], what: str, fix: str, report: StageReport) -> str | None:
    """Count ``same_answer`` (distinct inputs given the most common answer, when it is given more than
    once) into ``report``; the warning when that is most of at least :data:`MIN_DISTINCT` of them."""
    if not answers:
        report.count("same_answer", 0)
        return None
    text, top = Counter(answers).most_common(1)[0]
    report.count("same_answer", top if top > 1 else 0)
    if len(answers) < MIN_DISTINCT or top <= MAX_SHARE * len(answers):
        return None
    shown = text if len(text) <= 60 else text[:57] + "..."
    return (
        f"{stage}: {top} of {len(answers)} distinct {what} got the very same answer ({shown!r}), as a stuck "
        f"server or one that ignores its input answers; {fix}"
    )
