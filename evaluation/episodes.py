"""Seeded evaluation episodes per scene: start pose, goal pose, goal image, shortest path.

Episodes are drawn the way :func:`sim.motion.drive_recording` draws the
recordings' legs (a random free start cell of the planner's reachable free
space, a goal among the cells whose grid path length fits the leg duration
range at the platform's speed, a smoothed collision-checked planner path
between them), with three differences:

* **Another random stream.** Recording ``i`` of scene ``s`` draws from
  ``scene_rng(seed, s, 2, i)``; episode ``j`` draws from
  ``scene_rng(seed, s, EPISODE_STREAM, episode_seed, j)``. So the world is
  the recordings' world (same ``seed``), but the start/goal pairs are not
  the training legs, and episode ``j`` is the same whatever the number of
  episodes asked for.
* **Independent episodes.** Each starts at a fresh random free point, not
  where the previous one ended.
* **No weave.** The reference path (what :class:`~evaluation.policy_api.OraclePolicy`
  follows) is the planner's smoothed path without the platform's sway.

Poses: the start heading is the reference path's heading 0.3 m after the
start (recordings turn on the spot toward the path before driving); the
goal heading is the path's heading over its last 0.3 m, and the goal image
is the camera view at the goal pose (the platform's camera yaw offset
applied by :meth:`sim.world.World.render` unless ``EpisodeConfig.yaw_offsets``
is off, as for recordings made with ``SimConfig.yaw_offsets = False``).

Shortest path ``l`` (for SPL): the length of the metric shortest grid path
(Dijkstra without the planner's soft obstacle cost, then string-pulled),
i.e. the geodesic distance for a disc of robot radius + the planner's grid
margin; it is never longer than the reference path. A goal must also be at
least ``min_goal_distance_m`` from the start in a straight line, more than
the default success radius, so standing still can never succeed.

Subgoal chain (NoMaD's deployment with a topological map): with
``subgoal_spacing_s > 0`` the reference path is the recorded route, and an
episode carries the camera views at poses every ``subgoal_spacing_s`` of
driving at the platform's top speed along it (heading: the path's tangent
there), the goal pose being the last. No intermediate subgoal lies closer
than half a spacing to the goal. The engine conditions the policy on the
next subgoal's image and advances the chain as the robot arrives
(:mod:`evaluation.online`). With ``subgoal_spacing_s = 0`` the chain is
the goal alone.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from pipeline.errors import ConfigError
from sim.config import SCENE_STRUCTURES
from sim.layout import build_world, scene_rng
from sim.planner import OccupancyGrid, PlannerConfig, cell_path, geodesic_tree, plan_path, shortcut
from sim.world import World

#: Random stream of evaluation episodes (worlds use 1, recordings' legs 2, their noise 3).
EPISODE_STREAM = 7
#: Arc length (m) over which start and goal headings are measured.
_HEADING_ARC_M = 0.3


@dataclass(frozen=True)
class EpisodeConfig:
    """How an episode set is drawn. Durations in seconds at the platform's top speed.

    ``seed`` is the simulator seed (it fixes the world: use the recordings'
    seed); ``episode_seed`` picks another set of episodes in the same world.
    ``image_width``/``image_height`` size the goal image (and, in the engine,
    the context frames); the recordings' default is 160x120. ``yaw_offsets``
    and ``structure`` build the world as the recordings' simulator did
    (``SimConfig.yaw_offsets``: the platform's camera mounted turned or
    straight; ``SimConfig.scene_structure``); the engine renders every view
    from this same world (:attr:`EpisodeSet.world`).
    """

    episodes_per_scene: int = 10
    seed: int = 0
    episode_seed: int = 0
    leg_min_s: float = 10.0
    leg_max_s: float = 25.0
    min_goal_distance_m: float = 2.0
    #: Subgoal images every this many seconds of driving along the route (0: the goal image only).
    subgoal_spacing_s: float = 0.0
    image_width: int = 160
    image_height: int = 120
    #: The camera mounted with the platform's yaw offset (False: straight), as SimConfig.yaw_offsets.
    yaw_offsets: bool = True
    #: The world's relations, as SimConfig.scene_structure ("hierarchical" | "flat").
    structure: str = "hierarchical"

    def __post_init__(self) -> None:
        problems = []
        if self.episodes_per_scene < 1:
            problems.append(f"episodes_per_scene must be >= 1, got {self.episodes_per_scene}")
        if self.seed < 0 or self.episode_seed < 0:
            problems.append("seed and episode_seed must be >= 0")
        if not 0 < self.leg_min_s < self.leg_max_s < math.inf:
            problems.append(f"leg duration range {self.leg_min_s}..{self.leg_max_s} s is empty or unbounded")
        if not 0 <= self.min_goal_distance_m < math.inf:  # NaN too: it made every goal "too close" and the draw fail
            problems.append(f"min_goal_distance_m must be a finite number >= 0, got {self.min_goal_distance_m}")
        if not 0 <= self.subgoal_spacing_s <= self.leg_max_s:
            problems.append(f"subgoal_spacing_s must be in 0..leg_max_s ({self.leg_max_s}), got {self.subgoal_spacing_s}")
        if not (32 <= self.image_width <= 1024 and 32 <= self.image_height <= 1024):
            problems.append(f"image size {self.image_width}x{self.image_height} outside 32..1024")
        if not isinstance(self.yaw_offsets, bool):
            problems.append(f"yaw_offsets must be true or false, got {self.yaw_offsets!r}")
        if self.structure not in SCENE_STRUCTURES:
            problems.append(f"structure {self.structure!r}: use one of {', '.join(SCENE_STRUCTURES)}")
        if problems:
            raise ConfigError("episode config: " + "; ".join(problems))

    def to_dict(self) -> dict[str, float | int | bool | str]:
        """The settings; the world settings only where they are not the defaults, so stored keys of default worlds keep their value."""
        d = asdict(self)
        for k, default in _WORLD_DEFAULTS.items():
            if d[k] == default:
                del d[k]
        return d

    def world_settings(self) -> dict[str, bool | str]:
        """``build_world`` keywords of this config's world (besides scene, seed and size)."""
        return {"structure": self.structure, "yaw_offsets": self.yaw_offsets}


