"""What the closed-loop engine drives: the policy protocol and scripted reference policies.

The protocol
------------
A policy steers a *batch* of ``B`` episodes in lockstep (``B`` may be 1),
of one scene unless it implements ``begin_scenes``. The engine calls::

    policy.reset(goal_images)        # (B, H, W, 3) uint8, one goal per episode slot
    policy.begin_scenes(scenes)      # optional: the scene of each slot, (B,) str
    wp = policy.act(context, index)  # every control step, for the slots still running
    policy.set_goals(images, index)  # when slots ``index`` move on to their next subgoal

* ``context``: ``(n, 4, H, W, 3)`` uint8 RGB, the camera images at the robot's
  pose at the last 4 control steps, **oldest first**, the newest being the
  current view; at the start of an episode the missing past is padded with
  the first frame. ``None`` when the policy declares ``uses_images = False``
  (scripted policies), so the engine skips rendering for them.
* ``index``: ``(n,)`` int, which slots of the ``reset`` batch these rows are
  (finished episodes drop out, so ``n`` shrinks).
* returns ``(n, K, 2)`` float, ``K >= 2`` (NoMaD: ``K = 8``): future waypoints
  **in metres, in the robot's current frame** (x forward, y to the left;
  the camera's yaw offset is not applied, the frame is the robot base's).
  Waypoint ``k`` (0-based) is where the robot should be ``(k + 1) / 4 s``
  from now. A learned NoMaD policy predicts in units of the scene's metric
  waypoint spacing (``speed / 4 Hz``), in the platform's (possibly turned)
  odometry frame: multiply by the spacing and rotate by the odometry yaw
  offset, as :class:`SpacingUnitsPolicy` does.

``begin_scenes`` is what lets one policy object serve the episodes of
several scenes in one batch (and so run its network once per control step
for all of them); the engine calls it, when present, right after
``reset``. A policy without it is given one scene's episodes per batch.
All scenes of such a policy must share the camera size (``context`` is one
array).

``set_goals`` replaces the goal images of some slots (an episode with a
subgoal chain, :mod:`evaluation.episodes`); a policy without it can only
drive episodes whose chain is the goal alone.

There is no stop action: the environment ends an episode once the robot is
within the success radius (see :mod:`evaluation.online`).

Privileged (scripted) policies
------------------------------
Reference policies used to validate the engine need ground truth that a
learned policy must never see. They subclass :class:`PrivilegedPolicy`; the
engine hands them the world and the episodes (:meth:`PrivilegedPolicy.begin`)
and the true robot poses before each ``act``
(:meth:`PrivilegedPolicy.observe_poses`). Nothing else gets those calls.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from pipeline.errors import HyperdcmError

if TYPE_CHECKING:
    from evaluation.episodes import Episode
    from sim.world import World

#: Waypoints NoMaD predicts per step.
NUM_WAYPOINTS = 8
#: Frames of context (NoMaD: context_size 3 + the current frame).
CONTEXT_FRAMES = 4


class PolicyOutputError(HyperdcmError):
    """A policy returned waypoints of the wrong shape or with NaN/inf values."""

    exit_code = 7


@runtime_checkable
class OnlinePolicy(Protocol):
    """The protocol of a policy the engine can drive (see the module docstring for units)."""

    #: Label used for the results' ``method`` column when the caller gives none.
    name: str

    def reset(self, goal_images: np.ndarray) -> None:
        """Start a batch of episodes; ``goal_images`` is (B, H, W, 3) uint8."""
        ...

    def act(self, context: np.ndarray | None, index: np.ndarray) -> np.ndarray:
        """(n, K, 2) waypoints in metres, robot frame, for the batch slots ``index``."""
        ...

    def set_goals(self, goal_images: np.ndarray, index: np.ndarray) -> None:
        """Condition the slots ``index`` on new goal images (n, H, W, 3) uint8 from the next ``act`` on."""
        ...


def uses_images(policy: OnlinePolicy) -> bool:
    """Whether the engine must render context frames for ``policy`` (default True)."""
    return bool(getattr(policy, "uses_images", True))


def check_waypoints(policy: OnlinePolicy, wp: object, n: int, min_k: int) -> np.ndarray:
    """Validate a policy's output; returns it as float64 (n, K, 2) or raises PolicyOutputError."""
    name = getattr(policy, "name", type(policy).__name__)
    arr = np.asarray(wp, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[0] != n or arr.shape[2] != 2 or arr.shape[1] < min_k:
        raise PolicyOutputError(
            f"policy {name!r} returned waypoints of shape {arr.shape}; expected ({n}, K, 2) with K >= {min_k} "
            "(metres, robot frame, one row per episode in `index`)"
        )
    if not np.isfinite(arr).all():
        raise PolicyOutputError(f"policy {name!r} returned NaN or infinite waypoints; check its unnormalisation")
    return arr


class SpacingUnitsPolicy:
    """Adapter for a NoMaD-style sampler that predicts in waypoint-spacing units, in the odometry frame.

    ``sampler(context, goals)`` gets ``(n, 4, H, W, 3)`` uint8 context and the
    ``(n, H, W, 3)`` uint8 goal images of those slots and returns ``(n, 8, 2)``
    positions divided by the scene's metric waypoint spacing (NoMaD's
    normalised-then-unnormalised, cumsummed output). This adapter multiplies
    by ``spacing_m`` so the engine gets metres.

    ``odom_yaw_offset_rad`` is the platform's odometry yaw offset (the
    recorded heading is the true heading plus it; ``sim.themes.Platform``).
    Training labels are expressed in that rotated odometry frame, so a
    policy's waypoints are too: ``p_odom = R(-offset) p_base``. The adapter
    rotates them back, ``p_base = R(offset) p_odom``, because the engine
    steers the robot base. A deployed robot knows its own calibration; the
    policy does not, which is why this lives here and not in the network.
    """

    uses_images = True

    def __init__(
        self,
        sampler: Callable[[np.ndarray, np.ndarray], np.ndarray],
        spacing_m: float,
        name: str = "learned",
        odom_yaw_offset_rad: float = 0.0,
    ) -> None:
        if not spacing_m > 0:
            raise ValueError(f"spacing_m must be > 0, got {spacing_m}")
        if not math.isfinite(odom_yaw_offset_rad):
            raise ValueError(f"odom_yaw_offset_rad must be finite, got {odom_yaw_offset_rad}")
        self.sampler = sampler
        self.spacing_m = float(spacing_m)
        self.name = name
        self.odom_yaw_offset_rad = float(odom_yaw_offset_rad)
        self._goals: np.ndarray | None = None

    def reset(self, goal_images: np.ndarray) -> None:
        self._goals = np.array(goal_images)  # a copy: set_goals writes into it

    def set_goals(self, goal_images: np.ndarray, index: np.ndarray) -> None:
        assert self._goals is not None, "reset() first"
        self._goals[np.asarray(index)] = goal_images

    def act(self, context: np.ndarray | None, index: np.ndarray) -> np.ndarray:
        assert self._goals is not None and context is not None, "reset() first; this policy needs images"
        out = np.asarray(self.sampler(context, self._goals[index]), dtype=np.float64)
        return spacing_units_to_base(out, self.spacing_m, self.odom_yaw_offset_rad)


def spacing_units_to_base(points: np.ndarray, spacing_m: float, odom_yaw_offset_rad: float) -> np.ndarray:
    """A NoMaD output (..., 2) in spacing units, recorded-odometry frame -> metres in the base frame.

    The one place both deployments (:class:`SpacingUnitsPolicy`,
    :class:`evaluation.learned_policy.MultiScenePolicy`) read waypoints, so
    :class:`LabelOraclePolicy` checks the transform they share.
    """
    return odom_to_base(points, odom_yaw_offset_rad) * spacing_m


def odom_to_base(points: np.ndarray, odom_yaw_offset_rad: float) -> np.ndarray:
    """Points (..., 2) in an odometry frame turned by ``odom_yaw_offset_rad`` -> the base frame: R(offset) p."""
    if odom_yaw_offset_rad == 0.0:
        return points
    c, s = math.cos(odom_yaw_offset_rad), math.sin(odom_yaw_offset_rad)
    x, y = points[..., 0], points[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


# ---------------------------------------------------------------------------
# scripted reference policies


class PrivilegedPolicy:
    """Base of scripted policies that see ground truth (world, episodes, true poses).

    Subclasses override :meth:`act`; ``self.poses`` holds the (n, 3) true
    poses (x, y, yaw) of the slots passed to the current ``act`` call.
    """

    name = "privileged"
    uses_images = False

    def __init__(self, uses_images: bool = False) -> None:
        # True makes the engine render context frames anyway (benchmarks measure that cost)
        self.uses_images = uses_images
        self.world: World | None = None
        self.episodes: list[Episode] = []
        self.poses = np.zeros((0, 3))

    def reset(self, goal_images: np.ndarray) -> None:
        pass

    def set_goals(self, goal_images: np.ndarray, index: np.ndarray) -> None:
        """Scripted policies steer by ground truth, not by the goal images."""

    def begin(self, world: World, episodes: Sequence[Episode]) -> None:
        """Called by the engine after :meth:`reset` with the batch's world and episodes."""
        self.world = world
        self.episodes = list(episodes)

    def observe_poses(self, poses: np.ndarray, index: np.ndarray) -> None:
        """Called by the engine right before :meth:`act` with the true poses of ``index``."""
        self.poses = np.asarray(poses, dtype=np.float64)

    @property
    def spacing_m(self) -> float:
        assert self.world is not None, "begin() first"
        return self.world.theme.platform.metric_waypoint_spacing

    def act(self, context: np.ndarray | None, index: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


def to_robot_frame(points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """World points (n, K, 2) into the frames of robots at ``poses`` (n, 3): x forward, y left."""
    d = points - poses[:, None, :2]
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


class StandStillPolicy(PrivilegedPolicy):
    """Never moves: every waypoint at the robot's position. SR 0, SPL 0 by construction."""

    name = "still"

    def act(self, context: np.ndarray | None, index: np.ndarray) -> np.ndarray:
        return np.zeros((len(index), NUM_WAYPOINTS, 2))


class StraightAheadPolicy(PrivilegedPolicy):
    """Drives straight ahead at full speed forever (waypoint k at (k+1) spacings); finds walls."""

    name = "straight"

    def act(self, context: np.ndarray | None, index: np.ndarray) -> np.ndarray:
        k = np.arange(1, NUM_WAYPOINTS + 1, dtype=np.float64) * self.spacing_m
        wp = np.stack([k, np.zeros_like(k)], axis=1)
        return np.repeat(wp[None], len(index), axis=0)


class OraclePolicy(PrivilegedPolicy):
    """Follows each episode's ground-truth planner path at the platform's nominal spacing.

    It projects the true pose onto the path (searching a window ahead of the
    progress made so far, so a path that passes near itself is not skipped),
    then returns the path points ``1..K`` spacings further along the arc,
    clamped at the goal, in the robot frame.
    """

    name = "oracle"

    #: How far back/ahead of the last progress (m) the projection may look.
    BACK_M = 0.5
    AHEAD_M = 3.0

    def begin(self, world: World, episodes: Sequence[Episode]) -> None:
        super().begin(world, episodes)
        self._arc = []
        for ep in self.episodes:
            seg = np.hypot(*np.diff(ep.path, axis=0).T)
            self._arc.append(np.concatenate([[0.0], np.cumsum(seg)]))
        self._progress = np.zeros(len(self.episodes))

    def route_ahead(self, index: np.ndarray) -> np.ndarray:
        """World points (n, K, 2) on each slot's path 1..K nominal spacings past the robot's projection, clamped at the goal."""
        out = np.zeros((len(index), NUM_WAYPOINTS, 2))
        steps = np.arange(1, NUM_WAYPOINTS + 1, dtype=np.float64) * self.spacing_m
        for row, i in enumerate(np.asarray(index)):
            path, arc = self.episodes[i].path, self._arc[i]
            s0 = self._progress[i]
            win = np.flatnonzero((arc >= s0 - self.BACK_M) & (arc <= s0 + self.AHEAD_M))
            if win.size == 0:
                win = np.arange(len(arc))
            d = np.hypot(path[win, 0] - self.poses[row, 0], path[win, 1] - self.poses[row, 1])
            s = max(s0, float(arc[win[int(np.argmin(d))]]))
            self._progress[i] = s
            q = np.minimum(s + steps, arc[-1])
            out[row] = np.stack([np.interp(q, arc, path[:, 0]), np.interp(q, arc, path[:, 1])], axis=1)
        return out

    def act(self, context: np.ndarray | None, index: np.ndarray) -> np.ndarray:
        return to_robot_frame(self.route_ahead(index), self.poses)


class LabelOraclePolicy(OraclePolicy):
    """The reference route's *training labels*, read back through a learned policy's deployment transform.

    Why it exists: a learned policy's closed loop can only be blamed on the
    policy once the transform that reads its output is known to be right.
    At every control step this policy builds what decode and
    :func:`training.samples.future_waypoints` would have labelled a
    recording of the reference route with -- the route points 1..8 nominal
    spacings ahead, in the frame of the *recorded* heading (the true heading
    plus the platform's odometry yaw offset, as :mod:`sim.recorder` writes
    it), divided by the spacing -- and returns them through a
    :class:`SpacingUnitsPolicy` built with the *deployment's* spacing and
    odometry offset (``spacing_m``, ``odom_yaw_offset_rad``; None: the
    platform's, what training measures on its recordings).
    ``recorded_odom_yaw_offset_rad`` is the offset the labels are made with
    (None: the platform's; 0 for recordings made with
    ``SimConfig.yaw_offsets`` off). With a right
    transform it drives like :class:`OraclePolicy` (SR ~100 %, on every
    platform); a wrong sign, frame or scale shows as failures.

    It takes images because the adapter it feeds is the image policy's (it
    refuses a call without context): the engine renders the context as for a
    learned policy, and the labels ignore it.
    """

    name = "label-oracle"

    def __init__(
        self, spacing_m: float | None = None, odom_yaw_offset_rad: float | None = None, recorded_odom_yaw_offset_rad: float | None = None,
    ) -> None:
        super().__init__(uses_images=True)
        self.deploy_spacing_m = spacing_m
        self.deploy_odom_yaw_offset_rad = odom_yaw_offset_rad
        self.recorded_odom_yaw_offset_rad = recorded_odom_yaw_offset_rad
        self._adapter: SpacingUnitsPolicy | None = None
        self._labels = np.zeros((0, NUM_WAYPOINTS, 2))

    def begin(self, world: World, episodes: Sequence[Episode]) -> None:
        super().begin(world, episodes)
        pl = world.theme.platform
        spacing = self.deploy_spacing_m if self.deploy_spacing_m is not None else self.spacing_m
        offset = self.deploy_odom_yaw_offset_rad if self.deploy_odom_yaw_offset_rad is not None else math.radians(pl.odom_yaw_offset_deg)
        self._adapter = SpacingUnitsPolicy(lambda context, goals: self._labels, spacing, self.name, offset)
        self._adapter.reset(np.zeros((len(episodes), 1, 1, 3), dtype=np.uint8))

    def labels(self, index: np.ndarray) -> np.ndarray:
        """(n, K, 2) training labels of the route ahead: spacing units, recorded-odometry frame (see the class docstring)."""
        from training.samples import future_waypoints

        ahead = self.route_ahead(index)
        offset = self.recorded_odom_yaw_offset_rad
        if offset is None:
            offset = math.radians(self.world.theme.platform.odom_yaw_offset_deg)  # type: ignore[union-attr]
        recorded_yaw = self.poses[:, 2] + offset
        out = np.zeros((len(index), NUM_WAYPOINTS, 2))
        for row in range(len(index)):
            xy = np.concatenate([self.poses[row : row + 1, :2], ahead[row]])
            yaw = np.full(len(xy), recorded_yaw[row])
            out[row] = future_waypoints(xy, yaw, 0, NUM_WAYPOINTS, self.spacing_m)
        return out

    def act(self, context: np.ndarray | None, index: np.ndarray) -> np.ndarray:
        assert self._adapter is not None, "begin() first"
        self._labels = self.labels(index)
        return self._adapter.act(context, index)


SCRIPTED_POLICIES: dict[str, type[PrivilegedPolicy]] = {
    "oracle": OraclePolicy,
    "still": StandStillPolicy,
    "straight": StraightAheadPolicy,
}


def scripted_policy(name: str, uses_images: bool = False) -> PrivilegedPolicy:
    """A fresh scripted policy by name (oracle, still, straight)."""
    try:
        cls = SCRIPTED_POLICIES[name]
    except KeyError:
        from pipeline.errors import ConfigError

        raise ConfigError(f"unknown scripted policy {name!r}; choose one of {', '.join(SCRIPTED_POLICIES)}") from None
    return cls(uses_images=uses_images)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi
