"""Learned policies of training runs in closed loop (`hyperdcm-pipe eval online RUN`).

One tiny real run is built once for the module: simulator scenes A and B
(seed 3), `decode`, then `train --method none` over A,B for one epoch per
scene with a tiny cpu preset, in process. Against it:

(a) the adapter's EMA weights and sampler reproduce the trainer's offline
    evaluation: the run's stored metrics, and the sampled waypoints of
    :func:`training.evaluate.evaluate_cases` for the same inputs and seed;
(b) a view rendered online is preprocessed into exactly the tensor training
    made of the same camera image (the real decode stage's frame, and the
    decode functions applied by hand for a camera size that needs a crop);
(c) waypoints in scene B's odometry frame are rotated by its +40 deg offset
    into the base frame -- checked against B's recorded action labels;
(d) the CLI evaluates the run, writes <run>/online/, reuses it, recomputes
    on a changed setting;
(e) clear errors for a directory that is not a run, a missing path, a run
    without checkpoints and an unfinished run;
(f) all scenes' episodes in one lockstep batch: per scene what the scene's
    own policy gives alone (waypoints to 1e-5), each scene's noise stream
    independent of the others, one model forward per control step;
(g) deployment follows the recordings' metadata: recordings made with the
    yaw offsets off give odometry offset 0 and a straight-camera world (the
    engine's view at a recorded pose is the recorded frame); recordings of
    one scene made two ways are a ConfigError; without the metadata keys
    the platform's offsets are used and the settings say so.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from evaluation.learned_policy import (
    FramePreprocessor,
    LearnedPolicyError,
    evaluate_run_online,
    load_run_model,
    noise_seed,
    plan_run_evaluation,
    scene_setup,
)
from evaluation.online import EPISODE_COLUMNS, OnlineConfig
from evaluation.online_files import BY_SETTINGS_DIR, ONLINE_DIR
from pipeline.errors import ConfigError
from tests.conftest import TINY_POLICY

torch.set_num_threads(1)

SCENES = ["A", "B"]
SIM_SEED = 3
TINY = TINY_POLICY + [
    "train.eval_cases=8",
]


@pytest.fixture(scope="module")
def project(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A store with decoded scenes A, B and a finished 2-stage `none` run over them."""
    from cli.session import Session
    from sim.config import SimConfig
    from sim.generate import generate_dataset
    from training.launch import prepare, split_overrides

    root = tmp_path_factory.mktemp("online_learned")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HYPERDCM_STATE_DIR", str(tmp_path_factory.mktemp("state")))
        generate_dataset(root / "data", SCENES, seed=SIM_SEED, config=SimConfig(trajectories_per_scene=3, recordings_per_scene=1, workers=1))
        scenes = "".join(f'[scenes.{s}]\nrecordings = ["data/{s}/*.mcap"]\n\n' for s in SCENES)
        (root / "hyperdcm.toml").write_text(f'[project]\nname = "ol"\n\n[store]\npath = "artifacts"\n\n{scenes}')
        runner = Session(config_path=root / "hyperdcm.toml").runner()
        runner.run(runner.plan("decode", SCENES))
        over, _ = split_overrides(TINY)
        prepared = prepare(runner, "none", SCENES, "cpu", 1, 0, over)
        prepared.trainer.run()
        frames = {n.unit.scene: n.entry for n in runner.plan("decode", SCENES).nodes}
    return {"root": root, "runner": runner, "prepared": prepared, "run": prepared.run_dir.path, "frames": frames}


