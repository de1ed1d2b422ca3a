"""An extraction interrupted part-way through a journalled stage ends, once rerun, exactly where a build
that was never interrupted ends: same rows, same counters, same warnings."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from stages.triples.backends.base import RulesBackend
from tests.caption_plugin import build, jpeg, project, synthetic_scene

IMAGES = [jpeg(synthetic_scene(i)) for i in range(24)]
#: small shards, so an interruption falls between journalled shards (shard_size is not part of the key)
OVERRIDES = ["triples.max_triples=1", "triples.shard_size=4"]


def _interrupt_after(monkeypatch: pytest.MonkeyPatch, calls: int, backend: type = RulesBackend, method: str = "triples_batch") -> None:
    """Ctrl-C in ``backend.method`` (default: the rules backend) once ``calls`` shards are answered (and journalled)."""
    real = getattr(backend, method)
    seen = {"n": 0}

    def interrupted(self: Any, batch: list[Any]) -> Any:
        seen["n"] += 1
        if seen["n"] > calls:
            raise KeyboardInterrupt
        return real(self, batch)

    monkeypatch.setattr(backend, method, interrupted)


def _report(built: dict[str, Any]) -> dict[str, Any]:
    report: dict[str, Any] = built["triples"].manifest["report"]
    return report


def test_resumed_triples_count_and_warn_about_answers_capped_before_the_interruption(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole = build(project(tmp_path / "whole", IMAGES), overrides=OVERRIDES)
    capped = _report(whole)["counters"]["capped_answers"]
    assert capped > 4, "the synthetic scenes should give captions with two or more relations in several shards"

    root = project(tmp_path / "cut", IMAGES)
    with monkeypatch.context() as m:
        _interrupt_after(m, 2)
        with pytest.raises(KeyboardInterrupt):
            build(root, overrides=OVERRIDES)
    resumed = build(root, overrides=OVERRIDES)

    assert resumed["triples"].key == whole["triples"].key
    assert resumed["triples"].rows == whole["triples"].rows
    got, want = _report(resumed), _report(whole)
    assert got["counters"]["resumed"] == 8  # two shards of four distinct captions came from the journal
    assert got["counters"]["resumed"] + got["counters"]["computed"] == want["counters"]["computed"]
    assert got["counters"]["capped_answers"] == capped
    assert got["warnings"] == want["warnings"]
    assert any(f"{capped} answers held more than stages.triples.max_triples = 1" in w for w in got["warnings"])


def test_triples_resumed_wholly_from_the_journal_still_warn_about_capped_answers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole = build(project(tmp_path / "whole", IMAGES), overrides=OVERRIDES)
    root = project(tmp_path / "cut", IMAGES)
    # every shard journalled, then the run dies before the entry commits: the rerun asks the backend nothing
    from pipeline.store import ArtifactStore

    real_commit = ArtifactStore.commit

    def dies_before_triples_commit(self: ArtifactStore, staging: Any, writer: Any, manifest: Any, **kw: Any) -> Any:
        if manifest["stage"] == "triples":
            raise KeyboardInterrupt
        return real_commit(self, staging, writer, manifest, **kw)

    with monkeypatch.context() as m:
        m.setattr(ArtifactStore, "commit", dies_before_triples_commit)
        with pytest.raises(KeyboardInterrupt):
            build(root, overrides=OVERRIDES)
    resumed = build(root, overrides=OVERRIDES)

    got, want = _report(resumed), _report(whole)
    assert got["counters"]["computed"] == 0
    assert got["counters"]["capped_answers"] == want["counters"]["capped_answers"]
    assert got["warnings"] == want["warnings"]
    assert resumed["triples"].rows == whole["triples"].rows


def _caption_toml(base_url: str) -> str:
    return (
        f'\n[stages.caption]\nbackend = "openai"\nshard_size = 2\n[stages.caption.openai]\nbase_url = "{base_url}"\n'
        'model = "served-name"\nconcurrency = 1\n'
    )


def _interrupt_captions_after(monkeypatch: pytest.MonkeyPatch, calls: int) -> None:
    from stages.caption.backends.openai_compat import OpenAICaptioner

    _interrupt_after(monkeypatch, calls, OpenAICaptioner, "caption_batch")


def test_a_rerun_resumed_against_a_server_serving_another_model_is_a_counted_warning(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tests.openai_stub import OpenAIStub

    images = IMAGES[:6]
    with OpenAIStub() as stub:  # answers "caption <digest>" as the model the request names
        root = project(tmp_path, images, _caption_toml(stub.base_url))
        with monkeypatch.context() as m:
            _interrupt_captions_after(m, 1)
            with pytest.raises(KeyboardInterrupt):
                build(root, "caption")

        def restarted(body: dict) -> str:  # the server came back with other weights, answering as their name
            body["model"] = "other-weights"
            return f"a chair is next to a table {len(stub.requests)}."

        stub.responder = restarted
        resumed = build(root, "caption")
    report = resumed["caption"].manifest["report"]
    assert report["counters"]["resumed"] == 2  # the first shard of two distinct frames came from the journal
    assert report["counters"]["mixed_model_answers"] == 2
    assert report["info"]["backend_counts_cover"] == "this run's 4 answers; 2 came from the journal"
    warning = next(w for w in report["warnings"] if "served models" in w)
    assert "came from 2 served models: 'other-weights' (4), 'served-name' (2)" in warning
    assert "`hyperdcm-pipe run caption --force`" in warning


def test_one_served_model_across_a_resume_gives_no_mixed_model_warning(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from tests.openai_stub import OpenAIStub

    with OpenAIStub() as stub:
        root = project(tmp_path, IMAGES[:6], _caption_toml(stub.base_url))
        with monkeypatch.context() as m:
            _interrupt_captions_after(m, 1)
            with pytest.raises(KeyboardInterrupt):
                build(root, "caption")
        resumed = build(root, "caption")
    report = resumed["caption"].manifest["report"]
    assert report["counters"]["resumed"] == 2
    assert "mixed_model_answers" not in report["counters"]
    assert not any("served models" in w for w in report["warnings"])


def test_a_journal_from_before_a_nullable_column_is_resumed_not_recomputed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pyarrow.parquet as pq

    from stages.triples.stage import shard_schema

    root = project(tmp_path, IMAGES)
    with monkeypatch.context() as m:
        _interrupt_after(m, 2)
        with pytest.raises(KeyboardInterrupt):
            build(root, overrides=OVERRIDES)
    # rewrite the journal as the code before `served_model` wrote it
    shards = [p for p in (root / "artifacts").rglob("*.parquet") if "served_model" in pq.read_schema(p).names]
    assert len(shards) == 2, shards
    for p in shards:
        pq.write_table(pq.read_table(p).drop_columns(["served_model"]), p)
    assert "served_model" in shard_schema().names
    resumed = build(root, overrides=OVERRIDES)
    assert _report(resumed)["counters"]["resumed"] == 8
