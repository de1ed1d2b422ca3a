"""A recording must count once: overlapping patterns name a file once, and two files of one content stop training."""

from __future__ import annotations

import shutil
from pathlib import Path

from pipeline.config import load_config
from stages import default_registry
from tests.conftest import run_cli
from tests.fixtures.recordings import make_scene, write_mcap


def _project(root: Path, recordings: str) -> Path:
    write_mcap(root / "data" / "a.mcap", make_scene(phases=(("move", 12.0),), width=160, height=120))
    (root / "hyperdcm.toml").write_text(f'[project]\nname = "t"\n[store]\npath = "artifacts"\n[scenes.A]\nrecordings = {recordings}\n')
    return root


def test_overlapping_patterns_name_each_file_once(tmp_path: Path) -> None:
    root = _project(tmp_path, '["data/*.mcap", "data/a.mcap", "data/../data/a.mcap"]')
    (root / "data" / "b.mcap").write_bytes(b"")  # a second file the pattern matches
    loaded = load_config(root / "hyperdcm.toml", (), default_registry().names)
    assert loaded.recordings("A") == [("data/a.mcap", root / "data" / "a.mcap"), ("data/b.mcap", root / "data" / "b.mcap")]


def test_two_recordings_of_one_content_stop_training_naming_both(tmp_path: Path) -> None:
    root = _project(tmp_path, '["data/a.mcap", "data/copy.mcap"]')
    shutil.copy(root / "data" / "a.mcap", root / "data" / "copy.mcap")
    run_cli(["run", "decode", "--scene", "A"], root, check=True)
    proc = run_cli(["train", "--method", "none", "--epochs-per-scene", "1"], root)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stderr.strip().startswith("error: scene A: recordings data/a.mcap and data/copy.mcap hold the same content"), proc.stderr
    assert "remove one of them from scenes.A.recordings" in proc.stderr
    assert not (root / "artifacts" / "runs").exists() or not any((root / "artifacts" / "runs").iterdir())  # no run was started
