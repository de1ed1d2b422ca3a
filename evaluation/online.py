"""Closed-loop (online) evaluation: a policy drives the simulated robot to goal images.

The Table II analog of the paper (online SR, SPL, collisions per metre), in
the built-in simulator instead of Habitat.

Episode loop: the episodes of all evaluated scenes (or ``batch_size`` of
them at a time, in scene order, then episode order) run in lockstep in one
batch. Each slot lives in its own scene's :class:`~sim.world.World` (its
views, obstacles, platform limits and step limit), and each policy object
is called once per control step for all running slots it steers: a learned
policy that serves every scene (``begin_scenes``,
:mod:`evaluation.policy_api`) makes one model forward per control step for
the whole batch, because a small network's cost is per call, not per robot;
a scripted policy steers one scene's slots. Per control step:

1. **Observe.** The context is the camera image at the robot's pose at the
   last 4 control steps, oldest first (padded with the first frame at the
   start); the goal image is the view at the pose of the episode's current
   subgoal (:mod:`evaluation.episodes`; without a subgoal chain, the goal).
2. **Act.** The policy returns waypoints in metres in the robot frame
   (:mod:`evaluation.policy_api`). The controller takes waypoint
   ``target_waypoint`` (default 1, the 2nd, nominally 0.5 s ahead).
3. **Control.** A unicycle with the scene platform's top speed and yaw rate
   limit. If the target lies more than ``turn_in_place_deg`` off the heading
   the robot turns on the spot toward it; otherwise it follows the circular
   arc through the target (pure pursuit, curvature ``2 y / d^2``) at the
   speed that reaches it in its nominal time (``(k + 1) / rate``), capped
   by the top speed, slowed so the yaw rate stays within the limit. A target
   closer than 1 mm means stand still. Commands are held for one control
   period (1 / 4 Hz, the recording rate); there is no acceleration limit.
4. **Integrate** with substeps of at most ``max_substep_m`` of travel. A
   substep whose end pose would overlap an obstacle (the robot is a disc of
   the platform's radius; :meth:`sim.world.World.is_free_many`) is
   **blocked**: the robot stays where it is for the rest of that control
   step (it still turns; turning a disc cannot collide) and the step counts
   as **one collision event**. No sliding along the obstacle, unless
   ``slide_on_collision`` (off by default; Habitat's navmesh slides): a
   blocked substep then keeps whichever of its two axis components is free,
   the longer one where both are, and the robot goes on; each control step
   with a blocked substep still counts one collision. The path length ``p``
   is the distance actually driven.
5. **Terminate.** After each control step the episode ends with success
   when the robot is within ``success_radius_m`` (default 1.0 m, Habitat's
   ImageNav success distance) of the goal position (there is no stop action;
   arrival is checked by the environment), or as a failure after
   ``max(min_step_limit, ceil(step_limit_factor * l / speed * rate))``
   control steps: three times the time the shortest path takes at top speed.
6. **Advance the chain.** A running episode whose robot is within
   ``subgoal_radius_m`` of its current subgoal's position moves on to the
   next subgoal; within the radius of a later one, past that one (it cut a
   corner; also checked at the start), and the policy gets the new image through
   ``set_goals`` before its next ``act``: NoMaD's deployment on a
   topological map of a recorded route, with arrival at a node judged from
   the true pose instead of the distance head. The goal itself is never
   passed this way; reaching it is step 5's success.

Rows count the chain's ``subgoals`` (the goal included) and the
``subgoals_reached`` (the goal counts when the episode succeeded).

Metrics per :mod:`evaluation.metrics`. Results are one row per episode
(:data:`EPISODE_COLUMNS`) plus aggregates by method and by (method, scene);
:meth:`OnlineResults.write` stores ``online_episodes.parquet`` and
``online_summary.json``.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.episodes import Episode, EpisodeConfig, EpisodeSet, make_episodes, view
from evaluation.metrics import aggregate, episode_spl
from evaluation.online_files import EPISODES_DIGEST_KEY, EPISODES_FILE, SUMMARY_FILE
from evaluation.policy_api import OnlinePolicy, PrivilegedPolicy, check_waypoints, uses_images, wrap_angle
from pipeline.errors import ConfigError
from sim.themes import SAMPLE_RATE_HZ
from sim.world import World

#: Columns of the per-episode results table, in order.
EPISODE_COLUMNS: tuple[str, ...] = (
    "method",
    "scene",
    "episode",
    "success",
    "spl",
    "path_length",
    "shortest_path",
    "collisions",
    "steps",
    "max_steps",
    "final_distance",
    "start_distance",
    "subgoals",
    "subgoals_reached",
)

#: Bump when the same inputs would now give different numbers.
ENGINE_VERSION = "3"


#: Upper bound of ``OnlineConfig.goal_guidance``. Classifier-free guidance is used with weights of a few units;
#: far above, every DDPM step's noise estimate is the amplified difference of the two modes, the clipped sample
#: saturates at the action bounds and the waypoints stop depending on the weight (on a tiny test run 1e6, 1e30
#: and 1e39 gave the same waypoints, and drove episodes), so the episodes measure the clipping, not the policy.
MAX_GOAL_GUIDANCE = 100.0


@dataclass(frozen=True)
class OnlineConfig:
    """Engine settings; see the module docstring for what each does. Metres, seconds, degrees."""

    success_radius_m: float = 1.0
    #: Advance to the next subgoal image when this close to the current subgoal's position.
    subgoal_radius_m: float = 0.5
    step_limit_factor: float = 3.0
    min_step_limit: int = 20
    control_rate_hz: float = SAMPLE_RATE_HZ
    target_waypoint: int = 1
    turn_in_place_deg: float = 60.0
    max_substep_m: float = 0.05
    #: frames a policy sees (oldest first, the current one last); a learned run's evaluation sets its policy's own
    context_frames: int = 4
    #: Episodes (of all scenes) run in lockstep per batch (0: all of them in one batch).
    batch_size: int = 0
    #: Keep every episode's (steps + 1, 3) pose sequence in OnlineResults.trajectories.
    record_trajectories: bool = False
    #: A blocked substep keeps its free axis component instead of stopping the robot (step 4).
    slide_on_collision: bool = False
    #: How a learned policy weighs its goal image: 1 as NoMaD deploys, 0 the goal masked (NoMaD's
    #: exploration mode), other values classifier-free guidance (policies.nomad.diffusion.NomadDiffusion.sample_groups).
    goal_guidance: float = 1.0

    def __post_init__(self) -> None:
        problems = []
        if not 0 < self.success_radius_m < math.inf:
            problems.append(f"success_radius_m must be a finite number > 0, got {self.success_radius_m}")
        if not 0 < self.subgoal_radius_m < math.inf:
            problems.append(f"subgoal_radius_m must be a finite number > 0, got {self.subgoal_radius_m}")
        if not 0 < self.step_limit_factor < math.inf:
            problems.append(f"step_limit_factor must be a finite number > 0, got {self.step_limit_factor}")
        if self.min_step_limit < 1:
            problems.append("min_step_limit must be >= 1")
        if not 0.5 <= self.control_rate_hz <= 60:
            problems.append(f"control_rate_hz {self.control_rate_hz} outside 0.5..60")
        if not 0 <= self.target_waypoint < 8:
            problems.append(f"target_waypoint {self.target_waypoint} outside 0..7")
        if not 0 < self.turn_in_place_deg <= 180:
            problems.append(f"turn_in_place_deg {self.turn_in_place_deg} outside (0, 180]")
        if not 0 < self.max_substep_m < math.inf:
            problems.append("max_substep_m must be a finite number > 0")
        if self.context_frames < 1:
            problems.append("context_frames must be >= 1")
        if self.batch_size < 0:
            problems.append("batch_size must be >= 0")
        w = self.goal_guidance
        if isinstance(w, bool) or not isinstance(w, (int, float)):
            # a string ended in a TypeError from the comparison below
            problems.append(f"goal_guidance must be a number, got {w!r}")
        elif not 0 <= w <= MAX_GOAL_GUIDANCE:  # also NaN, which fails every comparison
            problems.append(f"goal_guidance must lie in 0..{MAX_GOAL_GUIDANCE:g} (1: as NoMaD deploys, 0: the goal masked), got {w}")
        else:
            # an int 2 would enter the results' key as 2, not 2.0: the same setting under a second key
            object.__setattr__(self, "goal_guidance", float(w))
        if problems:
            raise ConfigError("online eval config: " + "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("record_trajectories")
        d.pop("batch_size")  # does not change results
        if not d["slide_on_collision"]:
            d.pop("slide_on_collision")  # results from before the option keep their settings (and cache) unchanged
        if d["goal_guidance"] == 1.0:
            d.pop("goal_guidance")  # likewise
        return d


def step_limit(shortest_m: float, speed_mps: float, cfg: OnlineConfig) -> int:
    """Control steps an episode may take before it fails."""
    return max(cfg.min_step_limit, int(math.ceil(cfg.step_limit_factor * shortest_m / speed_mps * cfg.control_rate_hz)))


def unicycle_command(
    target: np.ndarray, t_ahead: float, speed: float, max_yaw_rate: float, turn_in_place_rad: float, period: float
) -> tuple[np.ndarray, np.ndarray]:
    """(v, w) per robot for targets (n, 2) in the robot frame; see the module docstring."""
    tx, ty = target[:, 0], target[:, 1]
    d = np.hypot(tx, ty)
    alpha = np.arctan2(ty, tx)
    v = np.zeros(len(target))
    w = np.zeros(len(target))
    moving = d > 1e-3
    turn = moving & (np.abs(alpha) > turn_in_place_rad)
    w[turn] = np.clip(alpha[turn] / period, -max_yaw_rate, max_yaw_rate)
    pp = moving & ~turn
    if pp.any():
        a, dd, yy = alpha[pp], d[pp], ty[pp]
        sin_a = np.sin(a)
        arc = np.where(np.abs(a) > 1e-6, dd * a / np.where(np.abs(sin_a) > 1e-12, sin_a, 1.0), dd)
        kappa = 2.0 * yy / (dd * dd)
        vv = np.minimum(speed, arc / t_ahead)
        ww = vv * kappa
        over = np.abs(ww) > max_yaw_rate
        vv = np.where(over, max_yaw_rate / np.maximum(np.abs(kappa), 1e-12), vv)
        ww = np.where(over, np.sign(kappa) * max_yaw_rate, ww)
        v[pp], w[pp] = vv, ww
    return v, w


@dataclass
class OnlineResults:
    """Per-episode rows, their aggregates, and how long the evaluation took."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    episodes: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0
    env_steps: int = 0
    #: (method, scene, episode) -> (steps + 1, 3) poses, when record_trajectories is on.
    trajectories: dict[tuple[str, str, int], np.ndarray] = field(default_factory=dict)

    def extend(self, other: OnlineResults) -> None:
        self.rows += other.rows
        seen = {(e["scene"], e["episode"]) for e in self.episodes}
        self.episodes += [e for e in other.episodes if (e["scene"], e["episode"]) not in seen]
        self.config = self.config or other.config
        self.seconds += other.seconds
        self.env_steps += other.env_steps
        self.trajectories.update(other.trajectories)

    def table(self) -> list[dict[str, Any]]:
        """The Table II analog: one row per method (SR %, SPL %, collisions/m)."""
        return aggregate(self.rows, by=("method",))

    def per_scene(self) -> list[dict[str, Any]]:
        return aggregate(self.rows, by=("method", "scene"))

    @property
    def episodes_per_second(self) -> float:
        return len(self.rows) / self.seconds if self.seconds > 0 else float("nan")

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / self.seconds if self.seconds > 0 else float("nan")

    def summary(self) -> dict[str, Any]:
        return {
            "engine_version": ENGINE_VERSION,
            "config": self.config,
            "table": self.table(),
            "per_scene": self.per_scene(),
            "episodes": self.episodes,
            "timing": {"seconds": self.seconds, "episodes": len(self.rows), "env_steps": self.env_steps},
        }

    def arrow_table(self):  # -> pyarrow.Table
        import pyarrow as pa

        schema = pa.schema(
            [
                ("method", pa.string()),
                ("scene", pa.string()),
                ("episode", pa.int32()),
                ("success", pa.bool_()),
                ("spl", pa.float64()),
                ("path_length", pa.float64()),
                ("shortest_path", pa.float64()),
                ("collisions", pa.int32()),
                ("steps", pa.int32()),
                ("max_steps", pa.int32()),
                ("final_distance", pa.float64()),
                ("start_distance", pa.float64()),
                ("subgoals", pa.int32()),
                ("subgoals_reached", pa.int32()),
            ],
            metadata={"hyperdcm.online": json.dumps({"engine_version": ENGINE_VERSION, "config": self.config}, sort_keys=True)},
        )
        cols = {c: [r[c] for r in self.rows] for c in EPISODE_COLUMNS}
        return pa.table(cols, schema=schema)

    def write(self, out_dir: Path) -> dict[str, Path]:
        """Write ``online_episodes.parquet`` and ``online_summary.json`` (atomically) into ``out_dir``.

        Temporaries that a killed writer on this host left there are removed first.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        from pipeline.temporaries import remove_dead_writers_temporaries, write_atomic

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        remove_dead_writers_temporaries(out_dir)
        pq_path, js_path = out_dir / EPISODES_FILE, out_dir / SUMMARY_FILE
        sink = pa.BufferOutputStream()
        pq.write_table(self.arrow_table(), sink, compression="zstd")
        data = sink.getvalue().to_pybytes()
        # the digest of the episodes file beside it: a parquet edited by hand keeps its schema's settings stamp
        # (pyarrow writes a read table's metadata back), so only its bytes tell that it is not what was computed
        summary = json.dumps({**self.summary(), EPISODES_DIGEST_KEY: hashlib.sha256(data).hexdigest()}, indent=2, sort_keys=False)
        # the old summary goes first: stopped before the new one lands, the folder holds no
        # summary rather than one that describes other episodes than the parquet's
        js_path.unlink(missing_ok=True)
        write_atomic(pq_path, lambda f: f.write(data))
        write_atomic(js_path, lambda f: f.write(summary.encode("utf-8")))
        return {"parquet": pq_path, "summary": js_path}

    @classmethod
    def read(cls, out_dir: Path) -> OnlineResults | None:
        """What :meth:`write` stored in ``out_dir`` (trajectories are not stored); None if absent or unreadable.

        Lets a caller reuse finished results instead of driving the episodes again.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        out_dir = Path(out_dir)
        pq_path, js_path = out_dir / EPISODES_FILE, out_dir / SUMMARY_FILE
        try:
            summary = json.loads(js_path.read_text())
            data = pq_path.read_bytes()  # read once: the bytes hashed are the bytes parsed
        except (OSError, ValueError):
            return None
        if not isinstance(summary, dict) or summary.get("engine_version") != ENGINE_VERSION:
            return None
        # Rows edited by hand (a success flipped, a step count changed) keep the parquet's settings stamp and
        # would pass every check below, shown as measured; the digest written beside them tells. Checked
        # before parsing, so damaged bytes never reach pyarrow. A summary written before the digest was
        # kept has none and is judged by the checks below alone, as it was: stored studies' closed-loop
        # results stay reusable rather than being driven again.
        digest = summary.get(EPISODES_DIGEST_KEY)
        if digest is not None and digest != hashlib.sha256(data).hexdigest():
            return None
        try:
            table = pq.read_table(pa.BufferReader(data))
            rows = table.to_pylist()
            stamp = json.loads((table.schema.metadata or {}).get(b"hyperdcm.online", b"null"))
        except (pa.ArrowException, ValueError):
            return None
        config, episodes, timing = summary.get("config"), summary.get("episodes", []), summary.get("timing")
        if not (isinstance(config, dict) and isinstance(episodes, list) and isinstance(timing, dict)):
            return None
        # The two files are replaced one after the other: a writer stopped between them leaves
        # one evaluation's episodes beside another's settings. The parquet carries its own
        # settings, so such a pair (or one put together by hand) is recomputed, never reused.
        if not isinstance(stamp, dict) or stamp.get("config") != config or timing.get("episodes") != len(rows):
            return None
        if not rows or any(set(r) != set(EPISODE_COLUMNS) or not _row_is_sound(r) for r in rows):
            return None
        try:
            seconds, env_steps = float(timing.get("seconds", 0.0)), int(timing.get("env_steps", 0))
        except (TypeError, ValueError):
            return None
        return cls(rows=rows, config=config, episodes=episodes, seconds=seconds, env_steps=env_steps)


