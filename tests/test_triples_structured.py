"""Structured triples requests and the quality gates: what a fake server sees, and what an echoing model leaves behind."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.errors import BackendError, ConfigError
from stages.triples.answer_checks import AnswerChecks
from stages.triples.answer_schema import answer_schema
from stages.triples.backends.openai_compat import OpenAITripleBackend
from stages.triples.config import CAPTION_SLOT, DEFAULT_PROMPT, OpenAITriplesConfig
from stages.triples.llm_output import parse_llm_triples
from tests.caption_plugin import build, jpeg, project, runner, synthetic_scene
from tests.conftest import REPO, run_cli
from tests.openai_stub import OpenAIStub, image_bytes, user_text

IMAGES = [jpeg(synthetic_scene(i)) for i in range(8)]
CAPTIONS = ["a lamp is near the door.", "a bin is behind a sofa.", "a crate is on the floor.", "a tree is next to a bench."]
EXAMPLE_ANSWER = '[["chair", "left of", "table"], ["plant", "on", "table"]]'


def caption_of(body: dict[str, Any]) -> str:
    return user_text(body).split("Caption: ", 1)[1].split("\n\n", 1)[0]


def captioning(answer_text: Any) -> Any:
    """A responder: the frames get CAPTIONS in turn, text requests what ``answer_text(body)`` says."""

    def responder(body: dict[str, Any]) -> Any:
        imgs = image_bytes(body)
        if imgs:
            return CAPTIONS[IMAGES.index(imgs[0]) % len(CAPTIONS)]
        return answer_text(body)

    return responder


def llm_toml(url: str, triples_extra: str = "", openai_extra: str = "") -> str:
    return (
        f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{url}"\n'
        f'[stages.triples]\nbackend = "openai"\n{triples_extra}\n[stages.triples.openai]\nbase_url = "{url}"\n'
        f'model = "tiny-llm"\nbackoff_s = 0.01\n{openai_extra}\n'
    )


# ---- an echoing server: a model that repeats its prompt must give failures, never triples -------
ECHOES = {
    "the prompt": lambda body: user_text(body),
    "the prompt's example": lambda body: EXAMPLE_ANSWER,
    "the placeholders": lambda body: '{"triples": [{"subject": "subject", "predicate": "predicate", "object": "object"}]}',
}


@pytest.mark.parametrize("echo", sorted(ECHOES))
def test_an_echoing_server_gives_failures_not_triples(echo: str, tmp_path: Path) -> None:
    with OpenAIStub(responder=captioning(ECHOES[echo])) as stub:
        root = project(tmp_path, IMAGES, llm_toml(stub.base_url, "max_failed_fraction = 1.0"))
        built = build(root)
        asked = [r for r in stub.requests if not image_bytes(r)]
    rows = built["triples"].rows
    assert len(rows) == 8 and all(r["triples"] == [] and not r["parsed"] for r in rows)  # nothing stored as a reading
    assert len(asked) == 8  # 4 distinct captions, each asked twice (the retry shows the model its answer)
    rep = built["triples"].manifest["report"]
    c = rep["counters"]
    assert (c["failed"], c["rejected"], c["rejected_frames"], c["triples"]) == (4, 4, 8, 0)
    assert rep["info"]["quality"]["placeholder_fraction"] == 1.0
    assert any("4 got only echoes of the prompt or placeholder triples" in w for w in rep["warnings"])
    assert any("8 of 8 (100%) answers that only echo the prompt" in w for w in rep["warnings"])
    summary = runner(root).scene_summaries(runner(root).plan("triples"))
    assert any(s.startswith("scene A: triples: 8 of 8 (100%) answers that only echo") for s in summary), summary


def test_an_echoing_server_stops_the_cli_with_exit_10_and_caches_nothing(tmp_path: Path) -> None:
    with OpenAIStub(responder=captioning(ECHOES["the prompt"])) as stub:
        root = project(tmp_path, IMAGES[:4], llm_toml(stub.base_url))
        proc = run_cli(["run", "triples", "--scene", "A"], root, PYTHONPATH=str(REPO))
        second = run_cli(["run", "triples", "--scene", "A"], root, PYTHONPATH=str(REPO))
    assert proc.returncode == 10, proc.stderr
    assert "4 got only echoes of the prompt" in proc.stderr and "max_failed_fraction" in proc.stderr
    assert second.returncode == 10  # nothing was kept as a good answer: the rerun asks again
    assert sum(1 for r in stub.requests if not image_bytes(r)) == 16


# ---- the README's recipe, client side ------------------------------------------------------------
def recipe_toml() -> dict[str, Any]:
    readme = (REPO / "README.md").read_text()
    section = readme.split("#### Recipe: a local vLLM server", 1)[1]
    block = re.search(r"```toml\n(.*?)```", section, re.S)
    assert block, "the README's recipe has no toml block"
    return tomllib.loads(block.group(1))


def test_the_readme_recipe_sends_the_schema_and_stores_schema_shaped_answers(tmp_path: Path) -> None:
    recipe = recipe_toml()["stages"]["triples"]
    assert recipe["backend"] == "openai" and recipe["openai"]["structured"] == "json_schema"

    def answer(body: dict[str, Any]) -> Any:
        subject = caption_of(body).split()[1]
        return json.dumps({"triples": [{"subject": subject, "predicate": "near", "object": "wall"}]})

    with OpenAIStub(responder=captioning(answer)) as stub:
        toml = f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\n'
        toml += "[stages.triples]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in recipe.items() if k != "openai")
        toml += "[stages.triples.openai]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in recipe["openai"].items())
        root = project(tmp_path, IMAGES, toml)
        built = build(root, overrides=[f"triples.openai.base_url={stub.base_url}"])
        asked = [r for r in stub.requests if not image_bytes(r)]
    assert len(asked) == 4
    for body in asked:
        assert body["model"] == recipe["openai"]["model"]
        fmt = body["response_format"]
        assert fmt["type"] == "json_schema" and fmt["json_schema"]["schema"] == answer_schema()
        assert fmt["json_schema"]["schema"]["properties"]["triples"]["items"]["properties"]["predicate"]["enum"][:2] == ["left of", "right of"]
    got = [[(t["subject"], t["predicate"], t["object"]) for t in r["triples"]] for r in built["triples"].rows[:4]]
    assert got == [[("lamp", "near", "wall")], [("bin", "near", "wall")], [("crate", "near", "wall")], [("tree", "near", "wall")]]
    assert built["triples"].manifest["report"]["info"]["quality"]["empty_fraction"] == 0.0


# ---- the other modes and a server that refuses the schema ---------------------------------------
def backend(url: str, **kw: Any) -> OpenAITripleBackend:
    return OpenAITripleBackend(OpenAITriplesConfig(base_url=url, model="m", backoff_s=0.01, max_retries=0, **kw), 16)


def test_guided_modes_use_vllms_fields_and_off_sends_none() -> None:
    with OpenAIStub(responder=lambda body: '{"triples": []}') as stub:
        for mode in ("guided", "guided_json", "off"):
            backend(stub.base_url, structured=mode).triples_batch(["a lamp is near the door."])
    guided, old, off = stub.requests
    assert guided["structured_outputs"] == {"json": answer_schema()} and "response_format" not in guided
    assert old["guided_json"] == answer_schema() and "structured_outputs" not in old
    assert not {"response_format", "structured_outputs", "guided_json"} & set(off)


def refusing(body: dict[str, Any]) -> Any:
    if "response_format" in body:
        return (400, "1 validation error: response_format: Input should be 'text' or 'json_object'")
    return '[["lamp", "near", "door"]]'


def test_auto_drops_a_refused_schema_once_and_says_so(tmp_path: Path) -> None:
    with OpenAIStub(responder=captioning(refusing)) as stub:
        built = build(project(tmp_path, IMAGES, llm_toml(stub.base_url)))
        asked = [r for r in stub.requests if not image_bytes(r)]
    rows = built["triples"].rows
    assert all(r["parsed"] and r["triples"] == [{"subject": "lamp", "predicate": "near", "object": "door"}] for r in rows)
    refused = [r for r in asked if "response_format" in r]
    assert 1 <= len(refused) <= 4 and len(asked) == len(refused) + 4  # each refused request sent again, the rest plain
    rep = built["triples"].manifest["report"]
    assert rep["info"]["schema_dropped"] == len(refused) and rep["counters"]["failed"] == 0
    assert any("refused the answer schema" in w and "structured" in w for w in rep["warnings"])


def test_an_explicit_schema_mode_refused_is_a_config_error_naming_the_setting() -> None:
    with OpenAIStub(responder=refusing) as stub:
        with pytest.raises(ConfigError, match=r"stages\.triples\.openai\.structured = \"auto\""):
            backend(stub.base_url, structured="json_schema").triples_batch(["a lamp is near the door."])
        assert len(stub.requests) == 1


def test_strict_modes_read_json_only() -> None:
    with OpenAIStub(responder=lambda body: "Sure: (lamp, near, door)") as stub:
        strict = backend(stub.base_url, structured="json_schema").triples_batch(["a lamp is near the door."])
        loose = backend(stub.base_url, structured="auto").triples_batch(["a lamp is near the door."])
    assert (strict[0].parsed, strict[0].triples) == (False, [])
    assert (loose[0].parsed, loose[0].triples) == (True, [("lamp", "near", "door")])
    assert parse_llm_triples('```json\n{"triples": [["lamp", "near", "door"]]}\n```', strict=True) == [("lamp", "near", "door")]


# ---- the checks themselves ------------------------------------------------------------------------
def test_checks_keep_real_readings_and_drop_echoes() -> None:
    checks = AnswerChecks(DEFAULT_PROMPT, CAPTION_SLOT, parse_llm_triples(DEFAULT_PROMPT.replace(CAPTION_SLOT, " ")) or [])
    assert checks.examples == {("chair", "left of", "table"), ("plant", "on", "table"), ("table", "in", "kitchen")}
    # the example is a fine answer where the caption says it
    assert checks.keep([("chair", "left of", "table")], "two chairs are left of a table.") == ([("chair", "left of", "table")], 0)
    assert checks.keep([("chair", "left of", "table")], "a lamp is near the door.") == ([], 1)
    mixed = [("subject", "predicate", "object"), ("lamp", "near", "door"), ("thing", "near", "item")]
    assert checks.keep(mixed, "a lamp is near the door.") == ([("lamp", "near", "door")], 2)
    assert checks.keep([("object", "on", "table")], "an object is on the table.") == ([("object", "on", "table")], 0)
    assert checks.echoes_prompt(DEFAULT_PROMPT.replace(CAPTION_SLOT, "a lamp is near the door."))
    assert not checks.echoes_prompt(EXAMPLE_ANSWER)  # an answer equal to the example is not an echo of the prompt
    assert not checks.echoes_prompt('[["lamp", "near", "door"]]')


def test_a_low_quality_threshold_warns_on_the_rules_backend(tmp_path: Path) -> None:
    blank = jpeg(np.full((72, 96, 3), 128, np.uint8))  # nothing in view: a caption without a relation
    root = project(tmp_path, [*IMAGES, blank], "\n[stages.triples]\nquality_warn_above = 0.0\n")
    built = build(root)
    rep = built["triples"].manifest["report"]
    q = rep["info"]["quality"]
    assert set(q) == {"empty_fraction", "placeholder_fraction", "unknown_predicate_fraction", "unparsed_fraction", "warn_above"}
    assert q["empty_fraction"] > 0 and q["placeholder_fraction"] == 0.0 and q["warn_above"] == 0.0
    assert any("answers with no triple, more than quality_warn_above = 0" in w for w in rep["warnings"])
    assert rep["counters"]["empty_answers"] == sum(1 for r in built["triples"].rows if not r["triples"])


# ---- captions that repeat their prompt ----------------------------------------------------------
def test_a_vlm_answering_with_its_prompt_gives_failed_captions(tmp_path: Path) -> None:
    def responder(body: dict[str, Any]) -> Any:
        if IMAGES.index(image_bytes(body)[0]) % 4 == 0:  # 2 of 8 frames
            return "Describe this robot camera image for a scene graph. Name every distinct object you can see"
        return "a lamp is near the door."

    with OpenAIStub(responder=responder) as stub:
        toml = f'\n[stages.caption]\nbackend = "openai"\nmax_failed_fraction = 0.5\nquality_warn_above = 0.2\n'
        toml += f'[stages.caption.openai]\nbase_url = "{stub.base_url}"\n'
        root = project(tmp_path, IMAGES, toml)
        built = build(root, "caption")
        with pytest.raises(BackendError, match="2 of them because the model answered with its own prompt"):
            build(root, "caption", overrides=["caption.max_failed_fraction=0.1", "caption.openai.max_tokens=100"])
    rows = built["caption"].rows
    assert [r["ok"] for r in rows] == [i % 4 != 0 for i in range(8)]
    assert all(r["caption"] == "" for r in rows if not r["ok"])
    rep = built["caption"].manifest["report"]
    assert (rep["counters"]["rejected"], rep["counters"]["rejected_frames"]) == (2, 2)
    assert rep["info"]["quality"] == {"empty_fraction": 0.0, "placeholder_fraction": 0.25, "warn_above": 0.2}
    assert any("2 of 8 (25%) captions that only repeat the prompt" in w for w in rep["warnings"])
    summary = runner(root).scene_summaries(runner(root).plan("caption"))
    assert any(s.startswith("scene A: caption: 2 of 8 (25%) captions that only repeat") for s in summary), summary


def test_the_default_prompt_asks_for_what_the_schema_takes() -> None:
    """A backend that sends no schema (structured = "off", vLLM) has only the prompt: it asked for a JSON array
    over 7 predicates, so a model was never told of 'in' and 'part of', the containment the scene graphs keep."""
    from stages.triples.answer_schema import answer_schema
    from stages.triples.vocab import CONTAINMENT, PREDICATES

    assert all(p in DEFAULT_PROMPT for p in PREDICATES) and CONTAINMENT <= set(PREDICATES)
    example = parse_llm_triples(DEFAULT_PROMPT.replace(CAPTION_SLOT, " "))
    assert example and {p for _, p, _ in example} & CONTAINMENT  # the example shows containment
    shape = answer_schema()
    start = DEFAULT_PROMPT.index('{"triples"')
    answer, _ = json.JSONDecoder().raw_decode(DEFAULT_PROMPT[start:])
    assert set(answer) == set(shape["required"]) and all(set(t) == set(shape["properties"]["triples"]["items"]["required"]) for t in answer["triples"])