#: World settings of EpisodeConfig left out of its to_dict when at these values (the worlds before they were settings).
_WORLD_DEFAULTS: dict[str, bool | str] = {"yaw_offsets": True, "structure": "hierarchical"}


@dataclass(eq=False)
class Episode:
    """One start -> goal task. Poses are (x, y, yaw) in metres / radians, world frame."""

    scene: str
    index: int
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    #: Reference path from start to goal, (N, 2), points ~4 cm apart.
    path: np.ndarray
    #: l_i of SPL: metric shortest path length (m).
    shortest_path_m: float
    #: Camera view at the goal pose, (H, W, 3) uint8.
    goal_image: np.ndarray = field(repr=False)
    #: Subgoal poses (S, 3) along the route, the goal last; (1, 3) = the goal alone.
    subgoals: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    #: Camera views at the subgoal poses, (S, H, W, 3) uint8; the last is goal_image.
    subgoal_images: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.subgoals is None:
            self.subgoals = np.array([self.goal], dtype=np.float64)
            self.subgoal_images = self.goal_image[None]
        if len(self.subgoals) != len(self.subgoal_images) or len(self.subgoals) < 1:
            raise ValueError(f"episode {self.scene}/{self.index}: {len(self.subgoals)} subgoal poses, {len(self.subgoal_images)} images")
        if not np.allclose(self.subgoals[-1], self.goal):
            raise ValueError(f"episode {self.scene}/{self.index}: the last subgoal {self.subgoals[-1]} is not the goal {self.goal}")

    @property
    def reference_length_m(self) -> float:
        return float(np.hypot(*np.diff(self.path, axis=0).T).sum())

    @property
    def straight_distance_m(self) -> float:
        return math.hypot(self.goal[0] - self.start[0], self.goal[1] - self.start[1])

    def describe(self) -> dict[str, object]:
        return {
            "scene": self.scene,
            "episode": self.index,
            "start": [round(v, 6) for v in self.start],
            "goal": [round(v, 6) for v in self.goal],
            "shortest_path_m": round(self.shortest_path_m, 6),
            "reference_path_m": round(self.reference_length_m, 6),
            "subgoals": len(self.subgoals),
        }


@dataclass(eq=False)
class EpisodeSet:
    """The episodes of one scene and the world they live in (shared by all of them)."""

    scene: str
    config: EpisodeConfig
    world: World
    grid: OccupancyGrid
    episodes: list[Episode]

    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self):
        return iter(self.episodes)


def view(world: World, x: float, y: float, yaw: float) -> np.ndarray:
    """The camera image at a pose: :meth:`World.render` without the ground-truth pass (same pixels)."""
    return world.renderer.observe(x, y, yaw, with_visible=False).image


