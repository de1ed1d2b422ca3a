"""Tests of the built-in simulator (sim/ and cli/sim.py).

They assert behaviour a consumer relies on: determinism, readable ROS 2
MCAP with the promised topics and rates, collision-free driving with stops
between legs, ground truth that matches what the camera shows, and themes
that really differ.
"""

from __future__ import annotations

import colorsys
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import ConfigError
from sim.catalog import BACKGROUND_SATURATION_MAX, CATEGORIES, by_hue
from sim.config import SimConfig
from sim.generate import GenerationEvent, generate_dataset, parse_scene_ids
from sim.groundtruth import frame_relations
from sim.layout import build_world, scene_rng
from sim.motion import MotionConfig, drive_recording
from sim.recorder import TOPIC_GROUND_TRUTH, TOPIC_IMAGE, TOPIC_ODOM, read_metadata
from sim.render import CameraSpec
from sim.themes import SCENE_IDS, THEMES, theme
from sim.world import Relation, Wall, World, WorldObject, Zone

SMALL = SimConfig(
    image_width=96,
    image_height=96,
    recordings_per_scene=1,
    trajectories_per_scene=2,
    leg_min_s=4.0,
    leg_max_s=9.0,
    workers=1,
)


def _read(path: Path) -> dict[str, list]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {TOPIC_IMAGE: [], TOPIC_ODOM: [], TOPIC_GROUND_TRUTH: []}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, ros_msg in reader.iter_decoded_messages():
            out[channel.topic].append(_Msg(channel.topic, message.log_time, ros_msg))
    return out


class _Msg:
    """A decoded message with the fields the tests use."""

    def __init__(self, topic: str, log_time_ns: int, ros_msg: object) -> None:
        self.topic = topic
        self.log_time_ns = log_time_ns
        self.ros_msg = ros_msg


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[Path]]:
    out = tmp_path_factory.mktemp("sim")
    return generate_dataset(out, "BE", seed=3, config=SMALL)


@pytest.fixture(scope="module")
def messages(dataset: dict[str, list[Path]]) -> dict[str, dict[str, list]]:
    return {s: _read(paths[0]) for s, paths in dataset.items()}


# --------------------------------------------------------------------------- determinism


def test_same_seed_gives_identical_bytes_and_other_seed_differs(tmp_path: Path, dataset: dict[str, list[Path]]) -> None:
    again = generate_dataset(tmp_path / "again", "E", seed=3, config=SMALL)
    assert again["E"][0].read_bytes() == dataset["E"][0].read_bytes()
    other = generate_dataset(tmp_path / "other", "E", seed=4, config=SMALL)
    assert other["E"][0].read_bytes() != dataset["E"][0].read_bytes()


def test_worker_count_does_not_change_output(tmp_path: Path, dataset: dict[str, list[Path]]) -> None:
    cfg = SimConfig(**{**SMALL.__dict__, "workers": 2})
    par = generate_dataset(tmp_path / "par", "BE", seed=3, config=cfg)
    for s in "BE":
        assert par[s][0].read_bytes() == dataset[s][0].read_bytes()


def test_generation_is_idempotent_and_reacts_to_content_changes(tmp_path: Path) -> None:
    cfg = SimConfig(**{**SMALL.__dict__, "trajectories_per_scene": 1})
    events: list[GenerationEvent] = []
    first = generate_dataset(tmp_path, "E", seed=1, config=cfg, progress=events.append)
    path = first["E"][0]
    assert [e.status for e in events] == ["written"]
    stat = path.stat()
    events.clear()
    generate_dataset(tmp_path, "E", seed=1, config=cfg, progress=events.append)
    assert [e.status for e in events] == ["skipped"]
    assert path.stat().st_mtime_ns == stat.st_mtime_ns
    # workers is not content: still up to date
    events.clear()
    generate_dataset(tmp_path, "E", seed=1, config=SimConfig(**{**cfg.__dict__, "workers": 2}), progress=events.append)
    assert [e.status for e in events] == ["skipped"]
    # a content field changes: regenerated, and the new file says so
    events.clear()
    generate_dataset(tmp_path, "E", seed=1, config=SimConfig(**{**cfg.__dict__, "jpeg_quality": 70}), progress=events.append)
    assert [e.status for e in events] == ["written"]
    assert read_metadata(path)["jpeg_quality"] == "70"
    # a truncated file (crash of another tool) is regenerated, no temp files remain
    path.write_bytes(path.read_bytes()[:1000])
    events.clear()
    generate_dataset(tmp_path, "E", seed=1, config=SimConfig(**{**cfg.__dict__, "jpeg_quality": 70}), progress=events.append)
    assert [e.status for e in events] == ["written"]
    assert sorted(p.name for p in (tmp_path / "E").iterdir()) == ["rec_00.mcap"]


