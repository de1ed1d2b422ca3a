"""A user's own recordings (not the simulator's), from decode through training, the memory, the report and export.

The project is what `hyperdcm-pipe init` (without `--demo`) writes, with offline backends only: photo-like colour
footage (gradients, noise, furniture that shifts with the pose), a corridor whose images are all alike, and a small
grayscale (mono8) scene. Tests marked xfail(strict) describe problems that are not fixed yet (probe r6): each flips
to a failure once its fix lands, so the mark can come off.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import TINY_POLICY, run_cli
from tests.fixtures.recordings import Scene, make_scene, write_mcap

TINY = [a for s in TINY_POLICY for a in ("--set", s)]
TRAIN = ["--epochs-per-scene", "1", "--threads", "1", *TINY]
PALETTE_WORDS = {"chair", "car", "table", "sofa", "plant", "floor", "wall", "sky", "ground"}


# ---------------------------------------------------------------------------
# footage that is not the simulator's


def photo(x: float, y: float, yaw: float, i: int, w: int, h: int, seed: int) -> np.ndarray:
    """A photo-like BGR frame: a vertical gradient, a noisy floor, four muted boxes that shift with the pose."""
    rng = np.random.default_rng(seed * 100003 + i)
    img = np.zeros((h, w, 3), np.float32)
    t = np.linspace(0, 1, h)[:, None]
    img[..., 0], img[..., 1], img[..., 2] = 150 + 60 * t, 140 + 40 * t, 120 + 30 * t
    img[h // 2 :] = np.array([70, 90, 110]) + 30 * rng.standard_normal((h - h // 2, w, 1))
    shift = int((yaw * 200 + y * 80) % w)
    for k, (col, size) in enumerate([((40, 70, 140), 0.16), ((30, 110, 60), 0.12), ((150, 60, 50), 0.19), ((90, 90, 90), 0.1)]):
        cx = (k * w * 9 // 32 + shift) % (w + w // 5) - w // 10
        sz = int(size * w * (1 + 0.3 * math.sin(x + k)))
        cv2.rectangle(img, (cx, h // 3), (cx + sz, h // 3 + sz + h // 12), col, -1)
    img += 12 * rng.standard_normal(img.shape)
    return np.clip(cv2.GaussianBlur(img, (3, 3), 0), 0, 255).astype(np.uint8)


def corridor_image(w: int, h: int) -> np.ndarray:
    img = np.full((h, w, 3), 128, np.uint8)
    cv2.fillPoly(img, [np.array([[0, 0], [w, 0], [w * 3 // 5, h * 2 // 5], [w * 2 // 5, h * 2 // 5]])], (200, 200, 200))
    cv2.rectangle(img, (w * 2 // 5, h * 2 // 5), (w * 3 // 5, h * 3 // 5), (60, 60, 60), -1)
    return img


class PhotoScene(Scene):
    """The fixture's trajectory with photo-like images (or one corridor image for every frame)."""

    seed = 0
    corridor = False

    def image(self, i: int) -> np.ndarray:
        if self.corridor:
            return corridor_image(self.width, self.height)
        k = min(int(np.searchsorted(self.pose_t, self.image_t[i])), len(self.pose_t) - 1)
        return photo(self.x[k], self.y[k], self.yaw[k], i, self.width, self.height, self.seed)


def photo_scene(phases: tuple[tuple[str, float], ...], image_hz: float, pose_hz: float, seed: int = 0, corridor: bool = False) -> PhotoScene:
    sc = make_scene(phases=phases, image_hz=image_hz, pose_hz=pose_hz, width=96, height=72)
    out = PhotoScene(sc.image_t, sc.pose_t, sc.x, sc.y, sc.yaw, sc.width, sc.height)
    out.seed, out.corridor = seed, corridor
    return out


def own_project(root: Path, scenes: dict[str, list[str]], extra: str = "") -> Path:
    """`hyperdcm-pipe init` (no --demo), its example scenes replaced by ``scenes``."""
    root.mkdir(parents=True, exist_ok=True)
    run_cli(["init"], root, check=True)
    text = (root / "hyperdcm.toml").read_text()
    assert 'footage = "other"' in text  # what init without --demo promises
    head, rest = text.split("[scenes.A]", 1)
    rest = rest[rest.index("[stages.decode]") :]
    decl = "".join(f"[scenes.{s}]\nrecordings = {json.dumps(r)}\n\n" for s, r in scenes.items())
    (root / "hyperdcm.toml").write_text(head + decl + extra + "\n" + rest)
    return root