#: Columns of an episode row that the engine always fills with a finite number.
_FINITE_COLUMNS: tuple[str, ...] = ("spl", "path_length", "shortest_path", "final_distance", "start_distance")


def _row_is_sound(row: Mapping[str, Any]) -> bool:
    """Whether a stored episode row could have come from the engine (no nulls, no NaN, l > 0)."""
    if any(row[c] is None for c in EPISODE_COLUMNS):
        return False
    if not all(math.isfinite(float(row[c])) for c in _FINITE_COLUMNS):
        return False
    return float(row["shortest_path"]) > 0 and float(row["path_length"]) >= 0 and int(row["collisions"]) >= 0


@dataclass(frozen=True)
class _Motion:
    """The controller's constants for one platform (see the module docstring, steps 3 and 4)."""

    speed: float
    max_yaw_rate: float
    period: float
    substeps: int
    target_waypoint: int
    turn_rad: float
    slide: bool = False

    @classmethod
    def of(cls, world: World, cfg: OnlineConfig) -> _Motion:
        pl = world.theme.platform
        period = 1.0 / cfg.control_rate_hz
        substeps = max(1, int(math.ceil(pl.speed_mps * period / cfg.max_substep_m)))
        return cls(pl.speed_mps, pl.max_yaw_rate_rps, period, substeps, cfg.target_waypoint, math.radians(cfg.turn_in_place_deg), cfg.slide_on_collision)

    @property
    def t_ahead(self) -> float:
        return (self.target_waypoint + 1) * self.period