def test_stale_recordings_are_reported_not_deleted(tmp_path: Path) -> None:
    cfg = SimConfig(**{**SMALL.__dict__, "trajectories_per_scene": 1})
    (tmp_path / "E").mkdir()
    (tmp_path / "E" / "rec_07.mcap").write_bytes(b"old")
    events: list[GenerationEvent] = []
    generate_dataset(tmp_path, "E", seed=1, config=cfg, progress=events.append)
    assert ("rec_07", "stale") in [(e.recording, e.status) for e in events]
    assert (tmp_path / "E" / "rec_07.mcap").exists()


# --------------------------------------------------------------------------- MCAP content


def test_mcap_topics_rates_counts_and_images(dataset: dict[str, list[Path]], messages: dict[str, dict[str, list]]) -> None:
    for scene, paths in dataset.items():
        msgs = messages[scene]
        md = read_metadata(paths[0])
        assert md is not None
        duration = float(md["duration_s"])
        cam_hz, odo_hz = float(md["camera_rate_hz"]), float(md["odom_rate_hz"])
        assert (cam_hz, odo_hz) == (8.0, 20.0)
        assert len(msgs[TOPIC_IMAGE]) == math.floor(duration * cam_hz) + 1
        assert len(msgs[TOPIC_ODOM]) == math.floor(duration * odo_hz) + 1
        assert len(msgs[TOPIC_GROUND_TRUTH]) == len(msgs[TOPIC_IMAGE])
        for topic, hz in ((TOPIC_IMAGE, cam_hz), (TOPIC_ODOM, odo_hz)):
            t = np.array([m.log_time_ns for m in msgs[topic]])
            np.testing.assert_allclose(np.diff(t), 1e9 / hz, atol=1)
            for m in msgs[topic]:
                st = m.ros_msg.header.stamp
                assert st.sec * 10**9 + st.nanosec == m.log_time_ns
        assert {m.ros_msg.header.frame_id for m in msgs[TOPIC_ODOM]} == {"odom"}
        assert [m.log_time_ns for m in msgs[TOPIC_GROUND_TRUTH]] == [m.log_time_ns for m in msgs[TOPIC_IMAGE]]
        for m in msgs[TOPIC_IMAGE][::25]:
            assert m.ros_msg.format == "jpeg"
            img = cv2.imdecode(np.frombuffer(m.ros_msg.data, np.uint8), cv2.IMREAD_COLOR)
            assert img is not None and img.shape == (96, 96, 3)
        # the metadata record carries the platform facts
        t = theme(scene)
        assert float(md["speed_mps"]) == t.platform.speed_mps
        assert float(md["metric_waypoint_spacing"]) == pytest.approx(t.platform.speed_mps / 4.0)
        assert float(md["fov_deg"]) == t.platform.fov_deg
        assert md["scene"] == scene and md["seed"] == "3" and md["legs"] == "2"


def test_rosbags_reads_the_files(dataset: dict[str, list[Path]]) -> None:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    seen = {}
    with Reader(dataset["E"][0]) as reader:
        for conn, _t, raw in reader.messages():
            if conn.topic not in seen:
                seen[conn.topic] = store.deserialize_cdr(raw, conn.msgtype)
    assert set(seen) == {TOPIC_IMAGE, TOPIC_ODOM, TOPIC_GROUND_TRUTH}
    assert seen[TOPIC_IMAGE].format == "jpeg"
    assert seen[TOPIC_ODOM].child_frame_id == "base_link"
    assert json.loads(seen[TOPIC_GROUND_TRUTH].data)["scene"] == "E"


