"""The NoMaD policy: sample construction, action normalisation, networks, diffusion, EMA, metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.errors import ConfigError
from policies.nomad.batch import NomadBatch
from policies.nomad.config import NomadConfig, preset
from policies.nomad.diffusion import ActionNormalizer, NomadDiffusion
from policies.nomad.ema import EmaWeights
from policies.nomad.model import NomadPolicy, count_parameters
from training.evaluate import constant_path_scores, successes, trajectory_cosine, waypoint_cosine
from training.samples import (
    SceneFrames,
    build_anchors,
    draw_test_cases,
    draw_train_samples,
    future_waypoints,
    median_step_length,
)

TINY = dict(image_size=(16, 16), conv_channels=(8, 16), encoding_size=16, mha_num_layers=1, mha_ff_dim=32,
            down_dims=(8, 16, 32), diffusion_step_embed_dim=8, dist_hidden=(8,), mha_dropout=0.0)


# ---- samples -----------------------------------------------------------------------------
def straight_scene(lengths: list[int], step: float = 0.25, train: list[bool] | None = None) -> SceneFrames:
    """Trajectories driving along +x at ``step`` metres per frame, yaw 0."""
    traj = np.concatenate([np.full(n, i) for i, n in enumerate(lengths)]).astype(np.int32)
    frame = np.concatenate([np.arange(n) for n in lengths]).astype(np.int32)
    xy = np.stack([frame * step, traj * 10.0], axis=1).astype(np.float64)
    flags = train if train is not None else [True] * len(lengths)
    return SceneFrames(
        name="S", index=0, images=np.zeros((len(traj), 3, 4, 4), np.uint8), traj=traj, frame=frame, xy=xy,
        yaw=np.zeros(len(traj)), train=np.concatenate([np.full(n, f) for n, f in zip(lengths, flags)]),
        recording=np.array(["r"] * len(traj), dtype=object), spacing=step,
    )


def test_future_waypoints_are_rotated_into_the_robot_frame_and_scaled() -> None:
    xy = np.array([[1.0, 1.0], [1.0, 2.0], [1.0, 3.0], [0.0, 3.0]])
    yaw = np.full(4, math.pi / 2)  # facing +y
    got = future_waypoints(xy, yaw, 0, 3, spacing=0.5)
    # forward 1 m, forward 2 m, then 1 m to the robot's left (-x in the world is +y for the robot)
    np.testing.assert_allclose(got, [[2.0, 0.0], [4.0, 0.0], [4.0, 2.0]], atol=1e-12)


def test_anchors_need_context_and_the_full_horizon() -> None:
    cfg = NomadConfig()
    scene = straight_scene([15, 30])
    anchors = build_anchors(scene, cfg)["train"]
    # frames 3..(T-1-8) of each trajectory: 4 + 19 anchors
    assert len(anchors) == 4 + 19
    assert anchors.rows[:4].tolist() == [3, 4, 5, 6]
    assert anchors.context[0].tolist() == [0, 1, 2, 3]  # oldest first, ending at the current frame
    np.testing.assert_allclose(anchors.actions[0], [[k, 0.0] for k in range(1, 9)])  # one spacing per step
    # largest goal offset: frames left in the trajectory, capped at max_dist_cat = 20
    assert anchors.max_offset[:4].tolist() == [11, 10, 9, 8]
    assert anchors.max_offset[4] == 20 and anchors.max_offset[-1] == 8


def test_goal_offsets_negatives_and_action_masks_follow_nomad() -> None:
    cfg = NomadConfig()
    scene = straight_scene([40, 40, 40])
    build_anchors(scene, cfg)
    anchors = scene.anchors["train"]
    rng = np.random.default_rng(0)
    s = np.concatenate([draw_train_samples(scene, cfg, rng) for _ in range(300)])
    rows = anchors.rows[s["anchor"]]
    neg = s["negative"]
    # negatives: goal from another trajectory, distance label max_dist_cat, no action loss
    assert (scene.traj[s["goal"][neg]] != scene.traj[rows[neg]]).all()
    assert (s["distance"][neg] == 20).all() and not s["action_mask"][neg].any()
    # positives: goal k frames ahead on the same trajectory, 1 <= k <= max offset
    k = s["goal"][~neg] - rows[~neg]
    assert (k == s["distance"][~neg]).all() and (k >= 1).all() and (k <= anchors.max_offset[s["anchor"][~neg]]).all()
    assert (scene.traj[s["goal"][~neg]] == scene.traj[rows[~neg]]).all()
    # action mask exactly on 3 < k < 20
    np.testing.assert_array_equal(s["action_mask"][~neg], (k > 3) & (k < 20))
    # offsets are uniform on 0..max: anchors with max 20 draw a negative with probability 1/21
    full = anchors.max_offset[s["anchor"]] == 20
    assert neg[full].mean() == pytest.approx(1 / 21, abs=0.01)


def test_test_cases_are_later_frames_of_the_same_test_trajectory_and_fixed() -> None:
    cfg = NomadConfig()
    scene = straight_scene([40, 40, 40, 40], train=[True, False, True, False])
    build_anchors(scene, cfg)
    a = draw_test_cases(scene, cfg, 20, seed=0)
    b = draw_test_cases(scene, cfg, 20, seed=0)
    np.testing.assert_array_equal(a, b)
    rows = scene.anchors["test"].rows[a["anchor"]]
    assert not scene.train[rows].any()
    assert (scene.traj[a["goal"]] == scene.traj[rows]).all()
    k = a["goal"] - rows
    assert ((k > 3) & (k < 20)).all() and a["action_mask"].all() and len(a) == 20


def test_waypoint_spacing_is_the_median_step() -> None:
    xy = np.array([[0, 0], [0.1, 0], [0.3, 0], [0.6, 0], [5, 5], [5.2, 5]], dtype=float)
    traj = np.array([0, 0, 0, 0, 1, 1])
    # steps within trajectories: 0.1, 0.2, 0.3, 0.2 (the 0 -> 1 jump is not a step)
    assert median_step_length(xy, traj) == pytest.approx(0.2)


# ---- action normalisation ------------------------------------------------------------------
def test_action_normalisation_by_hand_and_round_trip() -> None:
    norm = ActionNormalizer(NomadConfig())
    wp = torch.tensor([[[1.0, 0.0], [2.0, 0.5], [2.5, 4.5]]])
    got = norm.to_model(wp)
    # deltas (1, 0), (1, 0.5), (0.5, 4); x: 2 (d + 2.5) / 7.5 - 1, y: 2 (d + 4) / 8 - 1
    expected = [[2 * 3.5 / 7.5 - 1, 0.0], [2 * 3.5 / 7.5 - 1, 0.125], [2 * 3.0 / 7.5 - 1, 1.0]]
    np.testing.assert_allclose(got[0].numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(norm.to_waypoints(got).numpy(), wp.numpy(), atol=1e-6)


# ---- networks --------------------------------------------------------------------------------
def tiny_batch(cfg: NomadConfig, b: int = 4, seed: int = 0) -> NomadBatch:
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    return NomadBatch(
        obs=torch.randn(b, cfg.num_context_frames, 3, h, w, generator=g),
        goal=torch.randn(b, 3, h, w, generator=g),
        actions=torch.randn(b, cfg.len_traj_pred, 2, generator=g),
        distance=torch.arange(b, dtype=torch.float32),
        action_mask=torch.ones(b),
        goal_mask=torch.zeros(b, dtype=torch.bool),
    )


def test_goal_masking_removes_the_goal_from_the_condition() -> None:
    cfg = preset("cpu", **TINY)
    torch.manual_seed(0)
    model = NomadPolicy(cfg).eval()
    b = tiny_batch(cfg)
    other_goal = torch.randn_like(b.goal)
    masked = torch.ones(4, dtype=torch.bool)
    with torch.no_grad():
        c1 = model.encode(b.obs, b.goal, masked)
        c2 = model.encode(b.obs, other_goal, masked)
        c3 = model.encode(b.obs, b.goal, ~masked)
        c4 = model.encode(b.obs, other_goal, ~masked)
    torch.testing.assert_close(c1, c2)  # masked: the goal image cannot matter
    assert (c3 - c4).abs().max() > 1e-4  # unmasked: it does
    assert c1.shape == (4, cfg.encoding_size)
    noise = model.predict_noise(b.actions, torch.tensor([3]), c1)
    assert noise.shape == b.actions.shape and model.predict_distance(c1).shape == (4,)


def test_loss_masks_by_hand() -> None:
    cfg = preset("cpu", **TINY)
    torch.manual_seed(0)
    model = NomadPolicy(cfg).requires_grad_(False)  # loss values only: no autograd graph
    diff = NomadDiffusion(cfg)
    b = tiny_batch(cfg)
    b.action_mask = torch.zeros(4)
    out = diff.loss(model, b, torch.Generator().manual_seed(0))
    assert float(out.diffusion) == 0.0  # no supervised action
    # the distance loss ignores goal-masked samples: changing their labels changes nothing
    b.action_mask = torch.ones(4)
    b.goal_mask = torch.tensor([True, True, False, False])
    base = diff.loss(model, b, torch.Generator().manual_seed(0))
    b.distance = torch.tensor([100.0, -50.0, 2.0, 3.0])
    moved = diff.loss(model, b, torch.Generator().manual_seed(0))
    assert float(moved.distance) == pytest.approx(float(base.distance), rel=1e-6)
    pred = model.predict_distance(base.cond).detach()
    assert float(base.distance) == pytest.approx(float(((pred[2:] - torch.tensor([2.0, 3.0])) ** 2).mean()), rel=1e-5)
    assert float(base.total) == pytest.approx(1e-4 * float(base.distance) + (1 - 1e-4) * float(base.diffusion), rel=1e-6)


def test_ddpm_is_nomads_and_sampling_is_seeded() -> None:
    cfg = preset("cpu", **TINY)
    diff = NomadDiffusion(cfg)
    sc = diff.train_scheduler.config
    assert (sc.num_train_timesteps, sc.beta_schedule, sc.clip_sample, sc.prediction_type) == (10, "squaredcos_cap_v2", True, "epsilon")
    assert diff.sample_scheduler.timesteps.tolist() == list(range(9, -1, -1))
    torch.manual_seed(0)
    model = NomadPolicy(cfg).eval()
    cond = torch.randn(3, cfg.encoding_size)
    a = diff.sample(model, cond, torch.Generator().manual_seed(5))
    b = diff.sample(model, cond, torch.Generator().manual_seed(5))
    assert a.shape == (3, 8, 2)
    torch.testing.assert_close(a, b)
    # clip_sample bounds the modelled deltas to [-1, 1]: waypoints stay inside action_stats' reach
    step_max = torch.tensor([5.0, 4.0])
    assert (torch.diff(a, dim=1, prepend=torch.zeros(3, 1, 2)).abs() <= step_max + 1e-5).all()


def test_ema_uses_nomads_power_schedule_on_the_new_diffusers_api() -> None:
    lin = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        lin.weight.fill_(1.0)
    ema = EmaWeights(lin, power=0.75, max_decay=0.9999)
    # diffusers counts from 1 and uses step - 1: decay(1) = 0, decay(n) = 1 - n'^-0.75 with n' = n - 1 ... + 1
    assert ema.decay(1) == 0.0
    assert ema.decay(101) == pytest.approx(1 - 101 ** -0.75)  # not (1 + 100) / (10 + 100)
    ema.step(lin)  # decay 0: shadow = 1
    with torch.no_grad():
        lin.weight.fill_(3.0)
    ema.step(lin)  # decay(2) = 1 - 2^-0.75
    d = 1 - 2 ** -0.75
    assert float(ema.averaged(lin).weight.detach()) == pytest.approx(d * 1.0 + (1 - d) * 3.0)
    assert float(lin.weight.detach()) == 3.0  # the trained weights are untouched
    state = ema.state_dict()
    other = EmaWeights(lin, 0.75, 0.9999)
    other.load_state_dict(state)
    assert other.steps == 2 and float(other.averaged(lin).weight.detach()) == pytest.approx(d + (1 - d) * 3.0)



def test_ema_steps_give_diffusers_weights_and_checkpoints_load_either_way() -> None:
    """EmaWeights against diffusers' EMAModel (NoMaD's settings, foreach) step by step, warm-up and frozen parameters included."""
    from diffusers.training_utils import EMAModel

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(7, 13), torch.nn.GELU(), torch.nn.Linear(13, 3))  # odd sizes: vector tails
    ref = EMAModel(net.parameters(), decay=0.9999, min_decay=0.0, update_after_step=0, use_ema_warmup=True, inv_gamma=1.0, power=0.75, foreach=True)
    ema = EmaWeights(net, power=0.75, max_decay=0.9999)

    def same_as_diffusers() -> None:
        assert ema.steps == ref.optimization_step and ema.cur_decay == ref.cur_decay_value
        assert ema.decay(ema.steps + 1) == ref.get_decay(ref.optimization_step + 1)
        for a, b in zip(ref.shadow_params, ema.shadow):
            assert float((a - b).abs().max()) <= 1e-6

    for _ in range(40):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        ref.step(net.parameters())
        ema.step(net)
        same_as_diffusers()
    net[0].bias.requires_grad_(False)  # frozen parameters: copied, as diffusers does
    ref.step(net.parameters())
    ema.step(net)
    torch.testing.assert_close(ema.shadow[1], net[0].bias, rtol=0, atol=0)
    same_as_diffusers()
    net[0].bias.requires_grad_(True)

    # a checkpoint written by either loads into the other and goes on identically
    theirs = EmaWeights(net, 0.75, 0.9999)
    theirs.load_state_dict(ref.state_dict())
    back = EMAModel(net.parameters(), decay=0.9999, min_decay=0.0, update_after_step=0, use_ema_warmup=True, inv_gamma=1.0, power=0.75, foreach=True)
    back.load_state_dict(ema.state_dict())
    assert set(ema.state_dict()) == set(ref.state_dict())
    for _ in range(3):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        for e in (ema, theirs):
            e.step(net)
        for r in (ref, back):
            r.step(net.parameters())
    for a, b, c, d in zip(ema.shadow, theirs.shadow, ref.shadow_params, back.shadow_params):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
        torch.testing.assert_close(c, d, rtol=0, atol=0)
        assert float((a - c).abs().max()) <= 1e-6
    averaged = ema.averaged(net)
    assert not averaged.training and all(torch.equal(p, s) for p, s in zip(averaged.parameters(), ema.shadow))


def test_an_ema_state_of_the_wrong_kind_or_shape_is_a_value_error() -> None:
    net = torch.nn.Linear(3, 2)
    ema = EmaWeights(net, 0.75, 0.9999)
    good = ema.state_dict()
    for bad, words in (
        ({**good, "shadow_params": [torch.zeros(2, 3)]}, "do not match"),
        ({**good, "shadow_params": [torch.zeros(3, 2), torch.zeros(2)]}, "do not match"),
        ({**good, "shadow_params": "weights"}, "not a list of tensors"),
        ({**good, "optimization_step": "two"}, "not a count"),
        ({**good, "power": 0.5}, "power is 0.5"),
        ([1, 2, 3], "not a dict"),
    ):
        with pytest.raises(ValueError, match=words):
            ema.load_state_dict(bad)  # type: ignore[arg-type]
    assert ema.steps == 0 and torch.equal(ema.shadow[0], net.weight)  # refused states change nothing


def test_the_multi_tensor_adamw_gives_the_per_tensor_loops_weights() -> None:
    """The trainer's AdamW (foreach) against torch's default CPU path, on the cpu preset's model: the same bits,
    so results trained before the switch are reproduced."""
    from policies.nomad.diffusion import nomad_optimizer

    cfg = preset("cpu")
    weights = []
    for make in (nomad_optimizer, lambda m, c: torch.optim.AdamW(m.parameters(), lr=c.lr, weight_decay=c.weight_decay, foreach=False)):
        torch.manual_seed(0)
        model = NomadPolicy(cfg)
        opt = make(model, cfg)
        grads = torch.Generator().manual_seed(1)
        for _ in range(5):
            for p in model.parameters():
                p.grad = torch.randn(p.shape, generator=grads)
            opt.step()
        weights.append([p.detach().clone() for p in model.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*weights))


# ---- presets ------------------------------------------------------------------------------------
def test_paper_preset_has_nomads_sizes() -> None:
    cfg = preset("paper")
    assert (cfg.context_size, cfg.len_traj_pred, cfg.image_size, cfg.encoding_size) == (3, 8, (96, 96), 256)
    assert (cfg.mha_num_layers, cfg.mha_num_heads, cfg.mha_ff_dim, cfg.down_dims) == (4, 4, 1024, (64, 128, 256))
    assert (cfg.num_diffusion_iters, cfg.batch_size, cfg.lr, cfg.ema_power, cfg.alpha) == (10, 256, 1e-4, 0.75, 1e-4)
    model = NomadPolicy(cfg)
    enc = model.vision_encoder
    assert enc.compress_obs.in_features == 1280
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())  # GroupNorm instead
    assert 15e6 < count_parameters(model) < 25e6  # NoMaD reports ~19M
    with torch.no_grad():
        b = tiny_batch(cfg, b=1)
        cond = model.encode(b.obs, b.goal, b.goal_mask)
    assert cond.shape == (1, 256)
    # NoMaD keeps EfficientNet's head dropout (p = 0.2) on the pooled features while training, none in eval
    assert cfg.encoder_dropout == 0.2 and cfg.to_dict()["encoder_dropout"] == 0.2
    from policies.nomad.model import EfficientNetEncoder

    obs_enc = next(m for m in model.modules() if isinstance(m, EfficientNetEncoder))
    x = torch.randn(4, 3, 96, 96)
    obs_enc.train()
    with torch.no_grad():
        zeros = float((obs_enc(x) == 0).float().mean())
    obs_enc.eval()
    with torch.no_grad():
        assert float((obs_enc(x) == 0).float().mean()) < 0.01 and 0.1 < zeros < 0.3
    # a run stored before the field trained without it; the conv encoder has none, and its runs keep their ids
    assert NomadConfig.from_dict({k: v for k, v in cfg.to_dict().items() if k != "encoder_dropout"}).encoder_dropout == 0.0
    assert "encoder_dropout" not in preset("cpu").to_dict()
    with pytest.raises(ConfigError, match="encoder_dropout must lie in"):
        preset("paper", encoder_dropout=1.0)


def test_cpu_preset_and_config_errors() -> None:
    cfg = preset("cpu")
    assert cfg.encoder == "conv" and cfg.image_size == (32, 32) and cfg.batch_size == 32
    assert count_parameters(NomadPolicy(cfg)) < 2e6
    with pytest.raises(ConfigError, match="choose one of: paper, cpu"):
        preset("gpu")
    with pytest.raises(ConfigError, match="unknown policy setting"):
        preset("cpu", lr_max=1.0)
    with pytest.raises(ConfigError, match="divisible by n_groups"):
        preset("cpu", down_dims=(12, 24, 48))


# ---- metrics ------------------------------------------------------------------------------------
def test_success_needs_more_than_90_percent_of_waypoints_within_delta() -> None:
    truth = torch.zeros(3, 8, 2)
    pred = torch.zeros(3, 8, 2)
    pred[1, 7] = torch.tensor([1.01, 0.0])  # 7 of 8 within 1.0: 87.5% is not more than 90%
    pred[2, :] = torch.tensor([0.6, 0.8])  # every waypoint at distance exactly 1.0: within
    assert successes(pred, truth, delta=1.0, fraction=0.9).tolist() == [True, False, True]
    assert successes(pred, truth, delta=1.0, fraction=0.8).tolist() == [True, True, True]


def test_a_constant_path_scores_the_cases_it_is_within_delta_of() -> None:
    # four cases symmetric about ``base``, so their mean path is ``base`` exactly:
    # two shifted by 0.5 at every waypoint, two with only waypoint 3 off by 1.5
    base = torch.stack([torch.arange(1.0, 9.0), torch.zeros(8)], dim=1)
    truth = base.repeat(4, 1, 1)
    truth[0, :, 0] += 0.5
    truth[1, :, 0] -= 0.5
    truth[2, 3, 1] += 1.5
    truth[3, 3, 1] -= 1.5
    mean = truth.mean(dim=0)
    assert torch.equal(mean, base)
    mse = (2 * 8 * 0.5**2 + 2 * 1.5**2) / 16 / 4  # per-case mean over the 8 x 2 coordinates, then over the 4 cases
    assert constant_path_scores(mean, truth, delta=2.0, fraction=0.9) == (100.0, pytest.approx(mse))
    assert constant_path_scores(mean, truth, delta=1.0, fraction=0.9)[0] == 50.0  # 7 of 8 within is not > 90 %
    assert constant_path_scores(mean, truth, delta=1.0, fraction=0.8)[0] == 100.0
    assert constant_path_scores(mean, truth, delta=0.5, fraction=0.9)[0] == 50.0  # at exactly delta is within
    assert constant_path_scores(mean, truth, delta=0.4, fraction=0.9)[0] == 0.0
    assert constant_path_scores(mean, truth[:0], delta=2.0, fraction=0.9) == (None, None)


def test_cosine_metrics() -> None:
    truth = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])
    pred = torch.tensor([[[0.0, 1.0], [4.0, 0.0]]])
    assert waypoint_cosine(pred, truth).item() == pytest.approx(0.5)  # (0 + 1) / 2
    # flattened (0, 1, 4, 0) . (1, 0, 2, 0) = 8; norms sqrt(17), sqrt(5)
    assert trajectory_cosine(pred, truth).item() == pytest.approx(8 / math.sqrt(17 * 5))


def test_batch_assembly_gathers_each_samples_own_frames_across_scenes() -> None:
    """Every row of a mixed two-scene batch holds its own context frames, goal and labels, normalised as one image is."""
    from training.data import BatchAssembler

    cfg = preset("cpu", **TINY)
    rng = np.random.default_rng(4)
    asm = BatchAssembler(cfg)
    scenes = []
    for index, lengths in enumerate(([30, 25], [40])):
        scene = straight_scene(lengths)
        scene = SceneFrames(**{**scene.__dict__, "index": index, "images": rng.integers(0, 256, (scene.num_frames, 3, 16, 16), dtype=np.uint8)})
        build_anchors(scene, cfg)
        asm.add_scene(scene)
        scenes.append(scene)
    samples = np.concatenate([draw_train_samples(s, cfg, np.random.default_rng(s.index)) for s in scenes])
    samples = samples[rng.permutation(len(samples))[:24]]
    assert len(np.unique(samples["scene"])) == 2
    mask = rng.random(len(samples)) < 0.5
    batch = asm.assemble(samples, mask)
    for i, smp in enumerate(samples):
        scene = scenes[int(smp["scene"])]
        anchors = scene.anchors["train"]
        for j, row in enumerate(anchors.context[smp["anchor"]]):
            assert torch.equal(batch.obs[i, j], asm.normalise(torch.from_numpy(scene.images[row : row + 1]))[0])
        assert torch.equal(batch.goal[i], asm.normalise(torch.from_numpy(scene.images[smp["goal"] : smp["goal"] + 1]))[0])
        np.testing.assert_array_equal(batch.actions[i].numpy(), anchors.actions[smp["anchor"]])
    assert batch.obs.dtype == torch.float32 and batch.goal_mask.tolist() == mask.tolist()


def test_a_shifted_view_is_a_turned_robot_and_its_labels_turn_back() -> None:
    """policy.yaw_augment_px: a view shifted k pixels is the simulator's view from a robot turned atan(k / f) left,
    and the shifted sample's labels are the same route seen from that robot."""
    from sim.layout import build_world
    from sim.planner import OccupancyGrid
    from training.data import shift_heading

    cfg = preset("cpu", yaw_augment_px=4)
    assert cfg.to_dict()["yaw_augment_px"] == 4 and "yaw_augment_px" not in preset("cpu").to_dict()  # old run ids stay
    h, w = cfg.image_size
    f = cfg.focal_px
    world = build_world("A", 0, width=w, height=h)
    grid = OccupancyGrid(world, 0.2)
    rng = np.random.default_rng(1)
    closer = 0
    for _ in range(12):
        x, y = grid.random_free_point(rng)
        yaw = rng.uniform(-math.pi, math.pi)
        base = world.render(x, y, yaw).transpose(2, 0, 1).astype(np.uint8)
        for k in (-3, 3):
            turned = world.render(x, y, yaw + math.atan(k / f)).transpose(2, 0, 1).astype(float)
            obs = np.repeat(base[None, None], 2, axis=1)  # two context frames
            shifted = obs.copy()
            shift_heading(shifted, np.zeros((1, 8, 2), np.float32), np.array([k]), f)
            assert np.array_equal(shifted[0, 0], shifted[0, 1])  # every context frame alike
            inner = slice(abs(k), w - abs(k))  # the columns that stay in view
            err = np.abs(shifted[0, 0][..., inner] - turned[..., inner]).mean()
            closer += err < np.abs(base[..., inner] - turned[..., inner]).mean()
    assert closer >= 22  # of 24: the shift stands for the turn (a nearly uniform view may not say)

    # labels: world points ahead in the frame of a robot at yaw, then of the robot turned by atan(k / f)
    pts = rng.uniform(-3, 3, (5, 8, 2))
    ks = np.array([-4, -1, 0, 2, 4])
    yaw = 0.7

    def local(p: np.ndarray, heading: float) -> np.ndarray:
        c, s = math.cos(heading), math.sin(heading)
        return np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1]], axis=-1)

    actions = local(pts, yaw).astype(np.float32)
    obs = rng.integers(0, 256, (5, 2, 3, h, w), dtype=np.uint8)
    before = obs.copy()
    shift_heading(obs, actions, ks, f)
    for i, k in enumerate(ks):
        np.testing.assert_allclose(actions[i], local(pts[i], yaw + math.atan(k / f)), atol=1e-5)
    assert np.array_equal(obs[2], before[2])  # k = 0 untouched
    assert np.array_equal(obs[3][..., 2:], before[3][..., :-2]) and np.array_equal(obs[3][..., :2], np.repeat(before[3][..., :1], 2, -1))
    with pytest.raises(ConfigError, match="yaw_augment_px"):
        preset("cpu", yaw_augment_px=16)