@dataclass
class _Scene:
    """One scene's share of a batch, slots ``start:stop``: its world, controller constants, policy and context frames."""

    world: World
    motion: _Motion
    policy: OnlinePolicy
    start: int
    stop: int
    #: (stop - start, context_frames, H, W, 3) context of its slots, when its policy takes images
    frames: np.ndarray | None = None

    def rows(self, index: np.ndarray) -> np.ndarray:
        """The slots of ``index`` that are this scene's (order kept)."""
        return index[(index >= self.start) & (index < self.stop)]


@dataclass
class _PolicySlots:
    """The slots one policy object steers, possibly in several scenes; its ``index`` i is batch slot ``slots[i]``."""

    policy: OnlinePolicy
    scenes: list[_Scene]

    @property
    def slots(self) -> np.ndarray:
        return np.concatenate([np.arange(sc.start, sc.stop) for sc in self.scenes])

    def rows(self, index: np.ndarray) -> np.ndarray:
        """The slots of ``index`` (ascending) that this policy steers."""
        return np.concatenate([sc.rows(index) for sc in self.scenes])

    def local(self, rows: np.ndarray) -> np.ndarray:
        """The policy's own indices of the batch slots ``rows``."""
        return np.searchsorted(self.slots, rows)


@dataclass
class _Batch:
    """Per-slot state of episodes driven in lockstep (slots of one scene are contiguous)."""

    episodes: Sequence[Episode]
    pose: np.ndarray  # (B, 3)
    goal: np.ndarray  # (B, 2)
    shortest: np.ndarray
    start_dist: np.ndarray
    max_steps: np.ndarray
    #: index of the subgoal each slot is conditioned on (the last one is the goal)
    subgoal: np.ndarray
    steps: np.ndarray
    path: np.ndarray
    coll: np.ndarray
    success: np.ndarray
    active: np.ndarray
    scenes: list[_Scene] = field(default_factory=list)
    policies: list[_PolicySlots] = field(default_factory=list)
    traj: list[list[np.ndarray]] = field(default_factory=list)
    env_steps: int = 0

    def goal_images(self, index: np.ndarray) -> np.ndarray:
        return np.stack([self.episodes[i].subgoal_images[self.subgoal[i]] for i in index])