def _poses(msgs: dict[str, list]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t = np.array([m.log_time_ns for m in msgs[TOPIC_ODOM]], dtype=np.int64)
    x = np.array([m.ros_msg.pose.pose.position.x for m in msgs[TOPIC_ODOM]])
    y = np.array([m.ros_msg.pose.pose.position.y for m in msgs[TOPIC_ODOM]])
    q = [m.ros_msg.pose.pose.orientation for m in msgs[TOPIC_ODOM]]
    yaw = np.array([math.atan2(2 * (o.w * o.z + o.x * o.y), 1 - 2 * (o.y**2 + o.z**2)) for o in q])
    return t, x, y, yaw


def test_recorded_odometry_never_collides_and_stops_between_legs(dataset: dict[str, list[Path]], messages: dict[str, dict[str, list]]) -> None:
    for scene, paths in dataset.items():
        world = build_world(scene, 3)
        t, x, y, yaw = _poses(messages[scene])
        assert world.is_free_many(x, y).all(), f"scene {scene}: odometry enters an obstacle"
        legs = json.loads(read_metadata(paths[0])["legs_ns_json"])
        assert len(legs) == 2
        gap = (legs[1][0] - legs[0][1]) / 1e9
        assert gap >= 2.0
        between = (t >= legs[0][1]) & (t <= legs[1][0])
        assert np.ptp(x[between]) == 0 and np.ptp(y[between]) == 0  # really standing still
        # a NoMaD-style preprocessor (4 Hz, split where the robot does not move forward) finds the legs
        keep = np.searchsorted(t, np.arange(t[0], t[-1], 250_000_000), side="right") - 1
        px, py, pyaw = x[keep], y[keep], yaw[keep]
        forward = np.diff(px) * np.cos(pyaw[:-1]) + np.diff(py) * np.sin(pyaw[:-1]) >= 1e-5
        runs = np.diff(np.concatenate([[0], forward.astype(int), [0]]))
        lengths = np.flatnonzero(runs == -1) - np.flatnonzero(runs == 1)
        assert (lengths >= 8).sum() == 2, f"scene {scene}: expected 2 trajectories, runs {lengths}"


def test_odometry_heading_is_off_by_the_platforms_yaw_offset(messages: dict[str, dict[str, list]]) -> None:
    """Recorded yaw = driving direction + the platform's odometry yaw offset; ground truth keeps the true yaw."""
    for scene, msgs in messages.items():
        offset = math.radians(build_world(scene, 3).theme.platform.odom_yaw_offset_deg)
        _, x, y, yaw = _poses(msgs)
        step = np.hypot(np.diff(x), np.diff(y))
        moving = step > 0.3 * step.max()  # driving, not accelerating from a stop
        heading = np.arctan2(np.diff(y), np.diff(x))[moving]
        err = np.angle(np.exp(1j * (yaw[:-1][moving] - heading - offset)))
        assert np.median(np.abs(err)) < math.radians(3), f"scene {scene}: heading error {np.degrees(np.median(err)):.1f} deg"
        gt_yaw = np.array([json.loads(m.ros_msg.data)["robot"]["yaw"] for m in msgs[TOPIC_GROUND_TRUTH]])
        gt_t = np.array([m.log_time_ns for m in msgs[TOPIC_GROUND_TRUTH]])
        odo_t = np.array([m.log_time_ns for m in msgs[TOPIC_ODOM]])
        at = np.searchsorted(odo_t, gt_t)
        at = at[at < len(odo_t)]
        diff = np.angle(np.exp(1j * (yaw[at] - gt_yaw[: len(at)])))
        assert np.allclose(diff, offset, atol=0.05), scene
    offsets = {build_world(s, 0).theme.platform.odom_yaw_offset_deg for s in SCENE_IDS}
    assert len(offsets) == len(SCENE_IDS), "every demo platform carries its own offset"


def test_yaw_offsets_off_records_aligned_odometry_and_a_straight_camera(tmp_path: Path) -> None:
    """SimConfig(yaw_offsets=False): recorded yaw = ground-truth yaw, metadata says 0, the key changes."""
    from sim.generate import generation_key, generation_params

    off = SimConfig(**{**SMALL.__dict__, "trajectories_per_scene": 1, "yaw_offsets": False})
    on = SimConfig(**{**off.__dict__, "yaw_offsets": True})
    assert generation_key(generation_params("B", 0, 3, off)) != generation_key(generation_params("B", 0, 3, on))
    path = generate_dataset(tmp_path, "B", seed=3, config=off)["B"][0]
    md = read_metadata(path)
    assert theme("B").platform.odom_yaw_offset_deg != 0.0  # scene B has offsets when they are on
    assert float(md["odom_yaw_offset_deg"]) == 0.0 and float(md["camera_yaw_offset_deg"]) == 0.0
    msgs = _read(path)
    _, _, _, yaw = _poses(msgs)
    gt_yaw = np.array([json.loads(m.ros_msg.data)["robot"]["yaw"] for m in msgs[TOPIC_GROUND_TRUTH]])
    gt_t = np.array([m.log_time_ns for m in msgs[TOPIC_GROUND_TRUTH]])
    at = np.searchsorted(np.array([m.log_time_ns for m in msgs[TOPIC_ODOM]]), gt_t)
    keep = at < len(yaw)
    assert np.allclose(np.angle(np.exp(1j * (yaw[at[keep]] - gt_yaw[keep]))), 0.0, atol=0.05)
    assert build_world("B", 3, yaw_offsets=False).camera.yaw_offset_deg == 0.0 != build_world("B", 3).camera.yaw_offset_deg
    with pytest.raises(ConfigError, match="scene_structure"):
        SimConfig(scene_structure="tree")


def test_default_legs_are_collision_free_and_10_to_25_s_in_every_theme() -> None:
    cfg = MotionConfig(legs=3)
    for scene in SCENE_IDS:
        world = build_world(scene, 0)
        tl = drive_recording(world, scene_rng(0, scene, 2, 0), cfg)
        dur = [leg.t_end - leg.t_start for leg in tl.legs]
        assert all(10.0 <= d <= 25.0 for d in dur), (scene, dur)
        s = tl.sample(np.arange(0.0, tl.duration, 0.05))
        assert world.clearance(s["x"], s["y"]).min() >= world.robot_radius, scene
        assert s["v"].max() <= world.theme.platform.speed_mps + 1e-9
        # the robot drives forward only: velocity never negative
        assert s["v"].min() >= 0.0


def test_odometry_noise_drifts_only_while_moving(tmp_path: Path) -> None:
    cfg = SimConfig(**{**SMALL.__dict__, "odom_noise_xy_per_m": 0.05, "odom_noise_yaw_per_m": 0.02})
    noisy = _read(generate_dataset(tmp_path, "E", seed=3, config=cfg)["E"][0])
    clean = _read(generate_dataset(tmp_path / "clean", "E", seed=3, config=SMALL)["E"][0])
    _, xn, yn, _ = _poses(noisy)
    t, xc, yc, _ = _poses(clean)
    assert np.abs(xn - xc).max() > 1e-3
    legs = json.loads(read_metadata(generate_dataset(tmp_path, "E", seed=3, config=cfg)["E"][0])["legs_ns_json"])
    between = (t >= legs[0][1]) & (t <= legs[1][0])
    assert np.ptp(xn[between]) == 0 and np.ptp(yn[between]) == 0


# --------------------------------------------------------------------------- rendering and ground truth


def _tiny_world(objects: list[WorldObject], relations: tuple[Relation, ...] = ()) -> World:
    t = theme("A")
    walls = tuple(
        Wall(*seg, height=2.5, rgb=(200, 200, 200))
        for seg in ((0, 0, 8, 0), (8, 0, 8, 6), (8, 6, 0, 6), (0, 6, 0, 0))
    )
    cam = CameraSpec(width=120, height=96, fov_deg=90.0, height_m=0.6)
    return World(
        scene="A",
        theme=t,
        seed=0,
        bounds=(0.0, 0.0, 8.0, 6.0),
        walls=walls,
        zones=(Zone("test room", 0, 0, 8, 6, rgb=(120, 120, 120)),),
        objects=tuple(objects),
        relations=relations,
        camera=cam,
        robot_radius=0.25,
    )


def _hue_deg(rgb: np.ndarray) -> float:
    h, s, v = colorsys.rgb_to_hsv(*(np.asarray(rgb, dtype=float) / 255.0))
    return h * 360.0


def test_camera_facing_an_object_sees_its_colour_and_ground_truth_lists_it() -> None:
    table = WorldObject("table_0", "table", 4.0, 3.0, 0.0, room="test room")
    plant = WorldObject("plant_0", "plant", 4.1, 3.0, 0.0, z0=0.75, room="test room", support="table_0")
    world = _tiny_world([table, plant], (Relation("plant_0", "on", "table_0"),))
    obs = world.observe(1.5, 3.0, 0.0)
    h, w = obs.image.shape[:2]
    centre = obs.image[h // 2 + 10, w // 2]  # just below the horizon: the table's front face
    assert by_hue(_hue_deg(centre)).name == "table"
    ids = {v.id: v for v in obs.visible}
    assert set(ids) == {"table_0", "plant_0"}
    assert abs(ids["table_0"].bearing) < 1e-6 and ids["table_0"].distance == pytest.approx(2.5)
    x0, _, x1, _ = ids["table_0"].bbox
    assert x0 < w // 2 < x1
    rel = frame_relations(world, obs.visible)
    assert ("plant_0", "on", "table_0") in rel and ("table_0", "in", "test room") in rel
    # turned away, the table is gone from both image and ground truth
    back = world.observe(1.5, 3.0, math.pi)
    assert not back.visible
    assert not (back.ids >= 0).any()


def test_occlusion_and_camera_relative_relations() -> None:
    near = WorldObject("chair_0", "chair", 3.0, 3.0, 0.0, room="test room")
    far = WorldObject("sofa_0", "sofa", 6.0, 3.0, math.pi / 2, room="test room")
    side = WorldObject("bin_0", "bin", 4.0, 4.6, 0.0, room="test room")
    world = _tiny_world([near, far, side])
    obs = world.observe(1.0, 3.0, 0.0)
    h, w = obs.image.shape[:2]
    assert obs.ids[h // 2 + 5, w // 2] == 0  # the chair hides the sofa's middle
    vis = {v.id: v for v in obs.visible}
    assert set(vis) == {"chair_0", "sofa_0", "bin_0"}
    # the sofa shows on both sides of the chair in front of it
    assert vis["sofa_0"].bbox[0] < vis["chair_0"].bbox[0] and vis["sofa_0"].bbox[2] > vis["chair_0"].bbox[2]
    rel = set(frame_relations(world, obs.visible))
    assert ("chair_0", "in front of", "sofa_0") in rel
    # the bin stands to the left (+y while facing +x), so the chair is right of it
    assert vis["bin_0"].bearing > 0 and vis["bin_0"].bbox[2] < vis["chair_0"].bbox[0]
    assert ("chair_0", "right of", "bin_0") in rel


def test_object_hue_survives_jpeg_and_names_the_category(messages: dict[str, dict[str, list]]) -> None:
    """What an OpenCV colour-segmentation captioner does: hue of object pixels -> category."""
    checked = 0
    for scene, msgs in messages.items():
        for img_msg, gt_msg in list(zip(msgs[TOPIC_IMAGE], msgs[TOPIC_GROUND_TRUTH]))[::10]:
            bgr = cv2.imdecode(np.frombuffer(img_msg.ros_msg.data, np.uint8), cv2.IMREAD_COLOR)
            hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
            gt = json.loads(gt_msg.ros_msg.data)
            for o in gt["objects"]:
                x0, y0, x1, y1 = o["bbox"]
                if o["pixels"] < 150 or x1 - x0 < 8 or y1 - y0 < 8:
                    continue
                patch = hsv[(y0 + y1) // 2 - 1 : (y0 + y1) // 2 + 2, (x0 + x1) // 2 - 1 : (x0 + x1) // 2 + 2].reshape(-1, 3)
                # skip patches where another object is in front at the bbox centre
                if np.median(patch[:, 1]) < 255 * 0.6:
                    continue
                hue = float(np.median(patch[:, 0])) * 2.0
                if by_hue(hue).name == o["category"]:
                    checked += 1
                else:
                    # the centre may show an occluder; it must then be another listed object
                    assert by_hue(hue).name in {p["category"] for p in gt["objects"]}
    assert checked >= 10


def test_catalog_hues_are_distinct_and_backgrounds_are_muted() -> None:
    names = [c.name for c in CATEGORIES]
    for required in ("table", "chair", "sofa", "plant", "door", "shelf", "bin", "tree", "car", "bench"):
        assert required in names
    hues = sorted(c.hue_deg for c in CATEGORIES)
    gaps = np.diff(hues + [hues[0] + 360])
    assert gaps.min() >= 30
    for c in CATEGORIES:
        assert by_hue(_hue_deg(np.array(c.rgb))).name == c.name
    for t in THEMES.values():
        for rgb in t.background_rgbs():
            assert colorsys.rgb_to_hsv(*(np.array(rgb) / 255.0))[1] <= BACKGROUND_SATURATION_MAX + 1e-6


def test_themes_differ_in_platform_and_look() -> None:
    assert len({t.platform.fov_deg for t in THEMES.values()}) == 5
    assert len({t.platform.speed_mps for t in THEMES.values()}) == 5
    assert len({t.platform.camera_height_m for t in THEMES.values()}) == 5
    assert {t.indoor for t in THEMES.values()} == {True, False}
    means = {}
    for scene in SCENE_IDS:
        world = build_world(scene, 0, 96, 96)
        rng = np.random.default_rng(0)
        imgs = []
        while len(imgs) < 12:
            x = rng.uniform(world.bounds[0], world.bounds[2])
            y = rng.uniform(world.bounds[1], world.bounds[3])
            if world.is_free(x, y):
                imgs.append(world.render(x, y, rng.uniform(-math.pi, math.pi)))
        assert imgs[0].shape == (96, 96, 3) and imgs[0].dtype == np.uint8
        means[scene] = np.mean(imgs, axis=(0, 1, 2))
    for a in SCENE_IDS:
        for b in SCENE_IDS:
            if a < b:
                assert np.abs(means[a] - means[b]).max() > 4.0, (a, b, means[a], means[b])


def test_worlds_are_deterministic_and_have_relations() -> None:
    for scene in SCENE_IDS:
        w1, w2 = build_world(scene, 5), build_world(scene, 5)
        assert w1.objects == w2.objects and w1.walls == w2.walls
        assert build_world(scene, 6).objects != w1.objects
        preds = {r.predicate for r in w1.relations}
        assert {"in", "next to"} <= preds, (scene, preds)
        assert len(w1.objects) >= 12
        for o in w1.objects:
            if o.support is not None:
                assert o.z0 == pytest.approx(w1.object(o.support).z1)
    assert any(r.predicate == "on" for s in SCENE_IDS for r in build_world(s, 5).relations)


# --------------------------------------------------------------------------- API and CLI


def test_bad_inputs_raise_config_errors() -> None:
    assert parse_scene_ids("A,c") == ["A", "C"] and parse_scene_ids("ABCDE") == list("ABCDE") == parse_scene_ids("abcde")
    assert parse_scene_ids(("B", "A", "B")) == ["B", "A"]
    with pytest.raises(ConfigError, match="unknown scene 'F'"):
        parse_scene_ids("A,F")
    with pytest.raises(ConfigError):
        SimConfig(stop_s=1.0)
    with pytest.raises(ConfigError):
        SimConfig(image_width=8)


def test_cli_generate_and_clean_errors(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from cli.sim import sim_app

    runner = CliRunner()
    bad = runner.invoke(sim_app, ["generate", "--out", str(tmp_path), "--scenes", "A,X"])
    assert isinstance(bad.exception, ConfigError)
    assert "\n" not in str(bad.exception)
    ok = runner.invoke(sim_app, ["generate", "--out", str(tmp_path), "--scenes", "E", "--trajectories", "1", "--seed", "2"])
    assert ok.exit_code == 0, ok.output
    assert "wrote" in ok.output and (tmp_path / "E" / "rec_00.mcap").is_file()
    again = runner.invoke(sim_app, ["generate", "--out", str(tmp_path), "--scenes", "E", "--trajectories", "1", "--seed", "2"])
    assert again.exit_code == 0 and "up to date" in again.output
    far = runner.invoke(sim_app, ["generate", "--out", str(tmp_path), "--scenes", "E", "--detour", "5"])
    assert isinstance(far.exception, ConfigError) and "detour_m 5.0 outside 0..2 m" in str(far.exception)


def test_import_sim_is_light() -> None:
    code = "import sys, sim; import sim.world, sim.render, sim.layout; assert 'torch' not in sys.modules; assert 'mcap' not in sys.modules; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr


def test_detours_swerve_off_the_route_and_return_onto_it() -> None:
    from sim.planner import DETOUR_RETURN_M, DETOUR_SWERVE_M, Detour, detour_offsets, draw_detours

    d = Detour(start_m=2.0, offset_m=-0.4)
    s = np.array([0.0, 2.0, 2.0 + DETOUR_SWERVE_M / 2, 2.0 + DETOUR_SWERVE_M, 2.0 + DETOUR_SWERVE_M + DETOUR_RETURN_M / 2, 2.0 + DETOUR_SWERVE_M + DETOUR_RETURN_M, 20.0])
    # half-cosines: halfway up after half the swerve, fully off at its end, halfway back after half the return
    np.testing.assert_allclose(detour_offsets(s, [d]), [0.0, 0.0, -0.2, -0.4, -0.2, 0.0, 0.0], atol=1e-12)
    ret = np.linspace(2.0 + DETOUR_SWERVE_M, 2.0 + DETOUR_SWERVE_M + DETOUR_RETURN_M, 50)
    assert np.all(np.diff(np.abs(detour_offsets(ret, [d]))) < 0)  # the return only ever closes on the route
    drawn = draw_detours(np.random.default_rng(0), 0.6, 40.0)
    assert drawn and all(0.3 <= abs(x.offset_m) <= 0.6 for x in drawn)
    assert {np.sign(x.offset_m) for x in draw_detours(np.random.default_rng(1), 0.6, 400.0)} == {-1.0, 1.0}
    assert draw_detours(np.random.default_rng(0), 0.0, 40.0) == []


def test_detoured_legs_leave_the_route_stay_collision_free_and_only_a_set_detour_changes_the_key() -> None:
    from sim.generate import generation_key, generation_params

    for scene in ("A", "B"):
        world = build_world(scene, 0)
        plain = drive_recording(world, scene_rng(0, scene, 2, 0), MotionConfig(legs=2))
        detoured = drive_recording(world, scene_rng(0, scene, 2, 0), MotionConfig(legs=2, detour_m=0.6))
        s = detoured.sample(np.arange(0.0, detoured.duration, 0.05))
        assert world.clearance(s["x"], s["y"]).min() >= world.robot_radius, scene
        # the same first goal, reached by another path: somewhere off the plain route by more than its weave
        leg0, leg0_plain = detoured.legs[0], plain.legs[0]
        np.testing.assert_allclose(leg0.xy[-1], leg0_plain.xy[-1], atol=1e-9)
        gap = np.min(np.hypot(leg0.xy[:, None, 0] - leg0_plain.xy[None, :, 0], leg0.xy[:, None, 1] - leg0_plain.xy[None, :, 1]), axis=1)
        assert gap.max() > 0.2, (scene, gap.max())
    # recordings made before detours existed keep their keys; a set detour is new content
    assert "detour_m" not in SimConfig().content_dict()
    base = generation_key(generation_params("B", 0, 0, SimConfig()))
    assert generation_key(generation_params("B", 0, 0, SimConfig(detour_m=0.0))) == base
    assert generation_key(generation_params("B", 0, 0, SimConfig(detour_m=0.6))) != base
    with pytest.raises(ConfigError, match="detour_m"):
        SimConfig(detour_m=3.0)