def _heading(path: np.ndarray, at_end: bool) -> float:
    seg = np.hypot(*np.diff(path, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if at_end:
        j = int(np.searchsorted(arc, arc[-1] - _HEADING_ARC_M, side="right")) - 1
        a, b = path[max(0, min(j, len(path) - 2))], path[-1]
    else:
        j = int(np.searchsorted(arc, _HEADING_ARC_M))
        a, b = path[0], path[max(1, min(j, len(path) - 1))]
    return math.atan2(float(b[1] - a[1]), float(b[0] - a[0]))


def subgoal_arcs(length_m: float, spacing_m: float) -> np.ndarray:
    """Arc lengths of the subgoals on a route of ``length_m``: every ``spacing_m``, none within half a spacing of the end, then the end."""
    if spacing_m <= 0:
        return np.array([length_m])
    inner = np.arange(1, int(math.floor(length_m / spacing_m)) + 1) * spacing_m
    inner = inner[inner <= length_m - 0.5 * spacing_m]
    return np.concatenate([inner, [length_m]])


def route_poses(path: np.ndarray, arcs: np.ndarray) -> np.ndarray:
    """Poses (len(arcs), 3) on ``path`` at arc lengths ``arcs``: position interpolated, heading the local tangent."""
    seg = np.hypot(*np.diff(path, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    x, y = np.interp(arcs, arc, path[:, 0]), np.interp(arcs, arc, path[:, 1])
    # tangent over +-half the heading arc, clamped to the path
    a0 = np.clip(arcs - 0.5 * _HEADING_ARC_M, 0.0, arc[-1])
    a1 = np.clip(arcs + 0.5 * _HEADING_ARC_M, 0.0, arc[-1])
    dx = np.interp(a1, arc, path[:, 0]) - np.interp(a0, arc, path[:, 0])
    dy = np.interp(a1, arc, path[:, 1]) - np.interp(a0, arc, path[:, 1])
    return np.stack([x, y, np.arctan2(dy, dx)], axis=1)


def _metric_grid(grid: OccupancyGrid) -> OccupancyGrid:
    """The same grid searched without the soft obstacle cost (plain metric Dijkstra)."""
    g = copy.copy(grid)
    g.cfg = replace(grid.cfg, soft_cost=0.0)
    return g


def shortest_path_length(grid: OccupancyGrid, start: tuple[float, float], goal: tuple[float, float]) -> float:
    """Metric shortest path length (m) between two free points, string-pulled on the grid."""
    mg = _metric_grid(grid)
    s, g = mg.cell_of(*start), mg.cell_of(*goal)
    _cost, _length, parent = geodesic_tree(mg, s, max_cost=math.inf)
    goal_flat = g[0] * mg.nx + g[1]
    cells = cell_path(parent, goal_flat)
    if cells[0] != s[0] * mg.nx + s[1]:
        raise ValueError(f"goal {goal} is not reachable from {start}")
    pts = mg.centres(np.array(cells))
    pts[0], pts[-1] = start, goal
    poly = shortcut(mg, pts)
    return float(np.hypot(*np.diff(poly, axis=0).T).sum())


def make_episode(
    world: World, grid: OccupancyGrid, scene: str, index: int, start_xy: tuple[float, float], goal_xy: tuple[float, float],
    start_yaw: float | None = None, subgoal_spacing_s: float = 0.0,
) -> Episode | None:
    """An episode between two given free points (None if no collision-free path is found).

    ``start_yaw`` defaults to the path heading at the start. Used by
    :func:`make_episodes` and by tests that need a hand-placed episode.
    """
    s_cell, g_cell = grid.cell_of(*start_xy), grid.cell_of(*goal_xy)
    _cost, _length, parent = geodesic_tree(grid, s_cell, max_cost=math.inf)
    goal_flat = g_cell[0] * grid.nx + g_cell[1]
    if parent[goal_flat] < 0 and goal_flat != s_cell[0] * grid.nx + s_cell[1]:
        return None
    return _episode_from_tree(world, grid, scene, index, start_xy, parent, goal_flat, goal_xy, start_yaw, subgoal_spacing_s)


def _episode_from_tree(
    world: World, grid: OccupancyGrid, scene: str, index: int, start_xy: tuple[float, float],
    parent: np.ndarray, goal_flat: int, goal_xy: tuple[float, float] | None = None, start_yaw: float | None = None,
    subgoal_spacing_s: float = 0.0,
) -> Episode | None:
    pl = world.theme.platform
    planned = plan_path(grid, parent, goal_flat, pl.smoothing_m, 0.0, start_xy=start_xy)
    if planned is None:
        return None
    path = planned.xy
    if goal_xy is not None:
        path = path.copy()
        if not world.is_free(*goal_xy):
            return None
        path[-1] = goal_xy
    gx, gy = float(path[-1, 0]), float(path[-1, 1])
    yaw0 = _heading(path, at_end=False) if start_yaw is None else float(start_yaw)
    yaw1 = _heading(path, at_end=True)
    ref = float(np.hypot(*np.diff(path, axis=0).T).sum())
    try:
        l_min = min(ref, shortest_path_length(grid, (float(path[0, 0]), float(path[0, 1])), (gx, gy)))
    except ValueError:
        return None
    goal_image = view(world, gx, gy, yaw1)
    poses = route_poses(path, subgoal_arcs(ref, subgoal_spacing_s * pl.speed_mps))
    poses[-1] = (gx, gy, yaw1)
    images = np.stack([view(world, *p) for p in poses[:-1]] + [goal_image])
    return Episode(
        scene=scene,
        index=index,
        start=(float(path[0, 0]), float(path[0, 1]), yaw0),
        goal=(gx, gy, yaw1),
        path=path,
        shortest_path_m=l_min,
        goal_image=goal_image,
        subgoals=poses,
        subgoal_images=images,
    )


def _draw_episode(world: World, grid: OccupancyGrid, scene: str, index: int, cfg: EpisodeConfig) -> Episode:
    pl = world.theme.platform
    rng = scene_rng(cfg.seed, scene, EPISODE_STREAM, cfg.episode_seed, index)
    # the grid-length range drive_recording aims at for legs of leg_min_s..leg_max_s
    lo_m = pl.speed_mps * (cfg.leg_min_s + 0.6)
    hi_m = max(pl.speed_mps * (cfg.leg_max_s - 5.0), lo_m + pl.speed_mps * 2.0)
    for _attempt in range(20):
        x, y = grid.random_free_point(rng)
        cost, length, parent = geodesic_tree(grid, grid.cell_of(x, y), max_cost=hi_m * 1.3)
        reached = np.isfinite(cost) & (parent >= 0)
        centres = grid.centres(np.arange(grid.nx * grid.ny))
        far = np.hypot(centres[:, 0] - x, centres[:, 1] - y) >= cfg.min_goal_distance_m
        cands = np.flatnonzero(reached & far & (length >= lo_m) & (length <= hi_m))
        if cands.size == 0:  # world too small for the range: the farthest reachable cells
            ok = np.flatnonzero(reached & far)
            if ok.size == 0:
                continue
            cands = ok[np.argsort(length[ok])[-max(1, ok.size // 20):]]
        for _try in range(12):
            goal = int(cands[int(rng.integers(cands.size))])
            ep = _episode_from_tree(world, grid, scene, index, (x, y), parent, goal, subgoal_spacing_s=cfg.subgoal_spacing_s)
            if ep is not None:
                return ep
    raise RuntimeError(f"scene {scene}: could not draw evaluation episode {index} (seed {cfg.seed})")


def check_world(world: World, scene: str, cfg: EpisodeConfig) -> None:
    """A ConfigError unless ``world`` is the one ``make_episodes`` would build for ``scene`` under ``cfg``."""
    from sim.themes import platform_of

    want = platform_of(scene, cfg.yaw_offsets).camera_yaw_offset_deg
    have = {"scene": world.scene, "seed": world.seed, "structure": world.structure, "camera_yaw_offset_deg": world.camera.yaw_offset_deg}
    need = {"scene": scene, "seed": cfg.seed, "structure": cfg.structure, "camera_yaw_offset_deg": want}
    if have != need:
        raise ConfigError(f"a world with {have} passed for episodes that need {need}: build it from the episode config or pass none")


def make_episodes(scene: str, config: EpisodeConfig | None = None, world: World | None = None) -> EpisodeSet:
    """The seeded episode set of ``scene`` (episodes 0..episodes_per_scene-1).

    The world is built from ``config``: scene, seed, image size, camera yaw
    offsets and structure. ``world`` may be passed to reuse one already built
    with those settings.
    """
    cfg = config or EpisodeConfig()
    if world is None:
        world = build_world(scene, cfg.seed, cfg.image_width, cfg.image_height, **cfg.world_settings())
    else:
        check_world(world, scene, cfg)
    grid = OccupancyGrid(world, world.robot_radius, PlannerConfig())
    episodes = [_draw_episode(world, grid, scene, j, cfg) for j in range(cfg.episodes_per_scene)]
    return EpisodeSet(scene=scene, config=cfg, world=world, grid=grid, episodes=episodes)
