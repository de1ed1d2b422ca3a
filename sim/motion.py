"""Robot motion over a recording: legs, stops, in-place turns, odometry.

A recording is a sequence of legs between random free goals. Each leg is a
planned path (:mod:`sim.planner`) driven with a velocity profile limited by
the platform's top speed, acceleration, lateral acceleration and yaw rate.
Between legs the robot stands still for ``stop_s`` seconds and then turns on
the spot toward the next path, so the position is constant for longer than
``stop_s``: the NoMaD-style preprocessing (4 Hz, split where the robot does
not move forward) cuts exactly there.

The result is a :class:`Timeline`, a dense piecewise-linear state over time
that the recorder samples at the camera and odometry rates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.planner import OccupancyGrid, PlannerConfig, draw_detours, geodesic_tree, plan_path
from sim.themes import Platform
from sim.world import World

#: Lateral acceleration limit in turns (m/s^2): keeps corners gentle.
_LATERAL_ACCEL = 0.6


@dataclass(frozen=True)
class MotionConfig:
    """How a recording is driven. All durations in seconds."""

    legs: int = 7
    leg_min_s: float = 10.0
    leg_max_s: float = 25.0
    stop_s: float = 2.0
    start_dwell_s: float = 1.0
    #: Odometry drift: std of the position / yaw error added per metre driven
    #: (a random walk, as wheel odometry drifts; 0 = perfect odometry).
    odom_noise_xy_per_m: float = 0.0
    odom_noise_yaw_per_m: float = 0.0
    #: constant yaw of the odometry frame relative to the driving direction (radians)
    odom_yaw_offset_rad: float = 0.0
    #: largest sideways excursion off the planned route (m; 0 = none): see sim.planner.draw_detours
    detour_m: float = 0.0

    def __post_init__(self) -> None:
        if self.stop_s < 1.5:
            raise ValueError(f"stop_s {self.stop_s} < 1.5: the preprocessor would not split legs reliably")
        if not 0 < self.leg_min_s < self.leg_max_s:
            raise ValueError(f"leg duration range ({self.leg_min_s}, {self.leg_max_s}) is empty")
        if self.legs < 1:
            raise ValueError("legs must be >= 1")
        if self.detour_m < 0:
            raise ValueError(f"detour_m {self.detour_m} < 0")


@dataclass
class Leg:
    """One driven leg: the path and where it sits on the timeline."""

    index: int
    t_start: float
    t_end: float
    xy: np.ndarray  # dense path (N, 2)
    length_m: float


@dataclass
class Timeline:
    """Dense robot state over time; :meth:`sample` interpolates it.

    ``yaw`` is unwrapped (continuous) so interpolation never swings through
    +-pi; ``leg`` is the leg index while driving and -1 while stopped or
    turning in place.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    w: np.ndarray
    leg: np.ndarray
    legs: list[Leg] = field(default_factory=list)

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def sample(self, times: np.ndarray) -> dict[str, np.ndarray]:
        """State at ``times`` (s): x, y, yaw (wrapped to [-pi, pi)), v, w, leg."""
        times = np.asarray(times, dtype=np.float64)
        yaw = np.interp(times, self.t, self.yaw)
        idx = np.clip(np.searchsorted(self.t, times, side="right") - 1, 0, len(self.t) - 1)
        return {
            "x": np.interp(times, self.t, self.x),
            "y": np.interp(times, self.t, self.y),
            "yaw": (yaw + np.pi) % (2 * np.pi) - np.pi,
            "v": np.interp(times, self.t, self.v),
            "w": np.interp(times, self.t, self.w),
            "leg": self.leg[idx],
        }


def velocity_profile(xy: np.ndarray, pl: Platform) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, speeds and headings along a dense path, starting and ending at rest.

    Speed is capped by the top speed, by yaw rate / curvature and by
    sqrt(lateral accel / curvature), then made reachable with the platform's
    acceleration by a forward and a backward pass.
    """
    d = np.diff(xy, axis=0)
    ds = np.hypot(d[:, 0], d[:, 1])
    heading_seg = np.arctan2(d[:, 1], d[:, 0])
    heading = np.concatenate([heading_seg[:1], heading_seg])
    heading = np.unwrap(heading)
    # curvature at each point from the heading change over neighbouring segments
    dh = np.abs(np.gradient(heading))
    dsp = np.concatenate([ds[:1], (ds[:-1] + ds[1:]) / 2, ds[-1:]])
    kappa = dh / np.maximum(dsp, 1e-9)
    # smooth the curvature a little so speed does not chatter
    if len(kappa) > 9:
        k = np.ones(9) / 9
        kappa = np.convolve(np.pad(kappa, 4, mode="edge"), k, mode="valid")
    vmax = np.full(len(xy), pl.speed_mps)
    with np.errstate(divide="ignore"):
        vmax = np.minimum(vmax, pl.max_yaw_rate_rps / np.maximum(kappa, 1e-9))
        vmax = np.minimum(vmax, np.sqrt(_LATERAL_ACCEL / np.maximum(kappa, 1e-9)))
    vmax = np.maximum(vmax, 0.05 * pl.speed_mps)
    v = vmax.copy()
    v[0] = 0.0
    a = pl.accel_mps2
    for i in range(1, len(v)):
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * a * ds[i - 1]))
    v[-1] = 0.0
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * a * ds[i]))
    dt = 2 * ds / np.maximum(v[:-1] + v[1:], 1e-9)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return t, v, heading


def _turn_samples(yaw0: float, yaw1: float, rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-place turn from yaw0 to yaw1 the shortest way; the yaw rate rises and falls as a half sine."""
    delta = (yaw1 - yaw0 + math.pi) % (2 * math.pi) - math.pi
    if abs(delta) < 1e-6:
        return np.zeros(1), np.array([yaw0]), np.zeros(1)
    dur = max(0.4, 1.5 * abs(delta) / rate)  # peak rate = 0.75 * pi/2 * mean <= rate
    n = max(3, int(dur * 50))
    tt = np.linspace(0.0, dur, n)
    frac = 0.5 - 0.5 * np.cos(np.pi * tt / dur)
    yaw = yaw0 + delta * frac
    w = delta * 0.5 * np.pi / dur * np.sin(np.pi * tt / dur)
    return tt, yaw, w


class _Builder:
    """Appends segments to a timeline, keeping time strictly increasing."""

    def __init__(self, x: float, y: float, yaw: float) -> None:
        self.t: list[np.ndarray] = [np.zeros(1)]
        self.x: list[np.ndarray] = [np.array([x])]
        self.y: list[np.ndarray] = [np.array([y])]
        self.yaw: list[np.ndarray] = [np.array([yaw])]
        self.v: list[np.ndarray] = [np.zeros(1)]
        self.w: list[np.ndarray] = [np.zeros(1)]
        self.leg: list[np.ndarray] = [np.array([-1])]
        self.now = 0.0
        self.pose = (x, y, yaw)

    def _append(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, v: np.ndarray, w: np.ndarray, leg: int) -> None:
        # t starts at 0 relative to the segment start; drop the shared first sample
        self.t.append(self.now + t[1:])
        self.x.append(x[1:])
        self.y.append(y[1:])
        self.yaw.append(yaw[1:])
        self.v.append(v[1:])
        self.w.append(w[1:])
        self.leg.append(np.full(len(t) - 1, leg))
        self.now += float(t[-1])
        self.pose = (float(x[-1]), float(y[-1]), float(yaw[-1]))

    def dwell(self, seconds: float) -> None:
        x, y, yaw = self.pose
        self._append(np.array([0.0, seconds]), np.array([x, x]), np.array([y, y]), np.array([yaw, yaw]), np.zeros(2), np.zeros(2), -1)

    def turn(self, yaw1: float, rate: float) -> None:
        x, y, yaw0 = self.pose
        tt, yaw, w = _turn_samples(yaw0, yaw1, rate)
        if len(tt) < 2:
            return
        n = len(tt)
        self._append(tt, np.full(n, x), np.full(n, y), yaw, np.zeros(n), w, -1)

    def drive(self, t: np.ndarray, xy: np.ndarray, v: np.ndarray, heading: np.ndarray, leg: int) -> None:
        x, y, yaw0 = self.pose
        # continue the unwrapped yaw from the current one
        heading = heading + 2 * np.pi * round((yaw0 - heading[0]) / (2 * np.pi))
        xs, ys = xy[:, 0].copy(), xy[:, 1].copy()
        xs[0], ys[0] = x, y  # exact continuity with the stop before
        w = np.gradient(heading, t) if len(t) > 2 else np.zeros(len(t))
        w[0] = w[-1] = 0.0
        self._append(t, xs, ys, heading, v, w, leg)

    def build(self, legs: list[Leg]) -> Timeline:
        return Timeline(
            t=np.concatenate(self.t),
            x=np.concatenate(self.x),
            y=np.concatenate(self.y),
            yaw=np.concatenate(self.yaw),
            v=np.concatenate(self.v),
            w=np.concatenate(self.w),
            leg=np.concatenate(self.leg).astype(np.int64),
            legs=legs,
        )