#: One scene's part of a batch: its world, the episodes (slots, in order) and the policy steering them.
ScenePart = tuple[World, Sequence[Episode], OnlinePolicy]


def _start_batch(scenes: Sequence[tuple[World, Sequence[Episode]]], cfg: OnlineConfig) -> _Batch:
    """The initial state of the episodes of ``scenes`` (slots in that order); a start inside the success radius is a ConfigError."""
    episodes = [ep for _world, eps in scenes for ep in eps]
    B = len(episodes)
    pose = np.array([ep.start for ep in episodes], dtype=np.float64).reshape(B, 3)
    goal = np.array([ep.goal[:2] for ep in episodes], dtype=np.float64).reshape(B, 2)
    shortest = np.array([ep.shortest_path_m for ep in episodes])
    start_dist = np.hypot(goal[:, 0] - pose[:, 0], goal[:, 1] - pose[:, 1])
    for ep, d in zip(episodes, start_dist):
        if d <= cfg.success_radius_m:
            raise ConfigError(
                f"scene {ep.scene} episode {ep.index} starts {d:.2f} m from its goal, inside the success radius "
                f"{cfg.success_radius_m} m: lower the radius or raise the episodes' min_goal_distance_m"
            )
    # each scene's own platform sets its episodes' step limits
    limits = [step_limit(ep.shortest_path_m, world.theme.platform.speed_mps, cfg) for world, eps in scenes for ep in eps]
    batch = _Batch(
        episodes=episodes,
        pose=pose,
        goal=goal,
        shortest=shortest,
        start_dist=start_dist,
        max_steps=np.array(limits, dtype=np.int64).reshape(B),
        subgoal=np.zeros(B, dtype=np.int64),
        steps=np.zeros(B, dtype=np.int64),
        path=np.zeros(B),
        coll=np.zeros(B, dtype=np.int64),
        success=np.zeros(B, dtype=bool),
        active=np.ones(B, dtype=bool),
        traj=[[pose[i].copy()] for i in range(B)] if cfg.record_trajectories else [],
    )
    advance_subgoals(batch, np.arange(B), cfg.subgoal_radius_m)  # a start may already be at its first subgoal
    return batch


def _policy_name(policy: OnlinePolicy) -> str:
    return getattr(policy, "name", type(policy).__name__)


def _assign(batch: _Batch, parts: Sequence[ScenePart], cfg: OnlineConfig) -> None:
    """Lay the scenes out on the batch's slots and group them by policy object; check a shared policy can serve them."""
    start = 0
    for world, episodes, policy in parts:
        batch.scenes.append(_Scene(world, _Motion.of(world, cfg), policy, start, start + len(episodes)))
        start += len(episodes)
    groups: dict[int, _PolicySlots] = {}
    for sc in batch.scenes:
        groups.setdefault(id(sc.policy), _PolicySlots(sc.policy, [])).scenes.append(sc)
    batch.policies = list(groups.values())
    for g in batch.policies:
        if len(g.scenes) == 1:
            continue
        name = _policy_name(g.policy)
        if isinstance(g.policy, PrivilegedPolicy) or not callable(getattr(g.policy, "begin_scenes", None)):
            raise ConfigError(
                f"policy {name!r} is given the episodes of several scenes but has no begin_scenes(scenes) to tell them "
                "apart (a scripted policy sees one world): give each scene its own policy object"
            )
        sizes = {(sc.world.camera.width, sc.world.camera.height) for sc in g.scenes}
        if uses_images(g.policy) and len(sizes) > 1:
            raise ConfigError(
                f"policy {name!r} serves scenes with different camera sizes {sorted(sizes)}; its context must be one array: "
                "give the scenes of each camera size their own policy object"
            )


