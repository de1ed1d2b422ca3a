"""The offline captioner on footage that is not the simulator's, and scenes whose graphs are mostly empty."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from stages.caption.config import DEFAULT_PALETTE
from tests.conftest import run_cli
from tests.fixtures.recordings import make_scene, write_mcap

SIMULATOR = {"hyperdcm_sim": {"generator": "hyperdcm-pipe sim", "theme": "office"}}
# the words only the simulator's palette and background model would say
PALETTE_WORDS = sorted(DEFAULT_PALETTE) + ["floor", "wall", "sky", "ground"]


def office_frame(i: int) -> np.ndarray:
    """A frame in the colours real offices have: a blue globe, a pink curtain, a red patch, orange on azure."""
    img = np.full((240, 320, 3), 200, np.uint8)
    cv2.circle(img, (60 + i % 5, 150), 30, (200, 60, 20), -1)  # blue (BGR) globe
    cv2.rectangle(img, (230, 20), (300, 200), (180, 105, 255), -1)  # pink curtain
    cv2.rectangle(img, (120, 190), (160, 230), (0, 0, 220), -1)  # red patch
    cv2.rectangle(img, (140, 60), (210, 120), (255, 160, 0), -1)  # azure shelf
    cv2.rectangle(img, (150, 30), (200, 62), (0, 128, 255), -1)  # orange box on it
    return img


def _project(root: Path, recording: Path, extra: str = "") -> Path:
    (root / "hyperdcm.toml").write_text(
        f'[project]\nname = "office"\n[store]\npath = "artifacts"\n[scenes.A]\nrecordings = ["{recording}"]\n{extra}'
    )
    return root


def _captions(root: Path) -> list[str]:
    from pipeline.config import load_config
    from pipeline.runner import make_runner
    from stages import default_registry

    registry = default_registry()
    runner = make_runner(load_config(root / "hyperdcm.toml", (), registry.names), registry)
    node = next(n for n in runner.plan("caption").nodes if n.stage == "caption")
    assert node.entry is not None
    return node.entry.read(["caption"]).column("caption").to_pylist()


@pytest.fixture(scope="module")
def drive() -> object:
    return make_scene(phases=(("move", 12.0),))


def test_no_simulator_word_on_footage_without_platform_metadata(drive: object, tmp_path: Path) -> None:
    frames = [office_frame(i) for i in range(7)]
    rec = write_mcap(tmp_path / "office.mcap", drive, images=frames)  # type: ignore[arg-type]
    root = _project(tmp_path, rec)
    proc = run_cli(["run", "caption", "--scene", "A"], root)
    assert proc.returncode == 0, proc.stderr
    captions = _captions(root)
    assert captions and all(captions)
    words = {w for c in captions for w in re.findall(r"[a-z]+", c)}
    assert not words & set(PALETTE_WORDS), words & set(PALETTE_WORDS)
    assert any("object" in c and (" left of " in c or " right of " in c) for c in captions)
    assert "transformers" in proc.stdout + proc.stderr  # the warning names the real backends


def test_the_same_frames_from_the_simulator_or_with_a_configured_palette_are_named(drive: object, tmp_path: Path) -> None:
    frames = [office_frame(i) for i in range(7)]
    sim = write_mcap(tmp_path / "sim" / "sim.mcap", drive, images=frames, metadata=SIMULATOR)  # type: ignore[arg-type]
    root = _project(tmp_path / "sim", sim)
    run_cli(["run", "caption", "--scene", "A"], root, check=True)
    sim_words = {w for c in _captions(root) for w in re.findall(r"[a-z]+", c)}
    assert {"car", "chair"} <= sim_words  # blue and red through the simulator's palette
    office = write_mcap(tmp_path / "own" / "office.mcap", drive, images=frames)  # type: ignore[arg-type]
    root = _project(tmp_path / "own", office, '[stages.caption.heuristic.palette]\nglobe = { colour = "blue", hue_deg = 210 }\n')
    run_cli(["run", "caption", "--scene", "A"], root, check=True)
    own = " ".join(_captions(root))
    assert "globe" in own and "car" not in own


def test_a_mono_camera_scene_warns_that_its_graphs_are_empty(drive: object, tmp_path: Path) -> None:
    rec = write_mcap(tmp_path / "mono.mcap", drive, image_kind="raw", encoding="mono8")  # type: ignore[arg-type]
    root = _project(tmp_path, rec)
    proc = run_cli(["run", "graph", "--scene", "A"], root)
    assert proc.returncode == 0, proc.stderr
    summary = [line for line in proc.stderr.splitlines() if line.startswith("WARNING scene A: graph:")]
    assert len(summary) == 1 and "are empty" in summary[0] and 'caption.backend = "transformers"' in summary[0]
    shown = run_cli(["cache", "ls", "--stage", "graph", "--format", "json"], root, check=True)
    import json

    key = json.loads(shown.stdout)["entries"][0]["key"]
    manifest = json.loads(run_cli(["cache", "show", key], root, check=True).stdout)
    assert manifest["report"]["counters"]["mostly_empty"] == 1
    assert manifest["report"]["counters"]["empty_graphs"] > manifest["report"]["counters"]["frames"] / 2


def test_init_without_demo_writes_a_project_safe_for_real_recordings(tmp_path: Path) -> None:
    import json

    run_cli(["init"], tmp_path, check=True)
    text = (tmp_path / "hyperdcm.toml").read_text()
    assert "data/sim" not in text and "[[scenes.A.per_recording]]" in text  # the per-recording example, commented
    shown = json.loads(run_cli(["config", "show", "--format", "json"], tmp_path, check=True).stdout)
    assert shown["stages"]["caption"]["heuristic"]["footage"] == "other"
    assert shown["stages"]["decode"]["motion_check"] == "error" and shown["stages"]["decode"]["pose_pairing"] == "auto"
    demo = tmp_path / "demo"
    demo.mkdir()
    run_cli(["init", "--demo"], demo, check=True)
    assert "footage" not in (demo / "hyperdcm.toml").read_text().replace("# footage", "")
