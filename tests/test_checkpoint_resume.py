"""Only what a checkpoint holds is reported as a damaged checkpoint; other errors while resuming are themselves.

The trainer is built without data (as in ``test_paired_seeds``) and resumed from a
checkpoint of its own, so nothing is trained.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from continual.cluster_memory import ClusterMemory
from training.checkpoint import CheckpointError, Position, load_checkpoint, save_checkpoint
from training.memory_view import memory_from_checkpoint
from tests.test_cluster_memory import refs
from tests.test_paired_seeds import _trainer


def _resumable(tmp_path: Path, **position: Any) -> Any:
    trainer = _trainer(tmp_path, "none", 0)
    payload = trainer._payload(Position(), None)
    payload["position"] = {**payload["position"], **position}
    save_checkpoint(trainer.run_dir.checkpoints, payload)
    return trainer


def test_an_error_loading_scenes_is_not_reported_as_a_damaged_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    trainer = _resumable(tmp_path)

    def broken(upto: int) -> None:
        raise ValueError("a bug in scene loading")

    monkeypatch.setattr(trainer, "_ensure_scenes", broken)
    with pytest.raises(ValueError, match="a bug in scene loading") as info:
        trainer._resume(*trainer._resume_state())
    assert not isinstance(info.value, CheckpointError)


@pytest.mark.parametrize(
    ("position", "why"),
    [({"stage": 1}, "its stage 1 is not one of the run's 1 scenes"), ({"epoch": "two"}, "position.epoch is 'two', not int")],
)
def test_bad_position_contents_are_a_damaged_checkpoint(tmp_path: Path, position: dict[str, Any], why: str) -> None:
    trainer = _resumable(tmp_path, **position)
    latest = trainer.run_dir.checkpoints / "latest.pt"
    with pytest.raises(CheckpointError, match=rf"{latest}: not a checkpoint this version can use \(\w+Error: {why}\)"):
        trainer._resume(*trainer._resume_state())


def _memory_checkpoint(tmp_path: Path) -> tuple[dict[str, Any], Any, Path]:
    trainer = _trainer(tmp_path, "hyp", 0)
    payload = trainer._payload(Position(), None)
    memory = ClusterMemory(max_clusters=2, capacity=3, tau=0.5, geometry="euclidean")
    memory.insert_many(np.array([[0.0, 0.0], [0.1, 0.0], [3.0, 0.0]]), refs([0, 1, 2]))
    payload["method"] = {"memory": memory.state_dict()}
    path = save_checkpoint(trainer.run_dir.checkpoints, payload)
    return load_checkpoint(path), trainer.spec, path


def test_memory_show_reports_a_summary_bug_as_itself(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    state, spec, path = _memory_checkpoint(tmp_path)
    summary = memory_from_checkpoint(state, spec, path)
    assert [c["size"] for c in summary["clusters"]] == [2, 1] and summary["clusters"][0]["scenes"] == {"A": 2}

    def broken(self: ClusterMemory, names: list[str] | None = None) -> dict[str, Any]:
        raise KeyError("a bug in the summary")

    monkeypatch.setattr(ClusterMemory, "summary", broken)
    with pytest.raises(KeyError, match="a bug in the summary") as info:
        memory_from_checkpoint(state, spec, path)
    assert not isinstance(info.value, CheckpointError)


def test_memory_show_reports_bad_memory_contents_as_a_damaged_checkpoint(tmp_path: Path) -> None:
    state, spec, path = _memory_checkpoint(tmp_path)
    del state["method"]["memory"]["num_clusters"]
    with pytest.raises(CheckpointError, match=rf"{path}: not a checkpoint this version can use \(KeyError: 'num_clusters'\)"):
        memory_from_checkpoint(state, spec, path)