def frames(root: Path, scene: str) -> dict[str, list]:
    import pyarrow.parquet as pq

    proc = run_cli(["cache", "ls", "--stage", "decode", "--format", "json"], root, check=True)
    (entry,) = [e for e in json.loads(proc.stdout)["entries"] if e["scene"] == scene]
    return pq.read_table(entry["data"], columns=["trajectory", "timestamp_ns", "x", "y", "split"]).to_pydict()


def manifest_warnings(root: Path, stage: str, scene: str) -> list[str]:
    proc = run_cli(["cache", "ls", "--stage", stage, "--format", "json"], root, check=True)
    (entry,) = [e for e in json.loads(proc.stdout)["entries"] if e["scene"] == scene]
    show = run_cli(["cache", "show", entry["key"]], root, check=True)
    return json.loads(show.stdout)["report"]["warnings"]


# ---------------------------------------------------------------------------
# decode at camera rates real robots have (fast)


@pytest.mark.xfail(
    strict=True,
    reason="r6: a 5 Hz camera sampled at rate_hz=4 alternates 0.2/0.4 s gaps; every 0.4 s gap exceeds the default "
    "max frame gap (1.5 x 0.25 s, stages/decode/sampling.py _frame_gap_ns) and cuts the drive into 4-frame "
    "trajectories. Decode now warns (uneven_sampling) and train refuses before its first stage; the cut rule "
    "itself stays, since changing it changes decode output and wants a decode version bump",
)
def test_a_5hz_camera_is_not_cut_into_pieces_too_short_to_train(tmp_path: Path) -> None:
    sc = make_scene(phases=(("move", 30.0),), image_hz=5.0, pose_hz=50.0, width=64, height=48)
    write_mcap(tmp_path / "data" / "drive.mcap", sc)
    root = own_project(tmp_path, {"lab": ["data/drive.mcap"]})
    run_cli(["run", "decode"], root, check=True)
    traj = np.array(frames(root, "lab")["trajectory"])
    lengths = np.unique(traj, return_counts=True)[1]
    # 30 s of straight driving at 4 Hz: about 120 frames; the auto segments are >= 32 frames (min_segment_frames)
    assert lengths.max() >= 24, f"{len(lengths)} trajectories, longest {lengths.max()} frames"


@pytest.mark.parametrize("image_hz", [10.0, 12.0])
def test_a_camera_rate_gives_the_true_waypoint_spacing_and_a_warning_when_steps_are_uneven(tmp_path: Path, image_hz: float) -> None:
    """At the default rate_hz = 4, a 12 Hz camera keeps every third frame (even steps); a 10 Hz one alternates
    0.2 and 0.3 s gaps, which decode names, and the spacing lies between those two steps' lengths."""
    from training.samples import median_step_length

    sc = make_scene(phases=(("move", 30.0),), image_hz=image_hz, pose_hz=50.0, width=64, height=48)
    write_mcap(tmp_path / "data" / "drive.mcap", sc)
    root = own_project(tmp_path, {"lab": ["data/drive.mcap"]})
    run_cli(["run", "decode"], root, check=True)
    f = frames(root, "lab")
    xy, traj = np.c_[f["x"], f["y"]], np.array(f["trajectory"])
    speed = 0.5  # m/s, make_scene's "move"
    spacing = median_step_length(xy, traj)
    warnings = [w for w in manifest_warnings(root, "decode", "lab") if "rate_hz" in w]
    if image_hz == 12.0:
        assert warnings == []
        assert abs(spacing - speed / 4.0) / (speed / 4.0) < 0.1, f"waypoint spacing {spacing:.4f} m for a {speed / 4.0} m step"
    else:
        assert len(warnings) == 1 and warnings[0].startswith("decode: the camera runs at 10 Hz"), warnings
        shortest, longest = speed * 0.2, speed * 0.3
        assert 0.95 * shortest <= spacing <= 1.05 * longest, f"waypoint spacing {spacing:.4f} m, steps of {shortest}-{longest} m"


# ---------------------------------------------------------------------------
# a whole study on own recordings (slow: about a minute)

LAB = (("move", 12.0), ("stop", 15.0), ("move", 8.0), ("reverse", 3.0), ("move", 12.0), ("stop", 2.0), ("move", 8.0))


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    root = tmp_path_factory.mktemp("own")
    data = root / "data"
    write_mcap(data / "lab" / "run0.mcap", photo_scene(LAB, image_hz=8.0, pose_hz=20.0))  # colour, long standstill, reversing
    write_mcap(data / "corridor" / "c.mcap", photo_scene((("move", 30.0),), image_hz=4.0, pose_hz=30.0, corridor=True))
    yard = photo_scene((("move", 12.0),), image_hz=4.0, pose_hz=30.0, seed=7)
    write_mcap(data / "yard" / "y.mcap", yard, image_kind="raw", encoding="mono8")  # small, grayscale
    # the yard is shorter than 2 x 32 frames: decode's own advice (lower min_segment_frames) gives it test cases
    extra = "[scenes.yard.stages.decode]\nmin_segment_frames = 12\n"
    own_project(root, {"lab": ["data/lab/*.mcap"], "corridor": ["data/corridor/c.mcap"], "yard": ["data/yard/y.mcap"]}, extra)
    extract = run_cli(["run", "extract"], root, check=True)
    runs = {}
    for method in ("none", "euc"):
        proc = run_cli(["train", "--method", method, *TRAIN], root, check=True)
        runs[method] = proc
    return {"root": root, "extract": extract, "runs": runs}


@pytest.mark.slow
def test_extract_names_no_simulator_object_and_says_which_scenes_have_empty_graphs(study: dict) -> None:
    import pyarrow.parquet as pq

    root = study["root"]
    out = study["extract"].stdout + study["extract"].stderr
    assert re.search(r"WARNING scene corridor: graph: .* empty", out) and re.search(r"WARNING scene yard: graph: .* empty", out)
    assert not re.search(r"WARNING scene lab: graph", out)
    ls = json.loads(run_cli(["cache", "ls", "--format", "json"], root, check=True).stdout)["entries"]
    for e in ls:
        t = pq.read_table(e["data"])
        if e["stage"] == "caption":
            words = {w for c in t.column("caption").to_pylist() for w in re.findall(r"[a-z]+", c)}
            assert not words & PALETTE_WORDS, (e["scene"], words & PALETTE_WORDS)
        if e["stage"] in ("project", "visfeat"):
            ball = np.array(t.column("ball").to_pylist(), dtype=float)
            assert np.isfinite(ball).all() and (np.linalg.norm(ball, axis=1) < 1).all()
            if e["scene"] == "lab":  # colour footage: real, varied embeddings, never one value
                assert len(np.unique(ball.round(6), axis=0)) > 5, (e["stage"], "lab")


@pytest.mark.slow
def test_train_warns_when_a_scene_graph_method_sees_one_embedding(study: dict) -> None:
    out = study["runs"]["euc"].stdout + study["runs"]["euc"].stderr
    assert re.search(r"WARNING scene corridor: all \d+ training frames have the same project\.z embedding", out)
    assert re.search(r"WARNING scene yard: all \d+ training frames have the same project\.z embedding", out)
    assert "nan" not in out.lower()


def test_visfeat_same_embedding_warning_names_the_images_not_the_graphs() -> None:
    from training.trainer import same_embedding_warning

    # what train prints for a corridor whose frames are all alike (every visfeat vector one point off the origin)
    line = same_embedding_warning("corridor", np.full((58, 128), 0.05), "visfeat", ("visfeat", "ball"))
    assert line is not None and "visfeat.ball" in line
    assert "graph" not in line, line


@pytest.mark.slow
def test_train_warns_about_a_scene_with_a_handful_of_test_cases(study: dict) -> None:
    out = study["runs"]["none"].stdout + study["runs"]["none"].stderr
    m = re.search(r"scene yard: .* (\d+) test cases", out)
    assert m and 0 < int(m.group(1)) < 10, out  # the precondition: the yard has a handful
    assert re.search(r"WARNING scene yard: .*\b" + m.group(1) + r" test case", out), out


