"""The stages after decode fed degenerate or hostile model answers: every bad answer is a counted
failure or an unread answer, never a crash from inside a library and never a stored reading."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.errors import ConfigError
from stages.triples.llm_output import parse_llm_triples
from tests.caption_plugin import build, jpeg, project, synthetic_scene
from tests.openai_stub import HostileServer, OpenAIStub, image_bytes
from tests.test_openai_hostile import IMAGE, captioner

IMAGES = [jpeg(synthetic_scene(i)) for i in range(6)]


def test_deeply_nested_json_answers_are_unread_not_a_crash() -> None:
    # json.loads raises RecursionError (not ValueError) past ~1000 levels
    for answer in ("[" * 3000 + "]" * 3000, "Here: " + "[" * 5000, '{"triples": ' * 3000):
        assert parse_llm_triples(answer) is None
        assert parse_llm_triples(answer, strict=True) is None


def test_bracket_garbage_is_not_parsed_once_per_bracket(monkeypatch: pytest.MonkeyPatch) -> None:
    # 16 000 characters is what max_tokens = 512 allows; the old scan tried a JSON parse from every opening
    # bracket (~25 s per answer and per retry). Counted, not timed: the parses tried stay a handful.
    import stages.triples.llm_output as llm_output

    parses: list[int] = []
    load = llm_output._load_loose
    monkeypatch.setattr(llm_output, "_load_loose", lambda text: parses.append(len(text)) or load(text))
    assert parse_llm_triples("[" * 16_000) is None
    assert parse_llm_triples("{\"a\": " * 3000) is None
    got = parse_llm_triples("noise " + "[x " * 4000 + ' then [["cup", "on", "table"]]')
    assert got == [("cup", "on", "table")]
    assert len(parses) <= 4, f"{len(parses)} parses tried"


def test_triples_stage_survives_a_nested_answer_and_counts_it(tmp_path: Path) -> None:
    def responder(body: dict) -> str:
        if image_bytes(body):
            return "a sofa is on the floor." if image_bytes(body)[0] == IMAGES[0] else "a lamp is near the door."
        text = body["messages"][0]["content"]
        return "[" * 3000 + "]" * 3000 if "sofa is on" in text else '[["lamp", "near", "door"]]'

    with OpenAIStub(responder=responder) as stub:
        toml = (
            f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\n'
            f'[stages.triples]\nbackend = "openai"\n[stages.triples.openai]\nbase_url = "{stub.base_url}"\n'
        )
        built = build(project(tmp_path, IMAGES, toml))
    rows = built["triples"].rows
    assert [r["parsed"] for r in rows] == [False] + [True] * 5
    assert rows[0]["triples"] == []
    counters = built["triples"].manifest["report"]["counters"]
    assert counters["unparsed"] == 1 and counters["triples"] == 5


def test_a_200_body_nested_too_deep_is_a_counted_failure() -> None:
    with HostileServer(("raw", b"[" * 100_000 + b"]" * 100_000)) as srv:
        cap = captioner(srv.base_url)
        assert cap.caption_batch([IMAGE]) == [None]
        assert cap.client.failed == 1 and cap.client.attempts == 2
        assert "nested too deep" in cap.client.last_error


def test_a_server_that_swaps_its_model_mid_run_is_a_counted_warning(tmp_path: Path) -> None:
    seen = {"n": 0}

    def responder(body: dict) -> str:
        seen["n"] += 1
        if seen["n"] > 2:  # the stub answers with the body's model name: what a restarted server would say
            body["model"] = "other-vlm"
        return f"caption {seen['n']}"

    with OpenAIStub(responder=responder) as stub:
        toml = (
            f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\n'
            'model = "first-vlm"\nconcurrency = 1\n'
        )
        built = build(project(tmp_path, IMAGES, toml), "caption")
    report = built["caption"].manifest["report"]
    assert report["counters"]["served_model_changes"] == 4
    assert report["info"]["served"]["model"] == "first-vlm"
    warning = next(w for w in report["warnings"] if "changed models mid-run" in w)
    assert "4 answers came from model 'other-vlm' after the server had answered as 'first-vlm'" in warning
    assert "`hyperdcm-pipe run caption --force`" in warning


def test_a_stuck_server_giving_every_frame_one_caption_is_a_counted_warning(tmp_path: Path) -> None:
    images = [jpeg(synthetic_scene(i)) for i in range(10)]
    with OpenAIStub(responder=lambda body: "a chair is left of a table.") as stub:
        toml = f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\n'
        built = build(project(tmp_path, images, toml), "caption")
    report = built["caption"].manifest["report"]
    assert report["counters"]["same_answer"] == 10
    assert any("10 of 10 distinct frames got the very same answer ('a chair is left of a table.')" in w for w in report["warnings"])


def test_distinct_captions_give_no_stuck_warning(tmp_path: Path) -> None:
    images = [jpeg(synthetic_scene(i)) for i in range(10)]
    with OpenAIStub() as stub:  # "caption <digest>": one caption per image
        toml = f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\n'
        built = build(project(tmp_path, images, toml), "caption")
    report = built["caption"].manifest["report"]
    assert report["counters"]["same_answer"] == 0
    assert not any("very same answer" in w for w in report["warnings"])


def test_an_echo_of_a_short_prompt_is_a_rejected_caption_not_a_caption(tmp_path: Path) -> None:
    # "Describe this image." is under the echo test's eight-word run: its echoes used to be stored as captions
    def responder(body: dict) -> str:
        return "Describe this image." if image_bytes(body)[0] in IMAGES[:2] else "Caption: a lamp is near the door."

    with OpenAIStub(responder=responder) as stub:
        toml = (
            f'\n[stages.caption]\nbackend = "openai"\nmax_failed_fraction = 0.5\n[stages.caption.openai]\n'
            f'base_url = "{stub.base_url}"\nprompt = "Describe this image."\n'
        )
        built = build(project(tmp_path, IMAGES, toml), "caption")
    rows = built["caption"].rows
    assert [r["ok"] for r in rows] == [False, False, True, True, True, True]
    assert [r["caption"] for r in rows[:2]] == ["", ""]
    counters = built["caption"].manifest["report"]["counters"]
    assert counters["rejected"] == counters["rejected_frames"] == counters["failed"] == 2


def test_only_short_prompts_move_the_key() -> None:
    from stages.caption.config import CaptionConfig
    from stages.caption.stage import CaptionStage
    from stages.triples.config import TriplesConfig
    from stages.triples.stage import TriplesStage

    stage = CaptionStage()
    assert stage.key_extras(CaptionConfig(backend="openai")) == {}
    assert stage.key_extras(CaptionConfig(backend="openai", openai={"prompt": "Describe this image."})) == {"short_prompt_echo_test": 1}
    triples = TriplesStage()
    # how LLM answers are read changed for every LLM backend (its version), not for the offline rules
    # parser: the demo's triples entries, and all built from them, keep their keys
    assert triples.version == "3" and triples.key_extras(TriplesConfig(backend="rules")) == {}
    assert triples.key_extras(TriplesConfig(backend="openai")) == {"backend_version": 2}
    short = triples.key_extras(TriplesConfig(backend="openai", openai={"prompt": "Triples of: {caption}"}))
    assert short == {"backend_version": 2, "short_prompt_echo_test": 1}


def test_a_triples_server_answering_every_caption_alike_is_a_counted_warning(tmp_path: Path) -> None:
    def responder(body: dict) -> str:
        if image_bytes(body):
            return "a lamp is near the door." if image_bytes(body)[0] in IMAGES[:3] else "a bin is on the floor."
        return '[["sofa", "on", "rug"]]'  # stuck on one answer, whatever the caption says

    with OpenAIStub(responder=responder) as stub:
        toml = (
            f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\n'
            f'[stages.triples]\nbackend = "openai"\n[stages.triples.openai]\nbase_url = "{stub.base_url}"\n'
        )
        built = build(project(tmp_path, IMAGES, toml))
    report = built["triples"].manifest["report"]
    assert report["counters"]["unfounded_answers"] == report["counters"]["frames_with_caption"] == 6
    assert any("6 of 6 (100%) answers name nothing their caption mentions" in w for w in report["warnings"])


def test_founded_answers_are_not_unfounded_in_any_script() -> None:
    from stages.triples.quality import founded

    def t(s: str, o: str) -> list[dict[str, str]]:
        return [{"subject": s, "predicate": "on", "object": o}]

    assert founded(t("cup", "table"), "Two cups on the table.")
    assert founded(t("椅子", "桌子"), "椅子在桌子旁边")
    assert founded(t("cafe", "street"), "A café by the road.")
    assert not founded(t("sofa", "rug"), "a lamp is near the door.")


def test_relation_words_as_entities_are_placeholders_not_triples(tmp_path: Path) -> None:
    def responder(body: dict) -> str:
        if image_bytes(body):
            return "a lamp is near the door." if image_bytes(body)[0] in IMAGES[:3] else "a bin is on the floor."
        if "lamp" in body["messages"][0]["content"].split("Caption:")[-1]:
            return '[["on", "on", "near"], ["lamp", "near", "door"]]'  # one reading kept
        return '[["on", "on", "on"]]'  # the format, not the scene: rejected twice, a failure

    with OpenAIStub(responder=responder) as stub:
        toml = (
            f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\n'
            f'[stages.triples]\nbackend = "openai"\nmax_failed_fraction = 0.5\n[stages.triples.openai]\n'
            f'base_url = "{stub.base_url}"\n'
        )
        built = build(project(tmp_path, IMAGES, toml))
    rows = built["triples"].rows
    assert [r["triples"] for r in rows[:3]] == [[{"subject": "lamp", "predicate": "near", "object": "door"}]] * 3
    assert [(r["triples"], r["parsed"]) for r in rows[3:]] == [([], False)] * 3
    report = built["triples"].manifest["report"]
    # 1 of 2 distinct captions failed: exactly max_failed_fraction = 0.5, which is accepted with a warning
    assert report["counters"]["rejected"] == 1 and report["counters"]["rejected_frames"] == 3
    assert any("1 got only echoes of the prompt or placeholder triples" in w for w in report["warnings"])
    assert report["info"]["placeholder_triples"] == 3  # one in the lamp's answer, one in each of the bin's two


def test_triples_stopped_mid_stage_resumes_without_asking_twice(tmp_path: Path) -> None:
    asked: list[str] = []
    state = {"fail_after": 4}

    def responder(body: dict) -> str | int:
        if image_bytes(body):
            return f"a lamp number {IMAGES.index(image_bytes(body)[0])} is near the door."
        caption = body["messages"][0]["content"].split("Caption:")[-1].strip()
        if len(asked) >= state["fail_after"]:
            return 401  # the key was revoked mid-run: a ConfigError that stops the stage at once
        asked.append(caption)
        return '[["lamp", "near", "door"]]'

    with OpenAIStub(responder=responder) as stub:
        toml = (
            f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\n'
            f'[stages.triples]\nbackend = "openai"\nshard_size = 2\n[stages.triples.openai]\n'
            f'base_url = "{stub.base_url}"\nconcurrency = 1\n'
        )
        root = project(tmp_path, IMAGES, toml)
        with pytest.raises(ConfigError, match="HTTP 401"):
            build(root)
        assert not list((root / "artifacts").glob("triples/*/*/manifest.json"))  # nothing half-done committed
        first = list(asked)
        state["fail_after"] = 10**6
        built = build(root)
    assert len(first) == 4 and len(asked) == 6 and sorted(set(asked)) == sorted(asked)  # each caption asked once
    counters = built["triples"].manifest["report"]["counters"]
    assert counters["resumed"] == 4 and counters["computed"] == 2 and counters["distinct_captions"] == 6
    assert all(r["triples"] for r in built["triples"].rows)


def test_numbered_instances_are_their_category_not_dropped() -> None:
    # "chair 2" used to read as a thing called "2": the triple was dropped, and an answer of such triples unread
    got = parse_llm_triples('[["chair 1", "left of", "chair 2"], ["robot 2", "on", "floor 3"], ["1", "on", "2"]]')
    assert got == [("chair", "left of", "chair"), ("robot", "on", "floor")]