def test_the_action_read_out_adds_its_masked_mse_and_reaches_the_encoders() -> None:
    """policy.action_aux_weight: total = NoMaD's loss + w x masked mean of |head(cond) - normalised actions|^2; off, the
    model and its state dict are NoMaD's (no head), and the other weights start the same either way."""
    cfg0 = preset("cpu", **TINY)
    cfg1 = preset("cpu", **TINY, action_aux_weight=0.5)
    assert "action_aux_weight" not in cfg0.to_dict() and cfg1.to_dict()["action_aux_weight"] == 0.5
    torch.manual_seed(0)
    m0 = NomadPolicy(cfg0)
    torch.manual_seed(0)
    m1 = NomadPolicy(cfg1)
    assert m0.action_head is None and not any(k.startswith("action_head") for k in m0.state_dict())
    shared = m0.state_dict()
    assert all(torch.equal(v, m1.state_dict()[k]) for k, v in shared.items())
    b = tiny_batch(cfg0)
    b.action_mask = torch.tensor([1.0, 0.0, 1.0, 1.0])
    out0 = NomadDiffusion(cfg0).loss(m0, b, torch.Generator().manual_seed(0))
    diff1 = NomadDiffusion(cfg1)
    out1 = diff1.loss(m1, b, torch.Generator().manual_seed(0))
    per = ((m1.read_out_actions(out1.cond) - diff1.normalizer.to_model(b.actions)) ** 2).mean(dim=(1, 2))
    by_hand = (per * b.action_mask).mean() / (b.action_mask.mean() + 1e-2)
    assert float((out1.total - out0.total).detach()) == pytest.approx(0.5 * float(by_hand.detach()), rel=1e-5)
    out1.total.backward()
    out0.total.backward()
    g0 = m0.vision_encoder.compress_obs.weight.grad
    g1 = m1.vision_encoder.compress_obs.weight.grad
    assert not torch.allclose(g0, g1)  # the read-out's error reaches the encoders
    with pytest.raises(ConfigError, match="action_aux_weight"):
        preset("cpu", action_aux_weight=-1.0)


def test_a_scene_that_mixes_robots_step_lengths_is_warned_about() -> None:
    """One spacing scales every label: 0.12 m and 0.38 m a frame in one scene (two of NoMaD's data sets) got labels 3x apart, silently."""
    from training.samples import mixed_spacing_warning

    rng = np.random.default_rng(0)

    def trajectories(steps: list[float]) -> tuple[np.ndarray, np.ndarray]:
        xy, traj = [], []
        for t, step in enumerate(steps):
            n = 40
            heading = rng.uniform(-np.pi, np.pi)
            d = step * rng.uniform(0.9, 1.1, n)  # a robot's own speed varies a little
            path = np.cumsum(np.stack([d * np.cos(heading), d * np.sin(heading)], axis=1), axis=0)
            path[10:15] = path[9]  # it stands still a moment: not another spacing
            xy.append(path)
            traj += [t] * n
        return np.concatenate(xy), np.array(traj)

    xy, traj = trajectories([0.12] * 10 + [0.38] * 10)
    line = mixed_spacing_warning("A", xy, traj, 0.3)
    assert line is not None and line.startswith("WARNING scene A:") and "0.12" in line and "0.38" in line and "own scene" in line
    assert mixed_spacing_warning("A", *trajectories([0.25] * 20), 0.25) is None
    assert mixed_spacing_warning("A", *trajectories([0.2, 0.3] * 10), 0.25) is None  # 1.5x: one robot at two speeds
