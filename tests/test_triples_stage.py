"""The triples stage in the pipeline: rules on captions, LLM answers via the loopback server."""

from __future__ import annotations

import json
from pathlib import Path

from stages.triples.rules import parse_caption
from tests.openai_stub import OpenAIStub, image_bytes, user_text
from tests.caption_plugin import build, jpeg, project, synthetic_scene

IMAGES = [jpeg(synthetic_scene(i)) for i in range(12)] * 2


def test_rules_triples_follow_the_captions(tmp_path: Path) -> None:
    built = build(project(tmp_path, IMAGES, "\n[stages.triples]\nshard_size = 3\n"))
    caps = built["caption"].rows
    rows = built["triples"].rows
    assert len(rows) == len(caps) == 24
    for c, t in zip(caps, rows):
        assert (t["recording"], t["trajectory"], t["frame"]) == (c["recording"], c["trajectory"], c["frame"])
        assert [(x["subject"], x["predicate"], x["object"]) for x in t["triples"]] == parse_caption(c["caption"])
        assert t["parsed"]
    counters = built["triples"].manifest["report"]["counters"]
    assert counters["distinct_captions"] == len({c["caption"] for c in caps}) <= 12
    assert counters["computed"] == counters["distinct_captions"] and counters["triples"] == sum(len(t["triples"]) for t in rows)
    # another triples backend: triples recomputed, captions untouched
    again = build(tmp_path, overrides=["triples.rules.keep_modifiers=true"])
    assert (again["caption"].status, again["triples"].status) == ("HIT", "MISS")
    assert any(" " in x["subject"] for t in again["triples"].rows for x in t["triples"])


def test_llm_answers_parsed_tolerantly_retried_once_and_flagged(tmp_path: Path) -> None:
    answers: dict[str, list[str]] = {}

    def responder(body: dict) -> str | int:
        if image_bytes(body):  # caption requests
            i = IMAGES.index(image_bytes(body)[0])
            return ["a red chair is left of a table.", "a lamp is near the door.", "nothing to see.", "a bin."][i % 4]
        caption = user_text(body).rsplit("Caption: ", 1)[1]
        turn = sum(1 for m in body["messages"] if m["role"] == "assistant")
        if caption.startswith("a red chair"):
            return '```json\n[{"subject": "Red chair", "predicate": "to the left of", "object": "the table"}]\n```'
        if caption.startswith("a lamp"):
            return ["I think the lamp is near the door.", "(lamp, near, door)"][turn]
        if caption.startswith("nothing"):
            return "[]"
        return "no idea"  # never readable

    with OpenAIStub(responder=responder) as stub:
        toml = (
            f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\n'
            f'[stages.triples]\nbackend = "openai"\n[stages.triples.openai]\nbase_url = "{stub.base_url}"\n'
            'model = "tiny-llm"\nmax_tokens = 64\n'
        )
        built = build(project(tmp_path, IMAGES, toml))
        text_requests = [r for r in stub.requests if not image_bytes(r)]
    rows = built["triples"].rows
    got = [([(x["subject"], x["predicate"], x["object"]) for x in r["triples"]], r["parsed"]) for r in rows[:4]]
    assert got == [([("chair", "left of", "table")], True), ([("lamp", "near", "door")], True), ([], True), ([], False)]
    assert rows[4:8] == [{**r, "frame": r["frame"] + 4} for r in rows[:4]]
    # 4 distinct captions; the lamp and the bin answers needed a second turn
    assert len(text_requests) == 6
    retry = next(r for r in text_requests if len(r["messages"]) == 3)
    assert retry["messages"][2]["content"].startswith("That answer could not be read")
    assert text_requests[0]["model"] == "tiny-llm" and text_requests[0]["max_tokens"] == 64
    rep = built["triples"].manifest["report"]
    assert rep["counters"]["unparsed"] == 6 and rep["counters"]["distinct_captions"] == 4  # 6 frames show the bin
    assert rep["info"]["retried"] == 2 and rep["info"]["unparsed"] == 1
    assert json.loads(json.dumps(rep))  # manifest stays plain JSON


def test_failed_captions_give_unparsed_rows(tmp_path: Path) -> None:
    bad = IMAGES[0]

    def responder(body: dict) -> str | int:
        return 500 if image_bytes(body)[0] == bad else "a chair is on the floor."

    with OpenAIStub(responder=responder) as stub:
        toml = (
            f'\n[stages.caption]\nbackend = "openai"\nmax_failed_fraction = 0.5\n[stages.caption.openai]\n'
            f'base_url = "{stub.base_url}"\nmax_retries = 0\n'
        )
        built = build(project(tmp_path, IMAGES, toml))
    rows = built["triples"].rows
    assert [r["parsed"] for r in rows] == [b != bad for b in IMAGES]
    assert all(r["triples"] == [{"subject": "chair", "predicate": "on", "object": "floor"}] for r in rows if r["parsed"])
    assert built["triples"].manifest["report"]["counters"]["caption_failed"] == 2


def test_captions_with_more_triples_than_max_triples_are_a_counted_warning(tmp_path: Path) -> None:
    built = build(project(tmp_path, IMAGES), overrides=["triples.max_triples=1"])
    caps = {c["caption"] for c in built["caption"].rows}
    over = sum(1 for c in caps if len(parse_caption(c, max_triples=10_000)) > 1)
    assert over, "the synthetic scenes should give some captions with two or more relations"
    rep = built["triples"].manifest["report"]
    assert rep["counters"]["capped_answers"] == over
    assert any(f"{over} answers held more than stages.triples.max_triples = 1" in w for w in rep["warnings"])
    assert all(len(t["triples"]) <= 1 for t in built["triples"].rows)