def _recorded_views(entry, n_max: int = 400, exact_only: bool = True) -> tuple[list[int], list[np.ndarray], list[bytes]]:
    """(frames-table rows, re-rendered views, stored JPEGs) of frames whose camera image re-renders byte for byte.

    Ground truth keeps the pose rounded to 1e-4, so some re-renders differ
    from the recorded image by a pixel level; those are left out (that is
    rendering, not preprocessing), the rest must preprocess identically.
    """
    import cv2
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from evaluation.episodes import view
    from sim.layout import build_world
    from sim.recorder import TOPIC_GROUND_TRUTH, TOPIC_IMAGE

    table = entry.read(["timestamp_ns", "image"])
    gt: dict[int, dict] = {}
    camera: dict[int, bytes] = {}
    with open(entry.manifest["source"]["path"], "rb") as f:
        for _s, ch, msg, ros in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=[TOPIC_GROUND_TRUTH, TOPIC_IMAGE]):
            if ch.topic == TOPIC_GROUND_TRUTH:
                gt[msg.log_time] = json.loads(ros.data)["robot"]
            else:
                camera[msg.log_time] = bytes(ros.data)
    world = build_world(entry.manifest["unit"]["scene"], SIM_SEED, 160, 120)
    rows, views, jpegs = [], [], []
    for i, (t, jpg) in enumerate(zip(table.column("timestamp_ns").to_pylist(), table.column("image").to_pylist())):
        if i >= n_max:
            break
        r = gt[t]
        v = view(world, r["x"], r["y"], r["yaw"])
        ok, enc = cv2.imencode(".jpg", cv2.cvtColor(v, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        if not exact_only or (ok and enc.tobytes() == camera[t]):
            rows.append(i)
            views.append(v)
            jpegs.append(jpg)
    return rows, views, jpegs


# --------------------------------------------------------------------------------- (a)


def test_loaded_ema_policy_reproduces_the_trainers_stored_metrics(project: dict) -> None:
    """load_run_model's EMA weights are the trainer's evaluated model: its stored stage-2 metrics come out again."""
    import pyarrow.parquet as pq

    from training.data import BatchAssembler, load_scene, resolve_inputs
    from training.evaluate import evaluate_cases
    from training.samples import draw_test_cases

    loaded = load_run_model(project["run"])
    assert loaded.stage == 2 and loaded.checkpoint.name == "stage-02-B.pt"
    spec, cfg = loaded.spec, loaded.cfg
    inputs = resolve_inputs(project["runner"], SCENES, None)
    assembler = BatchAssembler(cfg)
    rows = {r["eval_scene"]: r for r in pq.read_table(loaded.run.results_parquet).to_pylist() if r["stage"] == 2}
    for i, s in enumerate(SCENES):
        scene, _ = load_scene(inputs[s], i, cfg, spec.train["waypoint_spacing"])
        assembler.add_scene(scene)
        cases = draw_test_cases(scene, cfg, spec.train["eval_cases"], spec.train["eval_seed"])
        m, _ = evaluate_cases(loaded.model, loaded.diffusion, assembler, cases, spec.train["success_delta"], spec.train["success_fraction"], seed=[spec.train["eval_seed"], spec.seed, 1, i])
        for k in ("sr", "gc_action_mse", "uc_action_mse", "gc_waypoint_cos", "dist_mse"):
            assert m.to_dict()[k] == pytest.approx(rows[s][k], rel=1e-5, abs=1e-6), (s, k)


def test_sampler_equals_the_trainers_offline_sampling(project: dict) -> None:
    """Same preprocessed inputs, same generator seed: NomadSampler == evaluate_cases' goal-conditioned samples."""
    from training.data import BatchAssembler
    from training.evaluate import evaluate_cases
    from training.sample_records import SAMPLE_DTYPE
    from training.samples import AnchorSet, SceneFrames

    loaded = load_run_model(project["run"])
    rows, views, _ = _recorded_views(project["frames"]["A"], n_max=12, exact_only=False)
    views_arr = np.stack(views[:12])
    setup = scene_setup(loaded.run, loaded.spec, "A")
    policy = loaded.policy(setup)
    sampler = policy.sampler
    # the trainer's side: a scene whose frame table holds these views, as preprocessed for training
    n = 5
    anchors = np.arange(3, 3 + n)
    scene = SceneFrames(
        name="A", index=0, images=sampler.preprocess.to_uint8(views_arr), traj=np.zeros(12, np.int32), frame=np.arange(12, dtype=np.int32),
        xy=np.zeros((12, 2)), yaw=np.zeros(12), train=np.zeros(12, bool), recording=np.array(["r"] * 12, dtype=object), spacing=0.125,
    )
    context = anchors[:, None] + np.arange(-3, 1)[None]
    scene.anchors = {"test": AnchorSet(anchors.astype(np.int32), context.astype(np.int32), np.zeros((n, 8, 2), np.float32), np.full(n, 6, np.int32))}
    assembler = BatchAssembler(loaded.cfg)
    assembler.add_scene(scene)
    cases = np.zeros(n, SAMPLE_DTYPE)
    cases["anchor"], cases["goal"], cases["distance"], cases["action_mask"] = np.arange(n), anchors + 4, 4, True
    seed = [7, 1, 0]
    _, preview = evaluate_cases(loaded.model, loaded.diffusion, assembler, cases, 2.0, 0.9, seed=seed, preview=n)
    # the adapter's side: raw views in, as the engine hands them over
    sampler.reseed(int(np.random.SeedSequence(seed).generate_state(1)[0]))
    got = sampler(views_arr[context], views_arr[anchors + 4])
    assert got.shape == (n, 8, 2) and got.dtype == np.float32
    np.testing.assert_array_equal(got, preview.goal_conditioned)
    assert np.abs(got).max() > 0.1  # real numbers, not a zero placeholder
    # and the policy scales them by the spacing (scene A: no odometry offset)
    sampler.reseed(int(np.random.SeedSequence(seed).generate_state(1)[0]))
    policy.reset(views_arr[anchors + 4])
    np.testing.assert_allclose(policy.act(views_arr[context], np.arange(n)), preview.goal_conditioned * setup.spacing_m, rtol=1e-6)
    assert setup.spacing_source == "trained" and abs(setup.spacing_m - 0.125) < 0.01  # A's median step ~ its nominal 0.5 m/s / 4 Hz
    # reproducible noise: a policy per scene is seeded by (policy seed, scene)
    # pinned values: a seed from the process-salted hash(scene) would differ between runs and fail here
    assert noise_seed(0, "A") == 1051047128 and noise_seed(3, "B") == 1547936031


# --------------------------------------------------------------------------------- (b)


def test_online_views_preprocess_exactly_like_the_decoded_training_frames(project: dict) -> None:
    from training.data import BatchAssembler, decode_images

    loaded = load_run_model(project["run"])
    pre = FramePreprocessor(loaded.cfg, scene_setup(loaded.run, loaded.spec, "A").provenance.decode_config(), 90)
    rows, views, jpegs = _recorded_views(project["frames"]["A"], n_max=120)
    assert len(rows) >= 10, "too few frames re-render exactly to compare"
    train = decode_images(jpegs, loaded.cfg.image_size)  # what load_scene stores for these rows
    online = pre.to_uint8(np.stack(views))
    np.testing.assert_array_equal(online, train)
    assert all(pre.frame_jpeg(v) == j for v, j in zip(views[:5], jpegs[:5]))  # byte for byte the frames table's JPEG
    assembler = BatchAssembler(loaded.cfg)
    torch.testing.assert_close(pre(np.stack(views)), assembler.normalise(torch.from_numpy(train)), rtol=0, atol=0)
    # a frame is encoded once while it stays in the context window (the cache keeps the last call's frames)
    before = pre.processed
    pre.to_uint8(np.stack([views[0], views[0]]))  # in the last call
    assert pre.processed == before
    pre.to_uint8(np.stack([views[1], views[1], views[0]]))  # views[1] dropped out with the previous call
    assert pre.processed == before + 1


def test_crop_and_resize_follow_decode_for_other_camera_sizes() -> None:
    """A 4:3 camera that is not 160x120 and a 16:9 one: recorder JPEG -> decode's ImageProcessor -> decode_images."""
    import cv2

    from evaluation.episodes import view
    from policies.nomad.config import cpu_preset
    from sim.layout import build_world
    from stages.decode.config import DecodeConfig
    from stages.decode.imaging import ImageProcessor
    from stages.decode.sources.base import EncodedImage
    from training.data import decode_images

    cfg = cpu_preset()
    for w, h in ((200, 150), (224, 126)):
        world = build_world("C", 0, w, h)
        v = view(world, 3.0, 3.0, 0.5)
        camera = cv2.imencode(".jpg", cv2.cvtColor(v, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
        frame = ImageProcessor(DecodeConfig()).process(EncodedImage(camera, "jpeg")).jpeg
        want = decode_images([frame], cfg.image_size)
        got = FramePreprocessor(cfg, DecodeConfig(), camera_jpeg_quality=80).to_uint8(v[None])
        np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------------- (c)


def test_odometry_frame_waypoints_are_rotated_by_the_platform_offset(project: dict) -> None:
    loaded = load_run_model(project["run"])
    setup = scene_setup(loaded.run, loaded.spec, "B")
    assert setup.odom_yaw_offset_deg == 40.0 and setup.trained_on and setup.spacing_source == "trained"
    policy = loaded.policy(setup)
    k = np.arange(1, 9, dtype=np.float64)
    straight = np.stack([k, np.zeros(8)], axis=1)  # straight ahead, in B's odometry frame
    policy.sampler = lambda context, goals: np.repeat(straight[None], len(context), axis=0)
    img = np.zeros((2, 120, 160, 3), np.uint8)
    policy.reset(img)
    wp = policy.act(np.zeros((2, 4, 120, 160, 3), np.uint8), np.arange(2))
    angle = np.degrees(np.arctan2(wp[..., 1], wp[..., 0]))
    np.testing.assert_allclose(angle, 40.0, atol=1e-9)
    np.testing.assert_allclose(np.hypot(wp[..., 0], wp[..., 1]), k * setup.spacing_m * np.ones((2, 1)), rtol=1e-12)

    # the physics: B's recorded labels, rotated back, are the true base-frame motion (heading = yaw - offset)
    from training.samples import future_waypoints, median_step_length

    t = project["frames"]["B"].read(["trajectory", "frame", "x", "y", "yaw"]).sort_by([("trajectory", "ascending"), ("frame", "ascending")])
    xy = np.stack([t.column("x").to_numpy(), t.column("y").to_numpy()], 1)
    yaw, traj = t.column("yaw").to_numpy(), t.column("trajectory").to_numpy()
    s_med = median_step_length(xy, traj)
    assert setup.spacing_m == s_med, "deployment must scale by the spacing training normalised B's actions with"
    first = np.flatnonzero(traj == traj[0])
    r = int(first[len(first) // 2])  # mid-leg: driving
    label = future_waypoints(xy, yaw, r, 8, s_med)  # what training supervises (odometry frame)
    policy.sampler = lambda context, goals: label[None].astype(np.float64)
    policy.reset(img[:1])
    base = policy.act(np.zeros((1, 4, 120, 160, 3), np.uint8), np.arange(1))[0]
    true_yaw = yaw[r] - math.radians(40.0)
    c, s = math.cos(true_yaw), math.sin(true_yaw)
    d = xy[r + 1 : r + 9] - xy[r]
    truth = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    np.testing.assert_allclose(base, truth, atol=1e-6)  # labels are float32
    assert truth[-1, 0] > 0 and abs(truth[-1, 1]) < 0.3 * truth[-1, 0]  # the robot drives forward, not off at 40 deg


def test_spacing_comes_from_training_and_falls_back_for_scenes_it_never_saw(project: dict) -> None:
    from sim.themes import theme
    from training.results import ResultsTable

    loaded = load_run_model(project["run"])
    recorded = ResultsTable(loaded.run.results_parquet, loaded.run.results_json).waypoint_spacing()
    assert set(recorded) == set(SCENES) and all(v > 0 for v in recorded.values())
    for s in SCENES:
        assert scene_setup(loaded.run, loaded.spec, s).spacing_m == recorded[s]
    unseen = scene_setup(loaded.run, loaded.spec, "C")
    assert not unseen.trained_on and unseen.spacing_source == "platform"
    assert unseen.spacing_m == theme("C").platform.metric_waypoint_spacing


# --------------------------------------------------------------------------------- (f)


class _Recording:
    """Forwards to a policy and keeps every ``act``'s (index, waypoints)."""

    def __init__(self, policy) -> None:
        self.policy = policy
        self.outputs: list[tuple[np.ndarray, np.ndarray]] = []

    def __getattr__(self, name: str):
        return getattr(self.policy, name)

    def act(self, context, index):
        out = self.policy.act(context, index)
        self.outputs.append((np.array(index), np.array(out)))
        return out


def test_one_batch_over_all_scenes_matches_each_scene_alone_with_one_model_call_per_step(project: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    """(f) A and B in one lockstep batch: each scene's episodes and waypoints as with its own per-scene policy,
    and the encoder and each of the DDPM steps run once per control step for both scenes."""
    from evaluation.episodes import make_episodes
    from evaluation.online import run_episode_set, run_scenes

    loaded = load_run_model(project["run"])
    cfg = OnlineConfig(step_limit_factor=0.5)
    plan = plan_run_evaluation(project["run"], SCENES, 2, cfg)
    sets = {s: make_episodes(s, plan.episode_configs[s]) for s in SCENES}
    alone = {}
    for s in SCENES:
        rec = _Recording(loaded.policy(plan.setups[s]))
        alone[s] = (run_episode_set(sets[s], rec, cfg).rows, rec.outputs)

    calls = {"encode": 0, "noise": 0}
    encode, predict_noise = loaded.model.encode, loaded.model.predict_noise

    def counted(key, fn):
        def call(*args, **kwargs):
            calls[key] += 1
            return fn(*args, **kwargs)

        return call

    monkeypatch.setattr(loaded.model, "encode", counted("encode", encode))
    monkeypatch.setattr(loaded.model, "predict_noise", counted("noise", predict_noise))
    multi = loaded.scenes_policy([plan.setups[s] for s in SCENES])
    rec = _Recording(multi)
    together = run_scenes([sets[s] for s in SCENES], dict.fromkeys(SCENES, rec), cfg)
    for s in SCENES:
        got, ref = together[s].rows, alone[s][0]
        assert [(r["episode"], r["success"], r["steps"], r["collisions"]) for r in got] == [(r["episode"], r["success"], r["steps"], r["collisions"]) for r in ref]
        np.testing.assert_allclose([r["path_length"] for r in got], [r["path_length"] for r in ref], atol=1e-3)
    n_a = len(sets["A"])
    for s, lo, hi in (("A", 0, n_a), ("B", n_a, n_a + len(sets["B"]))):
        mine = [(index[(index >= lo) & (index < hi)] - lo, out[(index >= lo) & (index < hi)]) for index, out in rec.outputs]
        mine = [(i, o) for i, o in mine if i.size]
        assert len(mine) == len(alone[s][1])
        np.testing.assert_allclose(mine[0][1], alone[s][1][0][1], rtol=0, atol=1e-5)  # same views: float32 batched convolutions
        for (i, o), (ri, ro) in zip(mine, alone[s][1]):
            np.testing.assert_array_equal(i, ri)
            # later steps see views from poses that differ by those ~1e-6 m, so a few waypoints move up to ~5e-5 m
            np.testing.assert_allclose(o, ro, rtol=0, atol=1e-4)
    steps = max(r["steps"] for res in together.values() for r in res.rows)
    assert multi.calls == steps == calls["encode"]
    assert calls["noise"] == loaded.cfg.num_diffusion_iters * steps  # 10 per control step, not 10 x scenes
    assert sum(res.env_steps for res in together.values()) > steps  # several robots per call


def test_a_scenes_noise_draws_do_not_depend_on_the_other_scenes(project: dict) -> None:
    """sample_groups: a group's waypoints and its generator's stream are those of sampling it alone, whatever else is batched."""
    loaded = load_run_model(project["run"])
    model, diffusion, cfg = loaded.model, loaded.diffusion, loaded.cfg
    h, w = cfg.image_size
    torch.manual_seed(0)
    obs, goal = torch.randn(7, cfg.num_context_frames, 3, h, w), torch.randn(7, 3, h, w)
    with torch.no_grad():
        cond = model.encode(obs, goal, torch.zeros(7, dtype=torch.bool))

    def gen(seed: int) -> torch.Generator:
        return torch.Generator().manual_seed(seed)

    g_alone = gen(5)
    alone = diffusion.sample(model, cond[:3], g_alone)
    single = gen(5)
    assert torch.equal(diffusion.sample_groups(model, cond[:3], [(3, single)]), alone)  # one group is sample() itself
    for others, first in ((1, True), (4, True), (4, False)):
        g_a, g_b = gen(5), gen(9)
        other = cond[3 : 3 + others]
        if first:
            out = diffusion.sample_groups(model, torch.cat([cond[:3], other]), [(3, g_a), (others, g_b)])[:3]
        else:
            out = diffusion.sample_groups(model, torch.cat([other, cond[:3]]), [(others, g_b), (3, g_a)])[others:]
        torch.testing.assert_close(out, alone, atol=1e-4, rtol=1e-4)  # float32 batched network, 10 steps
        assert torch.equal(g_a.get_state(), g_alone.get_state())  # drew exactly what A alone draws

    class RowWise:
        """A noise network whose rows cannot see each other: the draws alone decide the samples, bit for bit."""

        @staticmethod
        def predict_noise(x, t, c):
            return 0.1 * x + c[:, :1, None]

    ref = diffusion.sample(RowWise(), cond[:3], gen(5))
    for others in (1, 4):
        out = diffusion.sample_groups(RowWise(), torch.cat([cond[3 : 3 + others], cond[:3]]), [(others, gen(9)), (3, gen(5))])
        assert torch.equal(out[others:], ref)


def test_goal_guidance_masks_or_weighs_the_goal_image(project: dict) -> None:
    """OnlineConfig.goal_guidance: 0 drives with the goal masked (the goal image then changes nothing), 1 is
    NoMaD's deployment, and w guides each DDPM step by eps_u + w (eps_c - eps_u), checked by hand."""
    loaded = load_run_model(project["run"])
    model, diffusion, cfg = loaded.model, loaded.diffusion, loaded.cfg
    plan = plan_run_evaluation(project["run"], ["A"], 1, OnlineConfig())
    h, w = cfg.image_size
    rng = np.random.default_rng(0)
    context = rng.integers(0, 256, (3, cfg.num_context_frames, h * 2, w * 2, 3), dtype=np.uint8)
    goals = [rng.integers(0, 256, (3, h * 2, w * 2, 3), dtype=np.uint8) for _ in range(2)]

    def waypoints(guidance: float, goal: np.ndarray) -> np.ndarray:
        policy = loaded.scenes_policy([plan.setups["A"]], policy_seed=3, goal_guidance=guidance)
        policy.reset(goal)
        policy.begin_scenes(["A"] * 3)
        return policy.act(context, np.arange(3))

    masked = [waypoints(0.0, g) for g in goals]
    np.testing.assert_array_equal(masked[0], masked[1])  # the goal image is not read
    shown = [waypoints(1.0, g) for g in goals]
    assert not np.array_equal(shown[0], shown[1])
    assert not np.array_equal(shown[0], masked[0])
    assert not np.array_equal(waypoints(3.0, goals[0]), shown[0])

    class RowWise:
        """A noise network linear in its context vector: guiding it is sampling it at u + w (c - u)."""

        @staticmethod
        def predict_noise(x, t, c):
            return 0.1 * x + c[:, :1, None]

    torch.manual_seed(0)
    c, u = torch.randn(4, 8), torch.randn(4, 8)
    for weight in (0.5, 2.0, 4.0):
        guided = diffusion.sample_groups(RowWise(), c, [(4, torch.Generator().manual_seed(1))], u, weight)
        by_hand = diffusion.sample_groups(RowWise(), u + weight * (c - u), [(4, torch.Generator().manual_seed(1))])
        torch.testing.assert_close(guided, by_hand, rtol=1e-5, atol=1e-5)
    assert "goal_guidance" not in OnlineConfig().to_dict()  # results cached before the option keep their key
    assert OnlineConfig(goal_guidance=0.0).to_dict()["goal_guidance"] == 0.0
    with pytest.raises(ConfigError, match="goal_guidance"):
        OnlineConfig(goal_guidance=-1.0)


# --------------------------------------------------------------------------------- (d)


def _app():
    import typer

    from cli.eval import eval_app

    app = typer.Typer()
    app.add_typer(eval_app, name="eval")
    return app


def test_cli_evaluates_a_run_writes_and_reuses_its_results(project: dict) -> None:
    import pyarrow.parquet as pq
    from typer.testing import CliRunner

    run = project["run"]
    args = ["eval", "online", str(run), "--scenes", "A", "--episodes", "2"]
    res = CliRunner().invoke(_app(), args)
    assert res.exit_code == 0, res.output
    assert "none" in res.stdout and "SPL" in res.stdout
    out = run / ONLINE_DIR
    t = pq.read_table(out / "online_episodes.parquet")
    assert t.column_names == list(EPISODE_COLUMNS) and t.num_rows == 2
    assert set(t.column("method").to_pylist()) == {"none"} and set(t.column("scene").to_pylist()) == {"A"}
    summary = json.loads((out / "online_summary.json").read_text())
    learned = summary["config"]["learned"]
    assert learned["checkpoint"]["file"] == "stage-02-B.pt" and learned["scenes"] == ["A"] and learned["unseen_scenes"] == []
    assert learned["episodes"]["A"]["seed"] == SIM_SEED  # the worlds of the recordings, read from their metadata
    assert learned["per_scene"]["A"]["preprocessing"]["source"] == "run inputs"
    mtime = (out / "online_episodes.parquet").stat().st_mtime_ns

    again = CliRunner().invoke(_app(), args)
    assert again.exit_code == 0, again.output
    assert "reusing" in again.stderr and (out / "online_episodes.parquet").stat().st_mtime_ns == mtime
    assert again.stdout.split("episodes in")[0] == res.stdout.split("episodes in")[0]  # the same table
    # the Python entry point the demo uses sees the same stored results
    api = evaluate_run_online(run, scenes=["A"], episodes_per_scene=2)
    assert api.rows == t.to_pylist()

    # a changed setting recomputes (a short step limit keeps it quick)
    short = CliRunner().invoke(_app(), [*args, "--step-factor", "0.2"])
    assert short.exit_code == 0, short.output
    assert "reusing" not in short.stderr
    rows = pq.read_table(out / "online_episodes.parquet").to_pylist()
    assert len(rows) == 2 and all(r["max_steps"] == 20 for r in rows)
    assert plan_run_evaluation(run, ["A"], 2, OnlineConfig(step_limit_factor=0.2)).cached() is not None
    masked = CliRunner().invoke(_app(), [*args, "--step-factor", "0.2", "--goal-guidance", "0"])
    assert masked.exit_code == 0, masked.output
    assert "reusing" not in masked.stderr
    assert json.loads((out / "online_summary.json").read_text())["config"]["engine"]["goal_guidance"] == 0.0

    # every setting's results are kept: back to an earlier one, they are read back, not driven again,
    # and become the run's current results (the folder the report reads)
    kept = sorted(p.name for p in (out / BY_SETTINGS_DIR).iterdir())
    assert len(kept) == 3 and plan_run_evaluation(run, ["A"], 2).key in kept
    back = CliRunner().invoke(_app(), [*args, "--step-factor", "0.2"])
    assert back.exit_code == 0, back.output
    assert "reusing" in back.stderr and back.stdout.split("episodes in")[0] == short.stdout.split("episodes in")[0]
    assert pq.read_table(out / "online_episodes.parquet").to_pylist() == rows
    assert "goal_guidance" not in json.loads((out / "online_summary.json").read_text())["config"]["engine"]  # NoMaD's 1, left out


def test_eval_online_protocol_study_is_the_studys_own_closed_loop(project: dict) -> None:
    """`eval online RUN --protocol study --episode-seed s --policy-seed s` drives what `study` drives for seed s
    (the same settings key, so it reads back the study's results rather than driving them again)."""
    from typer.testing import CliRunner

    from study.plan import OnlineProtocol

    run, protocol = project["run"], OnlineProtocol()
    studys = plan_run_evaluation(run, ["A"], config=protocol.engine_config(), episode_config=protocol.episode_config(), **protocol.seeds(1))
    res = CliRunner().invoke(_app(), ["eval", "online", str(run), "--scenes", "A", "--protocol", "study", "--episode-seed", "1", "--policy-seed", "1"])
    assert res.exit_code == 0, res.output
    assert studys.key in {p.name for p in (run / ONLINE_DIR / BY_SETTINGS_DIR).iterdir()}


def test_a_run_trained_without_context_frames_is_driven_with_its_own_window(project: dict) -> None:
    """policy.context_size=0 (the current view alone) is a valid run; the closed loop gives it one frame, not four."""
    from cli.session import Session
    from training.launch import prepare, split_overrides

    runner = Session(config_path=project["root"] / "hyperdcm.toml").runner()
    over, _ = split_overrides([*TINY, "policy.context_size=0"])
    prepared = prepare(runner, "none", ["A"], "cpu", 1, 0, over)
    prepared.trainer.run()
    run = prepared.run_dir.path
    plan = plan_run_evaluation(run, ["A"], 1, OnlineConfig(step_limit_factor=0.2))
    assert plan.config.context_frames == 1 and plan.settings["engine"]["context_frames"] == 1
    # the four-frame run's plan keeps the default window, so its results keep their key
    assert plan_run_evaluation(project["run"], ["A"], 1).settings["engine"]["context_frames"] == 4
    results = evaluate_run_online(run, scenes=["A"], episodes_per_scene=1, config=OnlineConfig(step_limit_factor=0.2))
    assert len(results.rows) == 1 and results.rows[0]["steps"] >= 1


# --------------------------------------------------------------------------------- (e)


def test_clear_errors_for_what_is_not_an_evaluable_run(project: dict, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    def fails(arg: str) -> str:
        res = CliRunner().invoke(_app(), ["eval", "online", arg, "--scenes", "A", "-n", "1"])
        assert res.exit_code != 0 and isinstance(res.exception, LearnedPolicyError), res.output
        return str(res.exception)

    msg = fails(str(tmp_path))
    assert "not a training run directory (no run.json)" in msg and str(tmp_path) in msg
    assert "no such training run directory" in fails(str(tmp_path / "nope"))

    bare = tmp_path / "runs" / "none-000000000000"
    (bare / "checkpoints").mkdir(parents=True)
    shutil.copy(project["run"] / "run.json", bare / "run.json")
    msg = fails(str(bare))
    assert "no stage checkpoint" in msg and "hyperdcm-pipe train --method none --scenes A,B --preset cpu --seed 0" in msg

    shutil.copy(project["run"] / "checkpoints" / "stage-01-A.pt", bare / "checkpoints" / "stage-01-A.pt")
    msg = fails(str(bare))
    assert "the final stage (B) has no checkpoint" in msg and "--stage 1" in msg
    (bare / "checkpoints" / "stage-01-A.pt").write_bytes(b"not a checkpoint")
    from training.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="stage-01-A.pt: not a checkpoint this version can use") as info:
        evaluate_run_online(bare, scenes=["A"], episodes_per_scene=1, stage=1)
    assert info.value.exit_code == 4
    with pytest.raises(LearnedPolicyError, match="not a simulator scene"):
        plan_run_evaluation(project["run"], ["Z"])


# --------------------------------------------------------------------------------- (g)


@pytest.fixture(scope="module")
def straight_b(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One short recording of scene B made with SimConfig.yaw_offsets off (straight camera, aligned odometry)."""
    from sim.config import SimConfig
    from sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("yaw_off")
    paths = generate_dataset(root, ["B"], seed=SIM_SEED, config=SimConfig(trajectories_per_scene=1, recordings_per_scene=1, workers=1, yaw_offsets=False))
    return paths["B"][0]


def _recordings_of(monkeypatch: pytest.MonkeyPatch, project: dict, sources: dict[str, list[Path]]) -> None:
    """Make the run's decode entries of ``sources``' scenes read those recordings (decode settings as the run's)."""
    from types import SimpleNamespace

    import evaluation.learned_policy as lp

    real = lp._scene_decode_entries
    decode = dict(project["frames"]["B"].manifest["config"])

    def entries(run, spec, scene):
        if scene in sources:
            return [SimpleNamespace(manifest={"config": decode, "source": {"path": str(p)}}) for p in sources[scene]]
        return real(run, spec, scene)

    monkeypatch.setattr(lp, "_scene_decode_entries", entries)


def _mcap_frames(path: Path, n_max: int) -> list[tuple[dict, bytes]]:
    """(true robot pose, recorded camera JPEG) of a recording's first ``n_max`` camera frames."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from sim.recorder import TOPIC_GROUND_TRUTH, TOPIC_IMAGE

    gt: dict[int, dict] = {}
    camera: list[tuple[int, bytes]] = []
    with open(path, "rb") as f:
        for _s, ch, msg, ros in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=[TOPIC_GROUND_TRUTH, TOPIC_IMAGE]):
            if ch.topic == TOPIC_GROUND_TRUTH:
                gt[msg.log_time] = json.loads(ros.data)["robot"]
            elif len(camera) < n_max:
                camera.append((msg.log_time, bytes(ros.data)))
    return [(gt[t], jpg) for t, jpg in camera if t in gt]


def _differs(view: np.ndarray, recorded_jpeg: bytes, quality: int = 90) -> float:
    """Mean absolute difference (levels) of ``view`` through the recorder's JPEG and the recorded frame."""
    import cv2

    def decoded(jpg: bytes) -> np.ndarray:
        return cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)

    mine = cv2.imencode(".jpg", cv2.cvtColor(view, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()
    return float(np.abs(decoded(mine) - decoded(recorded_jpeg)).mean())


def test_a_run_on_recordings_without_yaw_offsets_deploys_without_them(project: dict, straight_b: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Scene B recorded with yaw offsets off: odometry offset 0 (not B's 40 deg), and the engine drives in a straight-camera world."""
    from evaluation.episodes import make_episode, make_episodes, view
    from evaluation.online import run_episode_set
    from sim.layout import build_world
    from sim.themes import theme

    run = project["run"]
    before = plan_run_evaluation(run, ["A", "B"], 1)
    _recordings_of(monkeypatch, project, {"B": [straight_b]})
    loaded = load_run_model(run)
    setup = scene_setup(loaded.run, loaded.spec, "B")
    prov = setup.provenance
    assert (prov.odom_yaw_offset_deg, prov.camera_yaw_offset_deg, prov.scene_structure) == (0.0, 0.0, "hierarchical")
    assert theme("B").platform.odom_yaw_offset_deg == 40.0  # what the deployment used to rotate by
    assert setup.odom_yaw_offset_deg == 0.0 and setup.odom_yaw_source == "recordings"
    assert setup.to_dict()["odom_yaw_source"] == "recordings"

    plan = plan_run_evaluation(run, ["A", "B"], 1)
    ecfg = plan.episode_configs["B"]
    assert not ecfg.yaw_offsets and ecfg.structure == "hierarchical" and ecfg.seed == SIM_SEED
    assert plan.episode_configs["A"].yaw_offsets  # A's recordings were made with offsets (A's are 0 anyway)
    assert plan.settings["per_scene"]["B"]["odom_yaw_offset_deg"] == 0.0 and plan.settings["episodes"]["B"]["yaw_offsets"] is False
    assert plan.key != before.key  # results of the old deployment are not reused
    assert before.settings["per_scene"]["B"]["odom_yaw_source"] == "recordings"  # the project's own recordings state B's 40 deg

    # the engine's world is the recordings' world: its view at a recorded pose is the recorded frame
    es = make_episodes("B", replace(ecfg, episodes_per_scene=1))
    assert es.world.camera.yaw_offset_deg == 0.0
    frames = _mcap_frames(straight_b, 40)
    offset_world = build_world("B", SIM_SEED, 160, 120)  # what make_episodes built before: B's camera turned 12 deg
    # ground truth keeps poses rounded to 1e-4, so a re-render may differ by a level here and there (not by a scene)
    here = [_differs(view(es.world, r["x"], r["y"], r["yaw"]), jpg) for r, jpg in frames]
    there = [_differs(view(offset_world, r["x"], r["y"], r["yaw"]), jpg) for r, jpg in frames]
    assert len(frames) == 40 and max(here) < 0.3 and min(there) > 5.0, (max(here), min(there))
    r, jpg = frames[30]  # driving
    far = max((es.episodes[0].start, es.episodes[0].goal), key=lambda q: math.hypot(q[0] - r["x"], q[1] - r["y"]))
    goal = (far[0], far[1])
    ep = make_episode(es.world, es.grid, "B", 0, (r["x"], r["y"]), goal, start_yaw=r["yaw"])
    assert ep is not None

    class Context:
        uses_images = True

        def reset(self, goal_images):
            self.seen = []

        def act(self, context, index):
            self.seen.append(context.copy())
            return np.zeros((len(index), 8, 2))

    policy = Context()
    run_episode_set(es.__class__(es.scene, es.config, es.world, es.grid, [ep]), policy, OnlineConfig(min_step_limit=1, step_limit_factor=1e-3))
    seen = policy.seen[0][0, -1]  # the context frame the policy got at the recorded pose
    np.testing.assert_array_equal(seen, view(es.world, r["x"], r["y"], r["yaw"]))
    assert _differs(seen, jpg) < 0.3


def test_recordings_of_one_scene_made_two_ways_are_a_config_error(project: dict, straight_b: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    offset_b = Path(project["frames"]["B"].manifest["source"]["path"])
    _recordings_of(monkeypatch, project, {"B": [offset_b, straight_b]})
    loaded = load_run_model(project["run"])
    with pytest.raises(ConfigError, match="generated in different ways") as info:
        scene_setup(loaded.run, loaded.spec, "B")
    assert str(offset_b) in str(info.value) and str(straight_b) in str(info.value)
    assert "odometry yaw offset 40 deg" in str(info.value) and "odometry yaw offset 0 deg" in str(info.value)


def test_without_recorded_offsets_the_platforms_are_used_and_said(project: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    """Metadata without the keys (older simulator) or no metadata at all: the platform's offsets, the default world."""
    import sim.recorder
    from evaluation.learned_policy import world_settings

    real = sim.recorder.read_metadata

    def old_metadata(path):
        md = real(path)
        for k in ("odom_yaw_offset_deg", "camera_yaw_offset_deg", "scene_structure"):
            md.pop(k, None)
        return md

    monkeypatch.setattr(sim.recorder, "read_metadata", old_metadata)
    loaded = load_run_model(project["run"])
    setup = scene_setup(loaded.run, loaded.spec, "B")
    p = setup.provenance
    assert (p.odom_yaw_offset_deg, p.camera_yaw_offset_deg, p.scene_structure) == (None, None, None) and p.sim_seed == SIM_SEED
    assert setup.odom_yaw_offset_deg == 40.0 and setup.odom_yaw_source == "platform" and setup.to_dict()["odom_yaw_source"] == "platform"
    assert world_settings("B", p) == {"yaw_offsets": True, "structure": "hierarchical"}
    unseen = scene_setup(loaded.run, loaded.spec, "C")  # no recordings at all
    assert unseen.odom_yaw_source == "platform" and unseen.provenance.camera_yaw_offset_deg is None
    # the key hashes the values, not where they came from: same numbers, same stored results
    monkeypatch.setattr(sim.recorder, "read_metadata", real)
    recorded = plan_run_evaluation(project["run"], ["B"], 1)
    monkeypatch.setattr(sim.recorder, "read_metadata", old_metadata)
    assumed = plan_run_evaluation(project["run"], ["B"], 1)
    assert recorded.settings["per_scene"]["B"]["odom_yaw_source"] == "recordings" and assumed.settings["per_scene"]["B"]["odom_yaw_source"] == "platform"
    assert recorded.key == assumed.key