def _start_policies(batch: _Batch, cfg: OnlineConfig) -> None:
    """Reset each policy on its slots' current subgoal images, tell it their scenes or ground truth, render the first context."""
    for g in batch.policies:
        policy, slots = g.policy, g.slots
        episodes = [batch.episodes[i] for i in slots]
        if any(len(ep.subgoals) > 1 for ep in episodes) and not callable(getattr(policy, "set_goals", None)):
            raise ConfigError(
                f"policy {_policy_name(policy)!r} has no set_goals(goal_images, index), which the subgoal chain needs to hand it the next "
                "subgoal image: implement it (evaluation.policy_api) or draw episodes with subgoal_spacing_s = 0"
            )
        policy.reset(batch.goal_images(slots))
        if isinstance(policy, PrivilegedPolicy):
            policy.begin(g.scenes[0].world, episodes)  # _assign allows a privileged policy one scene only
        if callable(getattr(policy, "begin_scenes", None)):
            policy.begin_scenes([ep.scene for ep in episodes])  # type: ignore[attr-defined]
        if not uses_images(policy):
            continue
        for sc in g.scenes:
            H, W = sc.world.camera.height, sc.world.camera.width
            sc.frames = np.empty((sc.stop - sc.start, cfg.context_frames, H, W, 3), dtype=np.uint8)
            for i in range(sc.start, sc.stop):
                sc.frames[i - sc.start, :] = view(sc.world, *batch.pose[i])[None]


