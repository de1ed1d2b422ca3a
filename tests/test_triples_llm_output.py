"""Tolerant reading of LLM answers, and the retry-once loop both LLM backends share."""

from __future__ import annotations

import json

import pytest

from stages.triples.backends.base import LLMExtractor
from stages.triples.config import TriplePrompts
from stages.triples.llm_output import ParseStats, parse_llm_triples
from stages.triples.rules import parse_caption

CT = [("chair", "left of", "table")]

CASES = [
    ('[["chair", "left of", "table"]]', CT),
    ('```json\n[{"subject": "The red chair", "predicate": "to the left of", "object": "an orange table"}]\n```', CT),
    ("```\n[['Chairs', 'left of', 'Tables'],]\n```", CT),
    ('Sure! Here are the triples:\n[["chair","left of","table"]]\nHope this helps.', CT),
    ('{"triples": [{"head": "chair", "relation": "left_of", "tail": "table"}]}', CT),
    ('["chair", "left of", "table"]', CT),
    ("(chair, left of, table)", CT),
    ("1. (chair, left of, table)\n2. (lamp, behind, sofa)", [*CT, ("lamp", "behind", "sofa")]),
    ("chair | left of | table\nlamp | near | door", [*CT, ("lamp", "near", "door")]),
    ("<think>Let me see [the caption] ...</think>\n[]", []),
    ("<think>hmm</think>[[\"chair\", \"left of\", \"table\"], [\"chair\", \"left of\", \"table\"]]", CT),
]


@pytest.mark.parametrize(("text", "expected"), CASES)
def test_parses(text: str, expected: list[tuple[str, str, str]]) -> None:
    assert parse_llm_triples(text) == expected


@pytest.mark.parametrize("text", ["", "I don't know.", "[1, 2, 3]", "subject predicate object", "<think>never ends [[", "{}"])
def test_unparsable_is_none(text: str) -> None:
    assert parse_llm_triples(text) is None


def test_unknown_predicates_are_kept_and_counted() -> None:
    stats = ParseStats()
    assert parse_llm_triples('[["man", "holding", "cup"], ["cup", "on", "table"]]', stats) == [
        ("man", "holding", "cup"),
        ("cup", "on", "table"),
    ]
    assert stats.unknown_predicates == 1


def test_extractor_retries_unreadable_answers_once_with_the_answer_shown() -> None:
    calls: list[list[list[dict[str, str]]]] = []
    answers = {
        "good": ['[["chair", "on", "floor"]]'],
        "late": ["no idea", "(lamp, near, door)"],
        "never": ["hmm", "still no"],
        "down": [None, None],  # request failures
    }
    seen: dict[str, int] = {}

    def complete(convs: list[list[dict[str, str]]]) -> list[str | None]:
        calls.append(convs)
        out = []
        for conv in convs:
            key = conv[0]["content"].rsplit(": ", 1)[1]
            i = seen.get(key, 0)
            seen[key] = i + 1
            out.append(answers[key][i])
        return out

    ex = LLMExtractor(TriplePrompts(), complete, max_triples=8)
    res = ex.triples_batch(["good", "late", "never", "down", "  "])
    assert [(r.triples, r.parsed, r.ok) for r in res] == [
        ([("chair", "on", "floor")], True, True),
        ([("lamp", "near", "door")], True, True),
        ([], False, True),
        ([], False, False),
        ([], True, True),  # an empty caption needs no model call
    ]
    assert [len(c) for c in calls] == [4, 3]  # one batch, then one retry batch of the three misses
    retry_late = calls[1][0]
    assert [m["role"] for m in retry_late] == ["user", "assistant", "user"] and retry_late[1]["content"] == "no idea"
    assert len(calls[1][2]) == 1  # a failed request is asked again as it was
    assert ex.info() == {
        "retried": 3, "unparsed": 1, "no_answer": 1, "rejected": 0, "echoed_answers": 0, "placeholder_triples": 0,
        "capped_answers": 0, "capped_triples": 0, "unknown_predicates": 0,
    }  # fmt: skip


def test_answers_over_max_triples_are_cut_and_counted_not_silently() -> None:
    from stages.triples.backends.base import RulesBackend
    from stages.triples.config import RulesConfig

    many = [[f"thing{i}", "near", f"post{i}"] for i in range(7)]
    answer = json.dumps(many)
    ex = LLMExtractor(TriplePrompts(), lambda convs: [answer] * len(convs), max_triples=3)
    (res,) = ex.triples_batch(["a street of things and posts"])
    assert res.triples == [tuple(t) for t in many[:3]] and res.parsed
    assert ex.info()["capped_answers"] == 1 and ex.info()["capped_triples"] == len(many) - 3
    caption = "a chair is left of a table. a lamp is on the table. a bin is near the door."
    rules = RulesBackend(RulesConfig(), max_triples=2)
    (cut,) = rules.triples_batch([caption])
    assert cut.triples == parse_caption(caption)[:2] and rules.describe_info()["capped_answers"] == 1
    (whole,) = RulesBackend(RulesConfig(), max_triples=len(parse_caption(caption))).triples_batch([caption])
    assert whole.triples == parse_caption(caption)
