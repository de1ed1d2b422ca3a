"""A misbehaving OpenAI-compatible server: every unusable answer is a counted failure, never a caption.

Each test starts its own loopback server (127.0.0.1, bounded in time) in one
misbehaviour mode and checks what the client and the caption stage make of it.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.errors import BackendError, ConfigError
from stages.caption.backends.openai_compat import OpenAICaptioner
from stages.caption.config import OpenAICaptionConfig
from tests.caption_plugin import build, jpeg, project, synthetic_scene
from tests.openai_stub import HostileServer, OpenAIStub, chat_answer

IMAGE = jpeg(synthetic_scene(0))


def captioner(url: str, **kw: object) -> OpenAICaptioner:
    base: dict[str, object] = {"base_url": url, "model": "m", "backoff_s": 0.01, "timeout_s": 3.0, "max_retries": 1}
    base.update(kw)
    return OpenAICaptioner(OpenAICaptionConfig(**base))  # type: ignore[arg-type]


UNUSABLE = {
    "list": (b"[1, 2, 3]", "not an object"),
    "null": (b"null", "not an object"),
    "string": (b'"hello"', "not an object"),
    "no choices": (b'{"message": "hello"}', "no choices"),
    "empty content": (chat_answer(""), "content is empty"),
    "blank content": (chat_answer("  \n "), "content is empty"),
    "null content": (chat_answer(None), "no text content"),
    "list content": (chat_answer(["a", 1]), "content is empty"),
    "number content": (chat_answer(7), "no text content"),
    "huge content": (chat_answer("x" * 600_000), "characters, more than stages.caption.openai.max_tokens = "),
    "huge body": (b" " * (3 << 20), "longer than stages.caption.openai.max_answer_bytes"),
}


@pytest.mark.parametrize("mode", sorted(UNUSABLE))
def test_an_unusable_200_is_a_retried_failure(mode: str) -> None:
    body, message = UNUSABLE[mode]
    with HostileServer(("raw", body)) as srv:
        cap = captioner(srv.base_url)
        assert cap.caption_batch([IMAGE]) == [None]
        assert len(srv.seen) == 2 and cap.client.attempts == 2  # retried once
        assert cap.client.failed == 1
        assert message in cap.client.last_error and "(after 2 attempts)" in cap.client.last_error


def test_a_redirect_is_not_followed_and_the_key_stays_home(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOSTILE_KEY", "sekret")
    with OpenAIStub() as elsewhere, HostileServer(("redirect", elsewhere.base_url + "/chat/completions")) as srv:
        cap = captioner(srv.base_url, api_key_env="HOSTILE_KEY")
        with pytest.raises(ConfigError, match=r"stages\.caption\.openai\.base_url: .* answered HTTP 302, a redirect to http://127\.0\.0\.1:\d+/v1/chat/completions; redirects are not followed"):
            cap.caption_batch([IMAGE])
        assert srv.seen[0][2]["Authorization"] == "Bearer sekret" and srv.seen[0][0] == "POST"
        assert elsewhere.requests == [] and elsewhere.headers == []  # nothing, and no key, reached the other origin


def test_a_trickling_server_meets_the_total_deadline() -> None:
    with HostileServer(("trickle", 6.0)) as srv:
        cap = captioner(srv.base_url, timeout_s=0.8, max_retries=0)
        assert cap.caption_batch([IMAGE]) == [None]
        # each byte came within the timeout, the whole answer did not: the client gave up while the server
        # was still sending (ordered by events, not by a wall-clock bound a loaded machine could break)
        assert not srv.trickled_to_end
        assert "timed out after 0.8 s (after 1 attempt)" in cap.client.last_error


def test_a_400_is_one_attempt_and_fastapi_detail_is_text() -> None:
    detail = json.dumps({"detail": [{"loc": ["body", "messages"], "msg": "field required", "type": "missing"}]}).encode()
    with HostileServer(("status", (400, detail))) as srv:
        cap = captioner(srv.base_url, max_retries=3)
        assert cap.caption_batch([IMAGE]) == [None]
        assert len(srv.seen) == 1
        assert cap.client.last_error == "HTTP 400 (field required) (after 1 attempt)"
    with HostileServer(("status", (422, b'{"detail": "model is loading"}'))) as srv:
        cap = captioner(srv.base_url, max_retries=0)
        cap.caption_batch([IMAGE])
        assert cap.client.last_error == "HTTP 422 (model is loading) (after 1 attempt)"


def test_the_stage_never_caches_an_unusable_answer_as_a_caption(tmp_path: Path) -> None:
    images = [jpeg(synthetic_scene(i)) for i in range(4)]
    with HostileServer(("raw", b'{"message": "hello"}')) as srv:
        toml = (
            f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{srv.base_url}"\n'
            "max_retries = 0\nbackoff_s = 0.01\n"
        )
        root = project(tmp_path, images, toml)
        with pytest.raises(BackendError, match=r"4 of 4 distinct frames failed.*no choices in the answer"):
            build(root, "caption")
        assert not list((root / "artifacts").glob("caption/*/*/manifest.json"))  # nothing committed
    with OpenAIStub() as good:  # the same key against a good server: asked again, not reused
        built = build(root, "caption", [f"caption.openai.base_url={good.base_url}"])["caption"]
        assert len(good.requests) == 4 and all(r["ok"] and r["caption"].startswith("caption ") for r in built.rows)


@pytest.mark.parametrize("url", ["http://[::1", "http://127.0.0.1:abc/v1", "http://exa mple.com/v1", "http:///v1"])
def test_a_base_url_that_is_no_url_is_a_config_error_before_any_request(url: str) -> None:
    """A non-numeric port or a space failed every frame as 'unreachable' (exit 10, retry records); '[::1' was exit 70."""
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=r"(?s)base_url.*not a valid URL"):
        OpenAICaptionConfig(base_url=url, model="m")


@pytest.mark.parametrize("key", ["a\nb", "€uro", "tab\there"])
def test_an_api_key_no_header_can_carry_is_named_without_being_printed(key: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A key with a line break or a non-ASCII character ended in the HTTP library's error, which printed the key."""
    from pipeline.errors import ConfigError

    monkeypatch.setenv("HOSTILE_KEY", key)
    with pytest.raises(ConfigError, match="environment variable HOSTILE_KEY .*export it again") as info:
        captioner("http://127.0.0.1:9/v1", api_key_env="HOSTILE_KEY")
    assert key not in str(info.value)
