"""The rules parser: exact on the captioner's patterns, tolerant of how people and VLMs write."""

from __future__ import annotations

import pytest

from stages.triples.rules import parse_caption, singular
from stages.triples.vocab import PREDICATES, canonical_predicate

CASES = [
    # the heuristic captioner's patterns
    ("a red chair is left of an orange table.", [("chair", "left of", "table")]),
    ("an orange table is right of a red chair.", [("table", "right of", "chair")]),
    ("a lime plant is on an orange table.", [("plant", "on", "table")]),
    ("a blue car is in front of a green tree.", [("car", "in front of", "tree")]),
    ("a green tree is behind a blue car.", [("tree", "behind", "car")]),
    ("a spring green bench is next to a cyan bin.", [("bench", "next to", "bin")]),
    ("a red chair is on the floor. the view shows a wall and the floor.", [("chair", "on", "floor")]),
    ("a green tree is on the ground. the view shows the sky and the ground.", [("tree", "on", "ground")]),
    ("a red object is left of a blue object.", [("red object", "left of", "blue object")]),
    ("no coloured objects are visible. the view shows a wall and the floor.", []),
    # ... and its containment sentences
    ("a lime plant is on an orange table in the kitchen.", [("plant", "on", "table"), ("table", "in", "kitchen")]),
    ("a red chair and a cyan bin are in the meeting room.", [("chair", "in", "meeting room"), ("bin", "in", "meeting room")]),
    ("the loading bay is part of the warehouse.", [("loading bay", "part of", "warehouse")]),
    # articles, plurals, case, punctuation
    ("Two Lime PLANTS are ON the table!!", [("plant", "on", "table")]),
    ("The benches are next to some trees", [("bench", "next to", "tree")]),
    ("  A   chair ,left of   THE table;", [("chair", "left of", "table")]),
    ("shelves are behind the boxes.", [("shelf", "behind", "box")]),
    # synonyms of the vocabulary
    ("A lamp stands to the right of the sofa.", [("lamp", "right of", "sofa")]),
    ("a bin sits beside the bench", [("bin", "next to", "bench")]),
    ("A crate is on top of another crate.", [("crate", "on", "crate")]),
    ("the door is close to a plant", [("door", "near", "plant")]),
    ("a cup is on the left side of the plate", [("cup", "left of", "plate")]),
    # coordination, shared subjects, relative clauses, inversion
    ("a chair and a lamp are next to a table", [("chair", "next to", "table"), ("lamp", "next to", "table")]),
    ("a chair is left of a sofa and behind a bin.", [("chair", "left of", "sofa"), ("chair", "behind", "bin")]),
    ("a lamp is next to a table that is behind a sofa.", [("lamp", "next to", "table"), ("table", "behind", "sofa")]),
    ("A chair and a sofa are next to each other.", [("chair", "next to", "sofa")]),
    ("On the table, there is a plant.", [("plant", "on", "table")]),
    (
        "In the image, a red chair is left of a table, while a lamp is near the door.",
        [("chair", "left of", "table"), ("lamp", "near", "door")],
    ),
    (
        "There are three benches beside the trees; a car is parked in front of the shelves.",
        [("bench", "next to", "tree"), ("car", "in front of", "shelf")],
    ),
    # what is not a relation between things
    ("a chair is not next to a table.", []),
    ("The chair on the left is next to the table.", [("chair", "next to", "table")]),
    ("a lamp is nearby.", []),
    ("a bin is behind it.", []),
    ("", []),
]


@pytest.mark.parametrize(("text", "expected"), CASES)
def test_parse(text: str, expected: list[tuple[str, str, str]]) -> None:
    got = parse_caption(text)
    assert got == expected
    assert all(p in PREDICATES for _, p, _ in got)


def test_options_and_dedup() -> None:
    text = "a red chair is left of an orange table. A red chair is left of an orange table."
    assert parse_caption(text) == [("chair", "left of", "table")]
    assert parse_caption(text, keep_modifiers=True) == [("red chair", "left of", "orange table")]
    many = " ".join(f"a chair is left of table{i}." for i in range(10))
    assert len(parse_caption(many, max_triples=3)) == 3


def test_singular_and_canonical_predicates() -> None:
    words = {"chairs": "chair", "benches": "bench", "shelves": "shelf", "lorries": "lorry", "boxes": "box",
             "glass": "glass", "bus": "bus", "people": "person", "trees": "tree", "sofa": "sofa"}
    assert {w: singular(w) for w in words} == words
    assert canonical_predicate("To the left of") == ("left of", True)
    assert canonical_predicate("is located next_to") == ("next to", True)
    assert canonical_predicate("by") == ("near", True)
    assert canonical_predicate("holding") == ("holding", False)


def test_accents_fold_and_other_scripts_stay_words() -> None:
    from stages.triples.llm_output import parse_llm_triples
    from stages.triples.rules import tokens

    # the ASCII-only tokeniser read "façade" as "ade" and "crème brûlée" as "e", and dropped Cyrillic altogether
    assert parse_caption("A café chair is left of the façade.") == [("chair", "left of", "facade")]
    got = parse_llm_triples('[["crème brûlée", "on", "table"], ["стул", "next to", "стол"]]')
    assert got == [("brulee", "on", "table"), ("стул", "next to", "стол")]
    assert tokens("कुर्सी is on मेज़") == ["कुर्सी", "is", "on", "मेज़"]  # vowel signs belong to their word


def test_the_quality_warning_points_a_rules_user_at_the_captions() -> None:
    from stages.triples.quality import SHARES

    (line,) = SHARES.record({}, {"empty_answers": 9, "frames_with_caption": 10}, 0.5)
    assert "with the offline rules backend, the captions it reads" in line
    assert "with a model backend, check the model and prompt" in line
