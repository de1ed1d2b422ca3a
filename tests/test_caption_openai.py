"""The openai caption backend against a loopback server: requests, concurrency, retries, failures."""

from __future__ import annotations

import hashlib
import threading
import time
from pathlib import Path

import pytest

from pipeline.errors import BackendError, ConfigError
from stages.caption.backends.openai_compat import OpenAICaptioner
from stages.caption.config import OpenAICaptionConfig
from tests.openai_stub import OpenAIStub, image_bytes
from tests.caption_plugin import build, jpeg, project, synthetic_scene


def cfg(stub: OpenAIStub, **kw: object) -> OpenAICaptionConfig:
    base: dict[str, object] = {"base_url": stub.base_url, "model": "tiny-vl", "backoff_s": 0.01, "timeout_s": 5.0}
    base.update(kw)
    return OpenAICaptionConfig(**base)  # type: ignore[arg-type]


def expected(data: bytes) -> str:
    return "caption " + hashlib.sha256(data).hexdigest()[:12]


IMAGES = [jpeg(synthetic_scene(i)) for i in range(6)]


def test_requests_carry_image_prompt_and_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TEST_VLM_KEY", "sekret")
    with OpenAIStub(api_key="sekret") as stub:
        cap = OpenAICaptioner(cfg(stub, api_key_env="TEST_VLM_KEY", prompt="say what you see", max_tokens=33))
        assert cap.caption_batch(IMAGES) == [expected(b) for b in IMAGES]
        body = stub.requests[0]
        assert body["model"] == "tiny-vl" and body["max_tokens"] == 33 and body["temperature"] == 0.0
        content = body["messages"][0]["content"]
        assert content[0] == {"type": "text", "text": "say what you see"}
        assert content[1]["image_url"]["url"].startswith("data:image/jpeg;base64,")
        assert sorted(b for r in stub.requests for b in image_bytes(r)) == sorted(IMAGES)  # bytes sent unchanged
        assert stub.headers[0]["Authorization"] == "Bearer sekret"
        assert cap.describe_info()["served"] == {"model": "tiny-vl", "system_fingerprint": "stub-1"}


def test_concurrency_is_limited() -> None:
    live = [0, 0]  # now, max
    lock = threading.Lock()

    def slow(body: dict) -> str:
        with lock:
            live[0] += 1
            live[1] = max(live[1], live[0])
        time.sleep(0.05)
        with lock:
            live[0] -= 1
        return "ok"

    with OpenAIStub(responder=slow) as stub:
        assert OpenAICaptioner(cfg(stub, concurrency=3)).caption_batch(IMAGES * 2) == ["ok"] * 12
    assert live[1] == 3


def test_timeout_and_500_are_retried_with_backoff() -> None:
    with OpenAIStub() as stub:
        stub.queue("delay", 1.5)  # first request outlives the 0.3 s timeout
        stub.queue("status", 500)  # the retry gets a 500
        cap = OpenAICaptioner(cfg(stub, timeout_s=0.3, concurrency=1, max_retries=3, backoff_s=0.05))
        t0 = time.perf_counter()
        assert cap.caption_batch(IMAGES[:2]) == [expected(IMAGES[0]), expected(IMAGES[1])]
        assert time.perf_counter() - t0 >= 0.3 + 0.05 + 0.1  # timeout, then backoff 0.05 and 0.1
        assert len(stub.requests) == 4 and cap.client.attempts == 4


def test_persistent_failure_gives_none_for_that_frame_only() -> None:
    bad = IMAGES[2]

    def flaky(body: dict) -> str | int:
        return 500 if image_bytes(body)[0] == bad else expected(image_bytes(body)[0])

    with OpenAIStub(responder=flaky) as stub:
        cap = OpenAICaptioner(cfg(stub, max_retries=2))
        out = cap.caption_batch(IMAGES[:4])
        assert out == [expected(IMAGES[0]), expected(IMAGES[1]), None, expected(IMAGES[3])]
        assert sum(image_bytes(r)[0] == bad for r in stub.requests) == 3  # 1 + 2 retries
        assert "HTTP 500" in cap.client.last_error


def test_bad_key_unreachable_server_and_wrong_route_are_config_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TEST_VLM_KEY", "wrong")
    with OpenAIStub(api_key="right") as stub:
        with pytest.raises(ConfigError, match=r"HTTP 401.*TEST_VLM_KEY"):
            OpenAICaptioner(cfg(stub, api_key_env="TEST_VLM_KEY")).caption_batch(IMAGES[:3])
        assert stub.requests == []  # rejected before any work
        with pytest.raises(ConfigError, match=r"404.*base_url"):
            OpenAICaptioner(cfg(stub, base_url=stub.base_url + "/v2")).caption_batch(IMAGES[:1])
        port = stub.base_url.rsplit(":", 1)[1].split("/")[0]
    # the stub is gone now: nothing listens on its port
    dead = OpenAICaptionConfig(base_url=f"http://127.0.0.1:{port}/v1", max_retries=1, backoff_s=0.01, timeout_s=2)
    with pytest.raises(ConfigError, match=r"stages\.caption\.openai\.base_url: cannot reach"):
        OpenAICaptioner(dead).caption_batch(IMAGES[:1])
    with pytest.raises(ValueError, match="http"):
        OpenAICaptionConfig(base_url="localhost:8000/v1")


def test_stage_commits_few_failures_refuses_many_and_resumes_only_the_failed(tmp_path: Path) -> None:
    images = [jpeg(synthetic_scene(i)) for i in range(10)]
    broken = {images[3], images[7]}
    state = {"down": True}

    def responder(body: dict) -> str | int:
        img = image_bytes(body)[0]
        return 500 if (state["down"] and img in broken) else expected(img)

    with OpenAIStub(responder=responder) as stub:
        toml = f'\n[stages.caption]\nbackend = "openai"\nshard_size = 4\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\nmax_retries = 0\n'
        root = project(tmp_path, images, toml)
        with pytest.raises(BackendError, match=r"2 of 10 distinct frames failed.*max_failed_fraction"):
            build(root, "caption")
        first = len(stub.requests)
        assert first == 10
        state["down"] = False
        built = build(root, "caption")["caption"]
        assert len(stub.requests) - first == 2  # only the two failures are asked again
        rows = built.rows
        assert [r["caption"] for r in rows] == [expected(b) for b in images] and all(r["ok"] for r in rows)
        rep = built.manifest["report"]
        assert rep["counters"]["resumed"] == 8 and rep["counters"]["captioned"] == 2
        assert rep["info"]["backend"] == "openai" and rep["info"]["prompt"]

        # within the limit the entry commits, failures flagged
        state["down"] = True
        built = build(root, "caption", ["caption.max_failed_fraction=0.25", "caption.openai.model=other"])["caption"]
        rows = built.rows
        assert [r["ok"] for r in rows] == [b not in broken for b in images]
        assert all(r["caption"] == "" for r in rows if not r["ok"])
        assert built.manifest["report"]["counters"]["failed"] == 2
        assert any("2 of 10" in w for w in built.manifest["report"]["warnings"])