@pytest.mark.slow
def test_a_memory_of_one_cluster_over_several_scenes_is_flagged(study: dict) -> None:
    root = study["root"]
    run_id = re.search(r"run (euc-[0-9a-f]+)", study["runs"]["euc"].stdout + study["runs"]["euc"].stderr).group(1)
    mem = json.loads(run_cli(["memory", "show", run_id, "--format", "json"], root, check=True).stdout)
    text = run_cli(["memory", "show", run_id], root, check=True)
    if len(mem["clusters"]) != 1 or len(mem["clusters"][0]["scenes"]) < 2:
        pytest.skip("the memory has more than one cluster here")
    out = study["runs"]["euc"].stdout + study["runs"]["euc"].stderr + text.stdout + text.stderr
    flagged = [ln for ln in out.splitlines() if "WARNING" in ln and "memory" in ln and re.search(r"\b(one|1) cluster", ln)]
    assert flagged, text.stdout


@pytest.fixture(scope="module")
def short_yard_train(study: dict) -> object:
    """Train lab then a yard whose trajectories are all cut into 6-frame pieces (a sample needs 12)."""
    root = study["root"]
    short = ["--set", "scenes.yard.stages.decode.segment_frames=6"]
    run_cli(["run", "decode", "--scene", "yard", *short], root, check=True)  # `none` reads frames only
    return run_cli(["train", "--method", "none", "--scenes", "lab,yard", "--seed", "3", *TRAIN, *short], root)


@pytest.mark.slow
def test_a_scene_without_training_samples_stops_train_before_the_first_stage(short_yard_train: object) -> None:
    proc = short_yard_train
    assert proc.returncode != 0 and "no training sample" in proc.stderr + proc.stdout
    assert "stage 1/2" not in proc.stdout + proc.stderr, "trained lab before finding out"


@pytest.mark.slow
def test_too_short_trajectories_advice_points_the_right_way(short_yard_train: object) -> None:
    proc = short_yard_train
    msg = next(ln for ln in (proc.stdout + proc.stderr).splitlines() if "no training sample" in ln)
    assert "shorter than" in msg, msg  # the precondition: the cause is short trajectories
    assert "lower decode.min_segment_frames" not in msg, msg
    assert "segment_frames" in msg, msg


@pytest.mark.slow
def test_report_no_store_finds_the_runs_of_the_project(study: dict, tmp_path: Path) -> None:
    proc = run_cli(["report", "--out", str(tmp_path / "report"), "--no-store"], study["root"])
    assert proc.returncode == 0, proc.stderr


@pytest.mark.slow
def test_report_and_export_of_own_recordings(study: dict, tmp_path: Path) -> None:
    root = study["root"]
    ids = [re.search(r"^run (\S+) in ", p.stdout, re.M).group(1) for p in study["runs"].values()]
    runs = [str(root / "artifacts" / "runs" / i) for i in ids]
    proc = run_cli(["report", *runs, "--out", str(tmp_path / "report"), "--no-store"], root, check=True)
    md = (tmp_path / "report" / "REPORT.md").read_text()
    assert not re.search(r"\bnan\b", md, re.I), "NaN in the report"
    assert "n/a" not in md.split("## Table I analog", 1)[1].split("\n## ", 1)[0] or "0 test cases" in md
    for word in ("scene A", "scenes A..E", "yaw offset"):
        assert word not in md.split("## Provenance")[0], word
    for scene in ("lab", "corridor", "yard"):
        out = tmp_path / "export" / scene
        run_cli(["export", "--scene", scene, "--out", str(out)], root, check=True)
        assert json.loads((out / "export.json").read_text())["scene"] == scene
    assert proc.returncode == 0


def test_a_5hz_camera_is_warned_about_with_the_rate_to_use(tmp_path: Path) -> None:
    sc = make_scene(phases=(("move", 30.0),), image_hz=5.0, pose_hz=50.0, width=64, height=48)
    write_mcap(tmp_path / "data" / "drive.mcap", sc)
    root = own_project(tmp_path, {"lab": ["data/drive.mcap"]})
    run_cli(["run", "decode"], root, check=True)
    (warning,) = [w for w in manifest_warnings(root, "decode", "lab") if "not a multiple of rate_hz" in w]
    assert "every gap of 0.4 s is over the default max_frame_gap_s" in warning
    assert "set decode.rate_hz to a divisor of the camera's rate (5 or 2.5)" in warning