def drive_recording(world: World, rng: np.random.Generator, config: MotionConfig, grid: OccupancyGrid | None = None) -> Timeline:
    """Plan and time a whole recording: start pose, then ``config.legs`` legs with stops.

    Goals are drawn so each leg takes between ``leg_min_s`` and
    ``leg_max_s``; if a world cannot offer that (too small for the speed)
    the closest feasible leg is taken.
    """
    pl = world.theme.platform
    grid = grid or OccupancyGrid(world, world.robot_radius, PlannerConfig())
    x, y = grid.random_free_point(rng)
    b: _Builder | None = None
    legs: list[Leg] = []
    # aim the grid length a little above the minimum: accel/decel and
    # corner slow-downs lengthen, shortcutting shortens.
    lo_m = pl.speed_mps * (config.leg_min_s + 0.6)
    hi_m = pl.speed_mps * (config.leg_max_s - 5.0)
    hi_m = max(hi_m, lo_m + pl.speed_mps * 2.0)
    for leg_i in range(config.legs):
        start = grid.cell_of(x, y)
        cost, length, parent = geodesic_tree(grid, start, max_cost=hi_m * 1.3)
        reached = np.isfinite(cost) & (parent >= 0)
        best: tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float] | None = None
        cands = np.flatnonzero(reached & (length >= lo_m) & (length <= hi_m))
        if cands.size == 0:  # world too small for the range: take the farthest cells
            far = np.flatnonzero(reached)
            if far.size == 0:
                raise RuntimeError(f"scene {world.scene}: robot at ({x:.2f}, {y:.2f}) cannot move")
            cands = far[np.argsort(length[far])[-max(1, far.size // 20):]]
        for _try in range(12):
            goal = int(cands[int(rng.integers(cands.size))])
            phase = float(rng.uniform(0, 2 * np.pi))
            detours = draw_detours(rng, config.detour_m, hi_m * 1.5)  # the longest path a leg may take; the leg keeps those that fit
            path = plan_path(grid, parent, goal, pl.smoothing_m, pl.weave_amplitude_m, pl.weave_period_m, phase, (x, y), detours)
            if path is None:
                continue
            t, v, heading = velocity_profile(path.xy, pl)
            dur = float(t[-1])
            miss = max(config.leg_min_s - dur, dur - config.leg_max_s, 0.0)
            if best is None or miss < best[0]:
                best = (miss, t, path.xy, v, heading, float(np.hypot(*np.diff(path.xy, axis=0).T).sum()))
            if miss == 0.0:
                break
        if best is None:
            raise RuntimeError(f"scene {world.scene}: no collision-free leg from ({x:.2f}, {y:.2f})")
        _, t, xy, v, heading, length_m = best
        if b is None:
            b = _Builder(x, y, float(heading[0]))
            b.dwell(config.start_dwell_s)
        else:
            b.dwell(config.stop_s)
            b.turn(float(heading[0]), pl.max_yaw_rate_rps)
        t0 = b.now
        b.drive(t, xy, v, heading, leg_i)
        legs.append(Leg(index=leg_i, t_start=t0, t_end=b.now, xy=xy, length_m=length_m))
        x, y = float(xy[-1, 0]), float(xy[-1, 1])
    assert b is not None
    b.dwell(config.stop_s)
    return b.build(legs)


def odometry_drift(timeline: Timeline, times: np.ndarray, config: MotionConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Accumulated odometry error (dx, dy, dyaw) at ``times``; zeros when noise is off.

    The error grows only with distance driven, so a stopped robot's
    odometry stays still, as real wheel odometry does.
    """
    n = len(times)
    if config.odom_noise_xy_per_m <= 0 and config.odom_noise_yaw_per_m <= 0:
        z = np.zeros(n)
        return z, z.copy(), z.copy()
    s = timeline.sample(times)
    step = np.concatenate([[0.0], np.hypot(np.diff(s["x"]), np.diff(s["y"]))])
    sd = np.sqrt(step)
    dx = np.cumsum(rng.standard_normal(n) * sd * config.odom_noise_xy_per_m)
    dy = np.cumsum(rng.standard_normal(n) * sd * config.odom_noise_xy_per_m)
    dyaw = np.cumsum(rng.standard_normal(n) * sd * config.odom_noise_yaw_per_m)
    return dx, dy, dyaw