def _drive(world: World, motion: _Motion, pose: np.ndarray, v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate one control step from ``pose`` (n, 3): (new poses, collided, metres driven); see step 4."""
    x, y, yaw = pose[:, 0].copy(), pose[:, 1].copy(), pose[:, 2].copy()
    n = len(pose)
    blocked = np.zeros(n, dtype=bool)  # stopped for the rest of the control step
    collided = np.zeros(n, dtype=bool)  # a substep hit an obstacle (blocked, or slid along it)
    driven = np.zeros(n)
    dt = motion.period / motion.substeps
    for _ in range(motion.substeps):
        mid = yaw + 0.5 * w * dt
        nx, ny = x + v * np.cos(mid) * dt, y + v * np.sin(mid) * dt
        mv = ~blocked & (v > 0)
        if mv.any():
            free = world.is_free_many(nx[mv], ny[mv])
            ok = mv.copy()
            ok[mv] = free
            hit = mv.copy()
            hit[mv] = ~free
            collided |= hit
            if motion.slide and hit.any():
                slides = _slide(world, x, y, nx, ny, hit)  # nx, ny of the rows that slide become their free component
                ok |= slides
                hit &= ~slides
            driven[ok] += np.hypot(nx[ok] - x[ok], ny[ok] - y[ok])
            x[ok], y[ok] = nx[ok], ny[ok]
            blocked |= hit
        yaw = yaw + w * dt
    return np.stack([x, y, wrap_angle(yaw)], axis=1), collided, driven


def _slide(world: World, x: np.ndarray, y: np.ndarray, nx: np.ndarray, ny: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """For the ``hit`` rows, write into ``nx``, ``ny`` the free axis component of the move (the longer one if both are free).

    Returns the rows that slide; a row with neither component free stays blocked (``nx``, ``ny`` untouched).
    """
    rows = np.flatnonzero(hit)
    dx, dy = nx[rows] - x[rows], ny[rows] - y[rows]
    x_free = world.is_free_many(nx[rows], y[rows])
    y_free = world.is_free_many(x[rows], ny[rows])
    take_x = x_free & (~y_free | (np.abs(dx) >= np.abs(dy)))
    take_y = y_free & ~take_x
    ny[rows[take_x]] = y[rows[take_x]]
    nx[rows[take_y]] = x[rows[take_y]]
    slides = np.zeros(len(hit), dtype=bool)
    slides[rows[take_x | take_y]] = True
    return slides


def advance_subgoals(batch: _Batch, index: np.ndarray, radius_m: float) -> np.ndarray:
    """Move the slots ``index`` on past the farthest subgoal ahead (the current one included) within ``radius_m``.

    A robot at its current subgoal gets the next one; one that cut past a
    subgoal and is at a later one skips ahead (a topological map localises
    to the node it is at). Returns the slots whose subgoal changed. The
    goal (the chain's last subgoal) is never passed: arriving there is
    success, judged with the success radius.
    """
    changed = []
    for i in index:
        chain = batch.episodes[i].subgoals
        j = int(batch.subgoal[i])
        ahead = chain[j:-1]
        near = np.flatnonzero(np.hypot(ahead[:, 0] - batch.pose[i, 0], ahead[:, 1] - batch.pose[i, 1]) <= radius_m)
        if near.size:
            batch.subgoal[i] = j + int(near[-1]) + 1
            changed.append(i)
    return np.array(changed, dtype=np.int64)


def _context(g: _PolicySlots, rows: np.ndarray) -> np.ndarray | None:
    """The context frames of the slots ``rows`` (all steered by ``g``), or None for a policy without images."""
    parts = [sc.frames[sc.rows(rows) - sc.start] for sc in g.scenes if sc.frames is not None]
    return np.concatenate(parts) if parts else None


def _targets(batch: _Batch, idx: np.ndarray, k: int) -> np.ndarray:
    """Waypoint ``k`` (robot frame, metres) of every running slot ``idx``: one ``act`` per policy object."""
    target = np.zeros((len(batch.episodes), 2))
    for g in batch.policies:
        rows = g.rows(idx)
        if rows.size == 0:
            continue
        local = g.local(rows)
        if isinstance(g.policy, PrivilegedPolicy):
            g.policy.observe_poses(batch.pose[rows].copy(), local)
        wp = check_waypoints(g.policy, g.policy.act(_context(g, rows), local), len(rows), k + 1)
        target[rows] = wp[:, k]
    return target


def _control_step(batch: _Batch, cfg: OnlineConfig) -> None:
    """One control step of every running slot: observe, act, control, integrate, advance the chain, terminate."""
    idx = np.flatnonzero(batch.active)
    target = _targets(batch, idx, cfg.target_waypoint)
    for sc in batch.scenes:  # each scene with its own platform limits and obstacles
        rows = sc.rows(idx)
        if rows.size == 0:
            continue
        m = sc.motion
        v, w = unicycle_command(target[rows], m.t_ahead, m.speed, m.max_yaw_rate, m.turn_rad, m.period)
        batch.pose[rows], blocked, driven = _drive(sc.world, m, batch.pose[rows], v, w)
        batch.path[rows] += driven
        batch.coll[rows] += blocked
    batch.steps[idx] += 1
    batch.env_steps += len(idx)
    if cfg.record_trajectories:
        for i in idx:
            batch.traj[i].append(batch.pose[i].copy())
    dist = np.hypot(batch.goal[idx, 0] - batch.pose[idx, 0], batch.goal[idx, 1] - batch.pose[idx, 1])
    reached = dist <= cfg.success_radius_m
    batch.success[idx[reached]] = True
    done = reached | (batch.steps[idx] >= batch.max_steps[idx])
    batch.active[idx[done]] = False
    running = idx[~done]
    moved_on = advance_subgoals(batch, running, cfg.subgoal_radius_m)
    for g in batch.policies:
        rows = g.rows(moved_on)
        if rows.size:
            g.policy.set_goals(batch.goal_images(rows), g.local(rows))  # type: ignore[attr-defined]
    for sc in batch.scenes:
        if sc.frames is None:
            continue
        for i in sc.rows(running):
            f = sc.frames[i - sc.start]
            f[:-1] = f[1:]
            f[-1] = view(sc.world, *batch.pose[i])


def _results(batch: _Batch, method: str, cfg: OnlineConfig, seconds: float) -> dict[str, OnlineResults]:
    """Per scene: one row per episode (:data:`EPISODE_COLUMNS`), the episodes' descriptions, trajectories when recorded.

    The batch's wall time is shared out by env steps (the scenes ran together).
    """
    final = np.hypot(batch.goal[:, 0] - batch.pose[:, 0], batch.goal[:, 1] - batch.pose[:, 1])
    total = max(batch.env_steps, 1)
    out: dict[str, OnlineResults] = {}
    for i, ep in enumerate(batch.episodes):
        res = out.setdefault(ep.scene, OnlineResults())
        res.env_steps += int(batch.steps[i])
        res.seconds += seconds * float(batch.steps[i]) / total
        ok = bool(batch.success[i])
        res.rows.append(
            {
                "method": method,
                "scene": ep.scene,
                "episode": int(ep.index),
                "success": ok,
                "spl": episode_spl(ok, float(batch.shortest[i]), float(batch.path[i])),
                "path_length": float(batch.path[i]),
                "shortest_path": float(batch.shortest[i]),
                "collisions": int(batch.coll[i]),
                "steps": int(batch.steps[i]),
                "max_steps": int(batch.max_steps[i]),
                "final_distance": float(final[i]),
                "start_distance": float(batch.start_dist[i]),
                "subgoals": len(ep.subgoals),
                "subgoals_reached": int(batch.subgoal[i]) + int(ok),
            }
        )
        res.episodes.append(ep.describe())
        if cfg.record_trajectories:
            res.trajectories[(method, ep.scene, int(ep.index))] = np.array(batch.traj[i])
    return out


def _run_parts(parts: Sequence[ScenePart], config: OnlineConfig, method: str) -> dict[str, OnlineResults]:
    """Drive the episodes of ``parts`` (each in its own world) in one lockstep batch; results per scene."""
    t0 = time.perf_counter()
    batch = _start_batch([(world, eps) for world, eps, _policy in parts], config)
    _assign(batch, parts, config)
    _start_policies(batch, config)
    while batch.active.any():
        _control_step(batch, config)
    return _results(batch, method, config, time.perf_counter() - t0)


def _merged(per_scene: Mapping[str, OnlineResults]) -> OnlineResults:
    out = OnlineResults()
    for res in per_scene.values():
        out.extend(res)
    return out


def run_batch(world: World, episodes: Sequence[Episode], policy: OnlinePolicy, config: OnlineConfig, method: str) -> OnlineResults:
    """Drive ``policy`` through ``episodes`` (all in ``world``) in lockstep."""
    return _merged(_run_parts([(world, episodes, policy)], config, method))


def run_scenes(
    episode_sets: Sequence[EpisodeSet],
    policies: Mapping[str, OnlinePolicy],
    config: OnlineConfig | None = None,
    method: str | None = None,
) -> dict[str, OnlineResults]:
    """All episodes of all ``episode_sets`` in lockstep batches of ``config.batch_size`` slots (0: one batch).

    ``policies[scene]`` steers that scene's episodes. One policy object may
    serve several scenes if it has ``begin_scenes`` (see
    :mod:`evaluation.policy_api`): it is then called once per control step
    for all of them. Slots follow scene order, then episode order, and a
    batch of ``batch_size`` slots may span scenes. Returns the results per
    scene, in scene order.
    """
    cfg = config or OnlineConfig()
    names = [es.scene for es in episode_sets]
    if len(set(names)) != len(names):
        raise ConfigError(f"episode sets of the same scene given twice: {names}")
    missing = [s for s in names if s not in policies]
    if missing:
        raise ConfigError(f"no policy for scene(s) {', '.join(missing)}")
    label = method or (_policy_name(policies[names[0]]) if names else "")
    out = {s: OnlineResults() for s in names}
    slots = [(es, ep) for es in episode_sets for ep in es.episodes]
    bs = cfg.batch_size or max(len(slots), 1)
    for lo in range(0, len(slots), bs):
        chunk = slots[lo : lo + bs]
        parts = [(es.world, [ep for _es, ep in group], policies[es.scene]) for es, group in _by_set(chunk)]
        for scene, res in _run_parts(parts, cfg, label).items():
            out[scene].extend(res)
    return out


def _by_set(chunk: Sequence[tuple[EpisodeSet, Episode]]) -> list[tuple[EpisodeSet, list[tuple[EpisodeSet, Episode]]]]:
    """Consecutive slots of the same episode set, grouped (the chunk is in scene order)."""
    groups: list[tuple[EpisodeSet, list[tuple[EpisodeSet, Episode]]]] = []
    for es, ep in chunk:
        if not groups or groups[-1][0] is not es:
            groups.append((es, []))
        groups[-1][1].append((es, ep))
    return groups


def run_episode_set(episode_set: EpisodeSet, policy: OnlinePolicy, config: OnlineConfig | None = None, method: str | None = None) -> OnlineResults:
    """All episodes of one scene, ``config.batch_size`` at a time (0: all at once)."""
    return run_scenes([episode_set], {episode_set.scene: policy}, config, method)[episode_set.scene]


def evaluate_online(
    policy_factory: Callable[[str], OnlinePolicy],
    scenes: Sequence[str],
    method: str | None = None,
    episodes: EpisodeConfig | None = None,
    config: OnlineConfig | None = None,
    episode_sets: Mapping[str, EpisodeSet] | None = None,
    progress: Callable[[str, OnlineResults], None] | None = None,
) -> OnlineResults:
    """Evaluate one method on ``scenes``: ``policy_factory(scene)`` gives its policy for a scene.

    All scenes' episodes run in one lockstep batch (:func:`run_scenes`).
    Pass ``episode_sets`` (from :func:`make_episodes`) to reuse the same
    episodes and worlds across several methods; otherwise they are drawn
    from ``episodes`` (default :class:`EpisodeConfig`). ``progress`` is
    called with each scene's results, in scene order, once all have run.
    """
    cfg = config or OnlineConfig()
    ecfg = episodes or EpisodeConfig()
    out = OnlineResults(config={"engine": cfg.to_dict(), "episodes": ecfg.to_dict()})
    sets = []
    for scene in scenes:
        es = episode_sets[scene] if episode_sets is not None and scene in episode_sets else make_episodes(scene, ecfg)
        if episode_sets is not None:
            out.config["episodes"] = es.config.to_dict()
        sets.append(es)
    policies = {es.scene: policy_factory(scene) for scene, es in zip(scenes, sets)}
    per_scene = run_scenes(sets, policies, cfg, method)
    for scene, es in zip(scenes, sets):
        if progress is not None:
            progress(scene, per_scene[es.scene])
        out.extend(per_scene[es.scene])
    return out
