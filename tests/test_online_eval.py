"""Online (closed-loop) evaluation: metrics, episodes, the engine, scripted policies, the CLI.

The engine is validated by policies whose outcome is known: an oracle that
follows the ground-truth path must succeed everywhere with SPL near 1, a
robot that stands still never succeeds, and one that drives into a wall
registers collisions and stops at the wall.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from evaluation.episodes import EPISODE_STREAM, EpisodeConfig, make_episode, make_episodes
from evaluation.metrics import aggregate, collisions_per_metre, episode_spl, episodes_line, spl, success_rate
from evaluation.online import EPISODE_COLUMNS, OnlineConfig, evaluate_online, run_batch, run_episode_set, run_scenes, step_limit
from evaluation.policy_api import (
    LabelOraclePolicy,
    OraclePolicy,
    PolicyOutputError,
    SpacingUnitsPolicy,
    StandStillPolicy,
    StraightAheadPolicy,
    to_robot_frame,
)
from pipeline.errors import ConfigError, HyperdcmError
from sim.layout import scene_rng
from sim.themes import SCENE_IDS

SMALL = EpisodeConfig(episodes_per_scene=3)


@pytest.fixture(scope="module")
def sets() -> dict:
    return {s: make_episodes(s, SMALL) for s in SCENE_IDS}


# ---------------------------------------------------------------- metrics


def test_spl_on_hand_made_numbers() -> None:
    # S=1, l=10, p=10 -> 1; S=1, l=10, p=20 -> 0.5; failure -> 0; p < l is capped at 1
    assert spl([1, 1, 0], [10.0, 10.0, 5.0], [10.0, 20.0, 5.0]) == pytest.approx(0.5)
    assert spl([True, True], [4.0, 3.0], [2.0, 4.0]) == pytest.approx((1.0 + 0.75) / 2)
    assert episode_spl(False, 5.0, 5.0) == 0.0
    assert episode_spl(True, 5.0, 0.0) == 1.0
    with pytest.raises(ValueError, match="shortest path length must be > 0"):
        episode_spl(True, 0.0, 1.0)
    assert success_rate([1, 0, 0, 1]) == 0.5
    assert collisions_per_metre([2, 1], [1.0, 2.0]) == pytest.approx(1.0)
    assert collisions_per_metre([0, 0], [0.0, 0.0]) == 0.0
    assert collisions_per_metre([1], [0.0]) is None
    rows = [{"success": True, "collisions": 3, "path_length": 2.5}, {"success": False, "collisions": 1, "path_length": 1.25}]
    assert episodes_line(rows) == "SR  50.0 % (2 episodes)  collisions    4  driven    3.8 m"


def test_aggregate_groups_and_percentages() -> None:
    rows = [
        {"method": "m", "scene": "A", "success": True, "shortest_path": 10.0, "path_length": 20.0, "collisions": 1, "steps": 4},
        {"method": "m", "scene": "B", "success": False, "shortest_path": 10.0, "path_length": 5.0, "collisions": 2, "steps": 6},
        {"method": "n", "scene": "A", "success": True, "shortest_path": 2.0, "path_length": 2.0, "collisions": 0, "steps": 2},
    ]
    t = aggregate(rows)
    assert [r["method"] for r in t] == ["m", "n"]
    assert t[0]["sr"] == pytest.approx(50.0) and t[0]["spl"] == pytest.approx(25.0)
    assert t[0]["collisions_per_m"] == pytest.approx(3 / 25) and t[0]["mean_steps"] == 5.0
    assert t[1]["sr"] == 100.0 and t[1]["spl"] == 100.0 and t[1]["collisions_per_m"] == 0.0
    assert len(aggregate(rows, by=("method", "scene"))) == 3


# --------------------------------------------------------------- episodes


def test_episodes_are_seeded_valid_and_not_training_legs(sets: dict) -> None:
    for scene, es in sets.items():
        world, grid = es.world, es.grid
        for ep in es:
            assert world.is_free(*ep.start[:2]) and world.is_free(*ep.goal[:2])
            assert ep.straight_distance_m >= SMALL.min_goal_distance_m
            assert 0 < ep.shortest_path_m <= ep.reference_length_m + 1e-9
            assert ep.shortest_path_m >= ep.straight_distance_m - 1e-6
            assert world.clearance(ep.path[:, 0], ep.path[:, 1]).min() >= world.robot_radius
            np.testing.assert_array_equal(ep.goal_image, world.render(*ep.goal))
            assert ep.goal_image.shape == (SMALL.image_height, SMALL.image_width, 3)
        # the recordings' legs start where stream 2 draws; episodes use their own stream
        rec_starts = {grid.random_free_point(scene_rng(0, scene, 2, i)) for i in range(2)}
        assert not rec_starts & {ep.start[:2] for ep in es}
    assert EPISODE_STREAM not in (1, 2, 3)
    # deterministic, and episode j does not depend on how many are drawn
    again = make_episodes("E", EpisodeConfig(episodes_per_scene=2), world=sets["E"].world)
    for a, b in zip(again, sets["E"]):
        assert a.start == b.start and a.goal == b.goal and a.shortest_path_m == b.shortest_path_m
    other = make_episodes("E", EpisodeConfig(episodes_per_scene=1, episode_seed=1), world=sets["E"].world)
    assert other.episodes[0].start != sets["E"].episodes[0].start
    with pytest.raises(ConfigError):
        EpisodeConfig(episodes_per_scene=0)


def test_episodes_are_drawn_in_the_world_of_their_world_settings(sets: dict) -> None:
    """EpisodeConfig.yaw_offsets / structure build the world as SimConfig does; the default world keeps its old settings dict."""
    from sim.layout import build_world

    assert "yaw_offsets" not in EpisodeConfig().to_dict() and "structure" not in EpisodeConfig().to_dict()
    cfg = EpisodeConfig(episodes_per_scene=1, yaw_offsets=False, structure="flat")
    assert cfg.to_dict()["yaw_offsets"] is False and cfg.to_dict()["structure"] == "flat"
    straight = make_episodes("B", cfg)
    assert straight.world.camera.yaw_offset_deg == 0.0 and straight.world.structure == "flat"
    assert sets["B"].world.camera.yaw_offset_deg == 12.0 and sets["B"].world.structure == "hierarchical"
    want = build_world("B", 0, 160, 120, "flat", yaw_offsets=False)
    ep = straight.episodes[0]
    np.testing.assert_array_equal(ep.goal_image, want.render(*ep.goal))  # the goal image is the straight camera's
    assert not np.array_equal(ep.goal_image, sets["B"].world.render(*ep.goal))
    # a world built another way is refused rather than silently used
    with pytest.raises(ConfigError, match="camera_yaw_offset_deg"):
        make_episodes("B", cfg, world=sets["B"].world)
    assert make_episodes("B", cfg, world=want).world is want
    for bad in ({"structure": "tree"}, {"yaw_offsets": "no"}):
        with pytest.raises(ConfigError, match="episode config"):
            EpisodeConfig(**bad)  # type: ignore[arg-type]


# ----------------------------------------------------------------- engine


def test_oracle_succeeds_everywhere_with_spl_near_one(sets: dict) -> None:
    res = evaluate_online(lambda s: OraclePolicy(), SCENE_IDS, episode_sets=sets, episodes=SMALL)
    assert len(res.rows) == 3 * len(SCENE_IDS)
    assert list(res.rows[0]) == list(EPISODE_COLUMNS)
    (row,) = res.table()
    assert row["method"] == "oracle" and row["sr"] == 100.0 and row["spl"] >= 90.0
    assert row["collisions_per_m"] < 0.05
    for r in res.per_scene():
        assert r["sr"] == 100.0, r
    cfg = OnlineConfig()
    for r in res.rows:
        # SPL is against the metric shortest path, and the planner's path it follows keeps clear of furniture
        # (a detour in a cluttered room); what the oracle promises is to drive its path without wandering
        planned = sets[r["scene"]].episodes[r["episode"]].path
        assert r["path_length"] <= 1.05 * float(np.hypot(*np.diff(planned, axis=0).T).sum()), r
        assert r["final_distance"] <= cfg.success_radius_m
        assert r["steps"] < r["max_steps"]
        assert r["spl"] == pytest.approx(r["shortest_path"] / max(r["path_length"], r["shortest_path"]))


def test_standing_still_never_succeeds(sets: dict) -> None:
    res = evaluate_online(lambda s: StandStillPolicy(), SCENE_IDS, episode_sets=sets, episodes=SMALL)
    (row,) = res.table()
    assert row["sr"] == 0.0 and row["spl"] == 0.0 and row["collisions"] == 0 and row["path_length"] == 0.0
    for r in res.rows:
        assert r["steps"] == r["max_steps"]
        assert r["final_distance"] == pytest.approx(r["start_distance"])
        speed = sets[r["scene"]].world.theme.platform.speed_mps
        assert r["max_steps"] == step_limit(r["shortest_path"], speed, OnlineConfig())


def _facing_wall(es, oblique: bool = False):
    """An episode whose start has an obstacle 0.8..3 m ahead in some heading: (episode, heading, distance).

    ``oblique``: only headings 30-60 degrees off the axes (the worlds' walls are axis-aligned).
    """
    world = es.world
    for ep in es:
        x, y = ep.start[:2]
        for yaw in np.linspace(-math.pi, math.pi, 72, endpoint=False):
            if oblique and not 30 <= math.degrees(yaw) % 90 <= 60:
                continue
            d = np.arange(0.0, 6.0, 0.005)
            free = world.is_free_many(x + d * math.cos(yaw), y + d * math.sin(yaw))
            hit = float(d[np.argmin(free)]) if not free.all() else math.inf
            if 0.8 <= hit <= 3.0:
                return ep, float(yaw), hit
    raise AssertionError("no start faces a wall")


def test_driving_into_a_wall_registers_collisions(sets: dict) -> None:
    es = sets["A"]
    base, yaw, hit = _facing_wall(es)
    ep = make_episode(es.world, es.grid, "A", 99, base.start[:2], base.goal[:2], start_yaw=yaw)
    assert ep is not None and ep.start[2] == pytest.approx(yaw)
    cfg = OnlineConfig(record_trajectories=True)
    res = run_batch(es.world, [ep], StraightAheadPolicy(), cfg, "straight")
    (r,) = res.rows
    assert r["collisions"] > 0 and not r["success"]
    (row,) = res.table()
    assert row["collisions_per_m"] > 0
    # it drove up to the wall (within one substep of the first blocked point) and no further
    assert hit - 0.06 <= r["path_length"] <= hit + 1e-6
    # blocked every control step after reaching the wall: collisions = steps - steps needed to get there
    spacing = es.world.theme.platform.metric_waypoint_spacing
    assert r["collisions"] >= r["steps"] - math.ceil(hit / spacing) - 1
    traj = res.trajectories[("straight", "A", 99)]
    assert es.world.is_free_many(traj[:, 0], traj[:, 1]).all()


def test_sliding_keeps_the_free_component_of_a_blocked_move_and_still_counts_the_collision(sets: dict) -> None:
    es = sets["A"]
    base, yaw, hit = _facing_wall(es, oblique=True)
    ep = make_episode(es.world, es.grid, "A", 99, base.start[:2], base.goal[:2], start_yaw=yaw)
    rows, trajs = {}, {}
    for slide in (False, True):
        res = run_batch(es.world, [ep], StraightAheadPolicy(), OnlineConfig(record_trajectories=True, slide_on_collision=slide), "straight")
        (rows[slide],) = res.rows
        trajs[slide] = res.trajectories[("straight", "A", 99)]
    assert rows[False]["path_length"] <= hit + 1e-6 < rows[True]["path_length"]  # it went on along the wall
    assert rows[True]["collisions"] > 0  # every control step that met the wall still counts
    assert es.world.is_free_many(trajs[True][:, 0], trajs[True][:, 1]).all()  # and never entered it
    # the setting is part of the results' settings only when on: results from before it keep their key
    assert "slide_on_collision" not in OnlineConfig().to_dict() and OnlineConfig(slide_on_collision=True).to_dict()["slide_on_collision"]


def test_context_frames_and_goal_image_reach_the_policy(sets: dict) -> None:
    es = sets["E"]
    seen: list[np.ndarray] = []
    goals: list[np.ndarray] = []

    class Recorder(OraclePolicy):
        def reset(self, goal_images: np.ndarray) -> None:
            goals.append(goal_images.copy())

        def act(self, context, index):
            seen.append(context.copy())
            return super().act(context, index)

    pol = Recorder(uses_images=True)
    res = run_batch(es.world, es.episodes[:2], pol, OnlineConfig(record_trajectories=True), "rec")
    assert goals[0].shape == (2, *es.episodes[0].goal_image.shape)
    np.testing.assert_array_equal(goals[0][1], es.episodes[1].goal_image)
    first = seen[0]
    assert first.shape == (2, 4, *es.episodes[0].goal_image.shape) and first.dtype == np.uint8
    start_view = es.world.render(*es.episodes[0].start)
    for k in range(4):  # padded with the first frame
        np.testing.assert_array_equal(first[0, k], start_view)
    traj = res.trajectories[("rec", "E", es.episodes[0].index)]
    np.testing.assert_array_equal(seen[1][0, 3], es.world.render(*traj[1]))  # newest last
    np.testing.assert_array_equal(seen[1][0, 2], start_view)
    np.testing.assert_array_equal(seen[3][0, 0], start_view)
    np.testing.assert_array_equal(seen[4][0, 0], es.world.render(*traj[1]))  # oldest first, window slides
    assert all(r["success"] for r in res.rows)


def test_spacing_units_adapter_matches_metres(sets: dict) -> None:
    es = sets["E"]
    spacing = es.world.theme.platform.metric_waypoint_spacing

    def sampler(context: np.ndarray, goals: np.ndarray) -> np.ndarray:
        assert context.shape[1] == 4 and goals.shape[0] == context.shape[0]
        k = np.arange(1, 9, dtype=np.float64)
        return np.repeat(np.stack([k, np.zeros(8)], 1)[None], len(context), axis=0)  # straight, spacing units

    cfg = OnlineConfig(step_limit_factor=0.5)
    a = run_batch(es.world, es.episodes[:1], SpacingUnitsPolicy(sampler, spacing), cfg, "x").rows[0]
    b = run_batch(es.world, es.episodes[:1], StraightAheadPolicy(), cfg, "x").rows[0]
    assert a == b


def test_bad_policy_output_is_a_clear_error(sets: dict) -> None:
    es = sets["E"]

    class Bad(StandStillPolicy):
        name = "bad"

        def __init__(self, out) -> None:
            super().__init__()
            self.out = out

        def act(self, context, index):
            return self.out(len(index))

    with pytest.raises(PolicyOutputError, match="shape"):
        run_episode_set(es, Bad(lambda n: np.zeros((n, 2))))
    with pytest.raises(PolicyOutputError, match="NaN"):
        run_episode_set(es, Bad(lambda n: np.full((n, 8, 2), np.nan)))
    with pytest.raises(ConfigError, match="success radius"):
        run_episode_set(es, StandStillPolicy(), OnlineConfig(success_radius_m=50.0))
    with pytest.raises(ConfigError):
        OnlineConfig(target_waypoint=8)


def test_robot_frame_and_batching_do_not_change_results(sets: dict) -> None:
    p = to_robot_frame(np.array([[[1.0, 1.0]]]), np.array([[1.0, 0.0, math.pi / 2]]))
    np.testing.assert_allclose(p, [[[1.0, 0.0]]], atol=1e-12)  # ahead of a robot facing +y
    es = sets["C"]
    a = run_episode_set(es, OraclePolicy(), OnlineConfig(batch_size=0)).rows
    b = run_episode_set(es, OraclePolicy(), OnlineConfig(batch_size=1)).rows
    assert a == b


@pytest.mark.parametrize("name", ["oracle", "straight"])
@pytest.mark.parametrize("batch_size", [0, 4])
def test_a_multi_scene_batch_gives_each_scene_its_results_alone(sets: dict, name: str, batch_size: int) -> None:
    """All scenes in one lockstep batch (or batches of 4 slots spanning scenes) == each scene run by itself, exactly."""
    from evaluation.policy_api import scripted_policy

    cfg = OnlineConfig(batch_size=batch_size, record_trajectories=True)
    together = run_scenes([sets[s] for s in SCENE_IDS], {s: scripted_policy(name) for s in SCENE_IDS}, cfg, name)
    assert list(together) == list(SCENE_IDS)
    for s in SCENE_IDS:
        alone = run_episode_set(sets[s], scripted_policy(name), cfg, name)
        assert together[s].rows == alone.rows and together[s].env_steps == alone.env_steps
        for key, traj in alone.trajectories.items():
            np.testing.assert_array_equal(together[s].trajectories[key], traj)
    if name == "straight":  # the scenes' own obstacles and step limits were used: walls were hit
        assert sum(r["collisions"] for res in together.values() for r in res.rows) > 0


def test_evaluate_online_batches_all_scenes_and_keeps_row_order(sets: dict) -> None:
    """One policy call per control step for every scene it serves; rows by scene, then episode; timing filled."""

    class Shared(OraclePolicy):
        """One scripted object given two scenes: it sees one world, so the engine refuses."""

    calls: list[int] = []

    class Counting(StraightAheadPolicy):
        def act(self, context, index):
            calls.append(len(index))
            return super().act(context, index)

    seen: list[str] = []
    res = evaluate_online(lambda s: Counting(), SCENE_IDS, episode_sets=sets, progress=lambda s, r: seen.append(s))
    assert seen == list(SCENE_IDS)
    assert [(r["scene"], r["episode"]) for r in res.rows] == [(s, e.index) for s in SCENE_IDS for e in sets[s].episodes]
    assert res.seconds > 0 and res.env_steps == sum(r["steps"] for r in res.rows) == sum(calls)

    class MultiScene:
        """A non-privileged policy steering slots of several scenes: it is called once per control step for all."""

        name = "multi"
        uses_images = False

        def __init__(self) -> None:
            self.calls = 0
            self.scenes: list[str] = []

        def reset(self, goal_images):
            pass

        def begin_scenes(self, scenes):
            self.scenes = list(scenes)

        def set_goals(self, goal_images, index):
            pass

        def act(self, context, index):
            self.calls += 1
            return np.zeros((len(index), 8, 2))

    pol = MultiScene()
    per_scene = run_scenes([sets[s] for s in SCENE_IDS], dict.fromkeys(SCENE_IDS, pol), OnlineConfig(), "multi")
    assert pol.scenes == [s for s in SCENE_IDS for _ in sets[s].episodes]
    assert pol.calls == max(r["steps"] for res in per_scene.values() for r in res.rows)  # one call per control step
    with pytest.raises(ConfigError, match="begin_scenes"):  # a scripted policy sees one world
        run_scenes([sets["A"], sets["B"]], dict.fromkeys(["A", "B"], Shared()))


# -------------------------------------------------------------------- CLI


def test_cli_online_scripted_writes_table(tmp_path) -> None:
    import pyarrow.parquet as pq
    import typer
    from typer.testing import CliRunner

    from cli.eval import eval_app

    app = typer.Typer()
    app.add_typer(eval_app, name="eval")
    out = tmp_path / "ev"
    res = CliRunner().invoke(app, ["eval", "online", "--policy", "oracle,still", "--scenes", "E", "-n", "2", "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "oracle" in res.output and "SPL" in res.output
    t = pq.read_table(out / "online_episodes.parquet")
    assert t.column_names == list(EPISODE_COLUMNS) and t.num_rows == 4
    assert b"hyperdcm.online" in t.schema.metadata
    summary = json.loads((out / "online_summary.json").read_text())
    by = {r["method"]: r for r in summary["table"]}
    assert by["oracle"]["sr"] == 100.0 and by["still"]["sr"] == 0.0
    assert summary["config"]["engine"]["success_radius_m"] == 1.0
    bad = CliRunner().invoke(app, ["eval", "online", "--scenes", "E"])
    assert bad.exit_code != 0 and isinstance(bad.exception, ConfigError)
    # the study's protocol from the command line: a chain of subgoal images every 2 s of the route
    chain = tmp_path / "chain"
    res = CliRunner().invoke(app, ["eval", "online", "--policy", "oracle", "--scenes", "E", "-n", "2", "--subgoal-spacing", "2", "-o", str(chain)])
    assert res.exit_code == 0, res.output
    rows = pq.read_table(chain / "online_episodes.parquet").to_pylist()
    # a chain, handed over along the way (arriving within the success radius may leave its last nodes unvisited)
    assert all(r["success"] and r["subgoals"] > 2 and r["subgoals_reached"] > 2 for r in rows), rows
    assert json.loads((chain / "online_summary.json").read_text())["config"]["episodes"]["subgoal_spacing_s"] == 2.0
    # or the study's whole protocol at once: its routes, episode count and radii, the same settings the study stores
    from study.plan import OnlineProtocol

    study = tmp_path / "study"
    res = CliRunner().invoke(app, ["eval", "online", "--policy", "oracle", "--scenes", "E", "--protocol", "study", "-o", str(study)])
    assert res.exit_code == 0, res.output
    config = json.loads((study / "online_summary.json").read_text())["config"]
    protocol = OnlineProtocol()
    assert {k: config["episodes"][k] for k in ("episodes_per_scene", "leg_min_s", "leg_max_s", "min_goal_distance_m", "subgoal_spacing_s")} == {
        "episodes_per_scene": protocol.episodes_per_scene, "leg_min_s": protocol.leg_min_s, "leg_max_s": protocol.leg_max_s,
        "min_goal_distance_m": protocol.min_goal_distance_m, "subgoal_spacing_s": protocol.subgoal_spacing_s,
    }  # fmt: skip
    assert config["engine"]["success_radius_m"] == protocol.success_radius_m and config["engine"]["subgoal_radius_m"] == protocol.subgoal_radius_m
    assert pq.read_table(study / "online_episodes.parquet").num_rows == protocol.episodes_per_scene
    clash = CliRunner().invoke(app, ["eval", "online", "--policy", "oracle", "--scenes", "E", "--protocol", "study", "-n", "3"])
    assert clash.exit_code != 0 and isinstance(clash.exception, ConfigError) and "--episodes" in str(clash.exception)


def test_load_run_policy_says_what_is_missing(tmp_path) -> None:
    from evaluation.learned_policy import load_run_policy

    with pytest.raises(HyperdcmError, match="training consumer"):
        load_run_policy(tmp_path, "A")
    with pytest.raises(HyperdcmError, match="no such training run"):
        load_run_policy(tmp_path / "nope", "A")


# ------------------------------------------------------------ subgoal chain


def test_subgoal_arcs_and_poses_on_hand_numbers() -> None:
    from evaluation.episodes import route_poses, subgoal_arcs

    np.testing.assert_allclose(subgoal_arcs(10.0, 3.0), [3.0, 6.0, 10.0])  # 9 is within 1.5 of the end
    np.testing.assert_allclose(subgoal_arcs(10.0, 2.0), [2.0, 4.0, 6.0, 8.0, 10.0])
    np.testing.assert_allclose(subgoal_arcs(10.0, 0.0), [10.0])
    np.testing.assert_allclose(subgoal_arcs(1.0, 5.0), [1.0])
    # an L-shaped route: 2 m east, then 2 m north
    path = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    poses = route_poses(path, np.array([1.0, 3.0, 4.0]))
    np.testing.assert_allclose(poses[:, :2], [[1.0, 0.0], [2.0, 1.0], [2.0, 2.0]], atol=1e-12)
    np.testing.assert_allclose(poses[:, 2], [0.0, math.pi / 2, math.pi / 2], atol=1e-12)


def _hand_route(es, parts: int = 6):
    """The longest episode of ``es`` rebuilt with a hand-placed chain: ``parts`` subgoals on its path, images marked 10, 20, ..."""
    from evaluation.episodes import Episode

    base = max(es.episodes, key=lambda e: e.reference_length_m)
    step = len(base.path) // parts
    poses = np.array([[*base.path[j], 0.0] for j in range(step, step * (parts - 1) + 1, step)] + [list(base.goal)])
    h, w = base.goal_image.shape[:2]
    images = np.stack([np.full((h, w, 3), 10 * (i + 1), dtype=np.uint8) for i in range(len(poses))])
    return Episode(
        scene=base.scene, index=7, start=base.start, goal=base.goal, path=base.path, shortest_path_m=base.shortest_path_m,
        goal_image=base.goal_image, subgoals=poses, subgoal_images=images,
    )


def test_subgoal_chain_advances_in_order_when_within_the_radius(sets: dict) -> None:
    es = sets["B"]
    ep = _hand_route(es)
    calls: list[tuple[int, int]] = []  # (act calls so far, image mark handed over)
    resets: list[np.ndarray] = []

    class Recorder(OraclePolicy):
        acts = 0

        def reset(self, goal_images):
            resets.append(goal_images.copy())

        def set_goals(self, goal_images, index):
            assert list(index) == [0]
            calls.append((self.acts, int(goal_images[0, 0, 0, 0])))

        def act(self, context, index):
            self.acts += 1
            return super().act(context, index)

    cfg = OnlineConfig(record_trajectories=True, subgoal_radius_m=0.3, success_radius_m=0.3)
    res = run_batch(es.world, [ep], Recorder(), cfg, "rec")
    (row,) = res.rows
    assert row["success"] and row["subgoals"] == 6 and row["subgoals_reached"] == 6
    assert int(resets[0][0, 0, 0, 0]) == 10  # conditioned on the first subgoal
    # the rule by hand on the driven trajectory: after control step t, move on while within 0.3 m of the current subgoal
    traj = res.trajectories[("rec", ep.scene, 7)]
    expected, j = [], 0
    for t in range(1, len(traj) - 1):  # the last step ended the episode: nothing more is handed over
        near = [k for k in range(j, 5) if math.hypot(*(traj[t, :2] - ep.subgoals[k, :2])) <= 0.3]
        if near:
            j = near[-1] + 1
            expected.append((t, 10 * (j + 1)))
    assert calls == expected
    assert [v for _t, v in calls] == [20, 30, 40, 50, 60]  # each subgoal once, in order, the goal's image last


def test_advance_skips_every_subgoal_in_reach_but_never_the_goal() -> None:
    from evaluation.episodes import Episode
    from evaluation.online import _start_batch, advance_subgoals

    img = np.zeros((4, 4, 3), dtype=np.uint8)
    chain = np.array([[1.0, 0.0, 0.0], [1.2, 0.0, 0.0], [3.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    ep = Episode("A", 0, (0.0, 0.0, 0.0), (5.0, 0.0, 0.0), np.array([[0.0, 0.0], [5.0, 0.0]]), 5.0, img, chain, np.stack([img] * 4))

    class _W:
        class theme:
            class platform:
                speed_mps = 1.0

    batch = _start_batch([(_W(), [ep])], OnlineConfig(subgoal_radius_m=0.5))
    assert batch.subgoal[0] == 0  # 1 m from the first subgoal: not yet
    batch.pose[0] = (0.9, 0.0, 0.0)
    assert list(advance_subgoals(batch, np.array([0]), 0.5)) == [0] and batch.subgoal[0] == 2  # both in reach: past the farther
    assert advance_subgoals(batch, np.array([0]), 0.5).size == 0  # 2.1 m from subgoal 2: stays
    batch.pose[0] = (3.2, 0.0, 0.0)
    advance_subgoals(batch, np.array([0]), 0.5)
    assert batch.subgoal[0] == 3  # conditioned on the goal
    batch.pose[0] = (5.0, 0.0, 0.0)
    assert advance_subgoals(batch, np.array([0]), 10.0).size == 0 and batch.subgoal[0] == 3  # never past it
    # cutting a corner: near the third subgoal while the first is current skips to the goal
    batch.subgoal[0], batch.pose[0] = 0, (3.0, 0.3, 0.0)
    advance_subgoals(batch, np.array([0]), 0.5)
    assert batch.subgoal[0] == 3


@pytest.fixture(scope="module")
def chain_sets(sets: dict) -> dict:
    """The study's protocol (subgoal chain), 3 episodes per scene, in the worlds of ``sets``."""
    from dataclasses import replace

    from study.plan import OnlineProtocol

    ecfg = replace(OnlineProtocol().episode_config(), episodes_per_scene=3)
    return {s: make_episodes(s, ecfg, world=sets[s].world) for s in SCENE_IDS}


def test_study_protocol_brackets_oracle_and_standing_still(chain_sets: dict) -> None:
    from study.plan import OnlineProtocol

    cfg = OnlineProtocol().engine_config()
    assert any(len(ep.subgoals) >= 3 for es in chain_sets.values() for ep in es)
    oracle = evaluate_online(lambda s: OraclePolicy(), SCENE_IDS, config=cfg, episode_sets=chain_sets)
    still = evaluate_online(lambda s: StandStillPolicy(), SCENE_IDS, config=cfg, episode_sets=chain_sets)
    (o,) = oracle.table()
    (z,) = still.table()
    assert o["sr"] >= 95.0 and z["sr"] == 0.0
    for r in oracle.rows:
        assert r["subgoals_reached"] == r["subgoals"] if r["success"] else r["subgoals_reached"] < r["subgoals"]
    assert all(r["subgoals_reached"] == 0 for r in still.rows)
    summary = oracle.summary()
    assert summary["config"]["episodes"]["subgoal_spacing_s"] == OnlineProtocol().subgoal_spacing_s


@pytest.mark.parametrize("scene", ["B", "D"])
def test_training_labels_read_through_the_deployment_transform_reach_the_goal(chain_sets: dict, scene: str) -> None:
    """The label oracle: what training would label the reference route with, read as a learned policy's output is read.

    B and D are the fast platforms with odometry yaw offsets (+40, +25 deg).
    Read as deployed the labels drive the robot to the goal like the
    scripted oracle, at its pace; read with the offset negated they do not,
    so the check sees the frame and the scale the waypoints are read in.
    """
    import math

    from sim.themes import theme
    from study.plan import OnlineProtocol
    from training.samples import future_waypoints

    cfg = OnlineProtocol().engine_config()
    es = chain_sets[scene]
    offset = math.radians(theme(scene).platform.odom_yaw_offset_deg)
    deployed = run_episode_set(es, LabelOraclePolicy(), cfg).rows
    assert all(r["success"] for r in deployed) and sum(r["collisions"] for r in deployed) == 0
    # at the oracle's pace: a waypoint scale off by a factor would change the steps taken
    oracle = run_episode_set(es, OraclePolicy(), cfg).rows
    assert [abs(a["steps"] - b["steps"]) <= 1 for a, b in zip(deployed, oracle)] == [True] * len(oracle)
    negated = run_episode_set(es, LabelOraclePolicy(odom_yaw_offset_rad=-offset), cfg).rows
    assert not any(r["success"] for r in negated)

    # its labels are training's: future_waypoints over the recorded (offset) heading, in spacing units
    pol = LabelOraclePolicy()
    pol.begin(es.world, es.episodes[:1])
    ep = es.episodes[0]
    pol.observe_poses(np.array([ep.start]), np.array([0]))
    lab = pol.labels(np.array([0]))[0]
    spacing = es.world.theme.platform.metric_waypoint_spacing
    ahead = pol.route_ahead(np.array([0]))[0]  # progress is monotone: the same projection again
    xy = np.concatenate([[ep.start[:2]], ahead])
    np.testing.assert_allclose(lab, future_waypoints(xy, np.full(len(xy), ep.start[2] + offset), 0, 8, spacing), atol=1e-6)
    assert abs(math.degrees(math.atan2(lab[0, 1], lab[0, 0])) + theme(scene).platform.odom_yaw_offset_deg) < 10


def test_chain_episodes_are_deterministic_per_seed(chain_sets: dict, sets: dict) -> None:
    from dataclasses import replace

    es = chain_sets["D"]
    again = make_episodes("D", replace(es.config, episodes_per_scene=2), world=sets["D"].world)
    for a, b in zip(again, es):
        assert a.start == b.start and a.goal == b.goal
        np.testing.assert_array_equal(a.subgoals, b.subgoals)
        np.testing.assert_array_equal(a.subgoal_images, b.subgoal_images)
    other = make_episodes("D", replace(es.config, episodes_per_scene=1, episode_seed=1), world=sets["D"].world)
    assert other.episodes[0].start != es.episodes[0].start
    # the chain is the reference path's: subgoal images are the views at their poses, the goal last
    for ep in es:
        np.testing.assert_array_equal(ep.subgoal_images[-1], ep.goal_image)
        np.testing.assert_array_equal(ep.subgoal_images[0], es.world.render(*ep.subgoals[0]))
        assert es.world.is_free_many(ep.subgoals[:, 0], ep.subgoals[:, 1]).all()
    from study.plan import OnlineProtocol

    assert OnlineProtocol.seeds(3) == {"episode_seed": 3, "policy_seed": 3}


def test_learned_adapter_takes_the_next_subgoal_and_a_policy_without_set_goals_is_refused(chain_sets: dict) -> None:
    seen: list[np.ndarray] = []

    def sampler(context: np.ndarray, goals: np.ndarray) -> np.ndarray:
        seen.append(goals.copy())
        return np.zeros((len(context), 8, 2))

    pol = SpacingUnitsPolicy(sampler, 0.25)
    a, b, c = (np.full((2, 2, 3), v, dtype=np.uint8) for v in (1, 2, 3))
    pol.reset(np.stack([a, b]))
    pol.act(np.zeros((2, 4, 2, 2, 3), dtype=np.uint8), np.array([0, 1]))
    pol.set_goals(c[None], np.array([1]))
    pol.act(np.zeros((1, 4, 2, 2, 3), dtype=np.uint8), np.array([1]))
    np.testing.assert_array_equal(seen[0], np.stack([a, b]))
    np.testing.assert_array_equal(seen[1], c[None])

    class NoChain:
        name = "old"
        uses_images = False

        def reset(self, goal_images):
            pass

        def act(self, context, index):
            return np.zeros((len(index), 8, 2))

    with pytest.raises(ConfigError, match="set_goals"):
        run_episode_set(chain_sets["A"], NoChain())


def test_report_states_the_chain_protocol() -> None:
    from reporting.collect import OnlineRecord
    from study.plan import OnlineProtocol

    p = OnlineProtocol()
    protocol = {"engine": p.engine_config().to_dict(), "episodes": p.episode_config().to_dict()}
    text = OnlineRecord([], source=None, protocol=protocol).protocol_text()  # type: ignore[arg-type]
    assert f"routes of {p.leg_min_s:g}-{p.leg_max_s:g} s" in text and "subgoal image" in text and f"every {p.subgoal_spacing_s:g} s" in text
    assert f"within {p.subgoal_radius_m} m of the current one" in text and f"success within {p.success_radius_m:g} m of the goal" in text
    single = {"engine": OnlineConfig().to_dict(), "episodes": EpisodeConfig().to_dict()}
    assert "goal image alone" in OnlineRecord([], source=None, protocol=single).protocol_text()  # type: ignore[arg-type]


@pytest.mark.parametrize("field", ["success_radius_m", "subgoal_radius_m", "step_limit_factor"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_radii_and_the_step_limit_must_be_finite_and_positive(field: str, value: float) -> None:
    # an infinite radius would call every episode a success, nan would slip past a plain > 0 test
    with pytest.raises(ConfigError, match=rf"online eval config: {field} must be a finite number > 0, got {value}"):
        OnlineConfig(**{field: value})


def test_eval_online_waypoint_option_reaches_the_engine_and_its_settings(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from tests.conftest import run_cli

    out = tmp_path / "out"
    done = run_cli(["eval", "online", "--policy", "straight", "--scenes", "A", "--episodes", "1", "--waypoint", "2", "--out", str(out)], tmp_path)
    assert done.returncode == 0, done.stderr
    assert json.loads((out / "online_summary.json").read_text())["config"]["engine"]["target_waypoint"] == 2
    refused = run_cli(["eval", "online", "--policy", "straight", "--waypoint", "8"], tmp_path)
    assert refused.returncode == 2 and "'--waypoint'" in refused.stderr
