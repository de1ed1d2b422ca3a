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
    # said before anything is built: it used to send the user to `run extract` first, and refuse after
    for _built in (False, True):
        proc = run_cli(["train", "--method", "none", "--epochs-per-scene", "1"], root)
        assert proc.returncode == 2 and "hold the same content" in proc.stderr, (proc.stdout, proc.stderr)
        run_cli(["run", "decode", "--scene", "A"], root, check=True)
    proc = run_cli(["train", "--method", "none", "--epochs-per-scene", "1"], root)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stderr.strip().startswith("error: scene A: recordings data/a.mcap and data/copy.mcap hold the same content"), proc.stderr
    assert "remove one of them from scenes.A.recordings" in proc.stderr
    assert not (root / "artifacts" / "runs").exists() or not any((root / "artifacts" / "runs").iterdir())  # no run was started


def test_run_builds_one_content_once_and_says_the_two_names_are_one_recording(tmp_path: Path) -> None:
    """It said "1 built, 1 reused from another process" (there was no other process) and nothing of the twin."""
    root = _project(tmp_path, '["data/a.mcap", "data/copy.mcap"]')
    shutil.copy(root / "data" / "a.mcap", root / "data" / "copy.mcap")
    proc = run_cli(["run", "decode", "--scene", "A"], root, check=True)
    assert proc.stdout.startswith("1 built, 0 reused from another process, 1 cached"), proc.stdout
    assert "WARNING scene A: recordings data/a.mcap and data/copy.mcap hold the same content" in proc.stderr, proc.stderr
    assert "remove one from scenes.A.recordings" in proc.stderr
    assert len(list((root / "artifacts").rglob("manifest.json"))) == 1
