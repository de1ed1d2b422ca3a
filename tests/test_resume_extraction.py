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


def _interrupt_after(monkeypatch: pytest.MonkeyPatch, calls: int) -> None:
    """Ctrl-C in the rules backend once ``calls`` shards are answered (and journalled)."""
    real = RulesBackend.triples_batch
    seen = {"n": 0}

    def interrupted(self: RulesBackend, captions: list[str]) -> Any:
        seen["n"] += 1
        if seen["n"] > calls:
            raise KeyboardInterrupt
        return real(self, captions)

    monkeypatch.setattr(RulesBackend, "triples_batch", interrupted)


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
