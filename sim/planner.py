"""Collision-free paths for a disc robot: grid search, shortcutting, smoothing.

Pipeline per leg:

1. :class:`OccupancyGrid` samples the world's exact clearance (distance to
   the nearest wall or floor object) at every cell centre. A cell is free
   when a disc of robot radius plus a small margin fits there; only the
   largest 8-connected free component is used, so every goal is reachable.
2. :func:`geodesic_tree` runs Dijkstra from the start with a soft cost near
   obstacles (like a navigation costmap's inflation layer), which keeps
   paths in the middle of corridors and doors.
3. A goal is drawn among cells whose path length lies in the wanted range;
   the cell path is shortcut (string pulling) only where the straight line
   stays at least as far from obstacles as the grid path did.
4. The polyline is smoothed with a Gaussian along its arc length (corners
   become arcs) and checked against the exact world clearance; if a smoothed
   version scrapes something the smoothing is reduced, never the check.

Clearance is 1-Lipschitz, so ``clearance(cell) - |p - cell centre|`` is a
safe lower bound anywhere near a cell: line checks use the grid and never
call the (slower) exact geometry.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import cv2
import numpy as np

from sim.world import World

_SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class PlannerConfig:
    """Planner tuning; the defaults suit every theme.

    ``grid_margin_m`` is added to the robot radius for a cell to be free;
    ``soft_clearance_m`` is the band beyond that where cells cost extra
    (``soft_cost`` x step at the obstacle edge, fading to 0).
    """

    max_cells: int = 30000
    min_resolution_m: float = 0.1
    grid_margin_m: float = 0.06
    soft_clearance_m: float = 0.6
    soft_cost: float = 3.0
    path_ds_m: float = 0.04
    final_clearance_m: float = 0.03


class OccupancyGrid:
    """Exact clearance sampled on a regular grid, plus the reachable free space."""

    def __init__(self, world: World, radius: float, config: PlannerConfig | None = None) -> None:
        cfg = config or PlannerConfig()
        self.world = world
        self.cfg = cfg
        self.radius = radius
        x0, y0, x1, y1 = world.bounds
        area = (x1 - x0) * (y1 - y0)
        res = max(cfg.min_resolution_m, math.sqrt(area / cfg.max_cells))
        self.res = math.ceil(res * 20.0) / 20.0  # round up to 5 cm
        self.origin = (x0, y0)
        self.nx = int(math.floor((x1 - x0) / self.res))
        self.ny = int(math.floor((y1 - y0) / self.res))
        cx = x0 + (np.arange(self.nx) + 0.5) * self.res
        cy = y0 + (np.arange(self.ny) + 0.5) * self.res
        gx, gy = np.meshgrid(cx, cy)
        self.clr = world.clearance(gx.ravel(), gy.ravel()).reshape(self.ny, self.nx)
        free = self.clr >= radius + cfg.grid_margin_m
        n, labels = cv2.connectedComponents(free.astype(np.uint8), connectivity=8)
        if n <= 1:
            raise RuntimeError(f"scene {world.scene}: no free space for a robot of radius {radius} m")
        sizes = np.bincount(labels.ravel(), minlength=n)
        sizes[0] = 0
        sizes[~np.isin(np.arange(n), np.unique(labels[free]))] = 0
        main = int(np.argmax(sizes))
        self.free = free & (labels == main)
        self.free_cells = np.flatnonzero(self.free.ravel())

    # ------------------------------------------------------------ coordinates
    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        i = int(np.clip((y - self.origin[1]) / self.res, 0, self.ny - 1))
        j = int(np.clip((x - self.origin[0]) / self.res, 0, self.nx - 1))
        return i, j

    def centre(self, i: int, j: int) -> tuple[float, float]:
        return self.origin[0] + (j + 0.5) * self.res, self.origin[1] + (i + 0.5) * self.res

    def centres(self, flat: np.ndarray) -> np.ndarray:
        i, j = np.divmod(flat, self.nx)
        return np.stack([self.origin[0] + (j + 0.5) * self.res, self.origin[1] + (i + 0.5) * self.res], axis=1)

    def clearance_lower_bound(self, pts: np.ndarray) -> np.ndarray:
        """A guaranteed lower bound of the exact clearance at points (P, 2)."""
        j = np.clip(((pts[:, 0] - self.origin[0]) / self.res).astype(np.int64), 0, self.nx - 1)
        i = np.clip(((pts[:, 1] - self.origin[1]) / self.res).astype(np.int64), 0, self.ny - 1)
        cx = self.origin[0] + (j + 0.5) * self.res
        cy = self.origin[1] + (i + 0.5) * self.res
        return self.clr[i, j] - np.hypot(pts[:, 0] - cx, pts[:, 1] - cy)

    def random_free_point(self, rng: np.random.Generator) -> tuple[float, float]:
        flat = int(self.free_cells[int(rng.integers(self.free_cells.size))])
        i, j = divmod(flat, self.nx)
        return self.centre(i, j)


def geodesic_tree(grid: OccupancyGrid, start: tuple[int, int], max_cost: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dijkstra over free cells from ``start``, stopping beyond ``max_cost`` metres.

    Returns (cost, length, parent) as flat arrays: cost includes the soft
    obstacle penalty and orders the search; length is the plain metric path
    length; parent is -1 for unvisited cells and the start.
    """
    cfg = grid.cfg
    nx, ny = grid.nx, grid.ny
    n = nx * ny
    free = grid.free.ravel().tolist()
    excess = np.clip(grid.clr - (grid.radius + cfg.grid_margin_m), 0.0, None)
    pen = (cfg.soft_cost * np.clip(1.0 - excess / cfg.soft_clearance_m, 0.0, 1.0)).ravel().tolist()
    res = grid.res
    steps = [(1, 0, res), (-1, 0, res), (0, 1, res), (0, -1, res),
             (1, 1, res * _SQRT2), (1, -1, res * _SQRT2), (-1, 1, res * _SQRT2), (-1, -1, res * _SQRT2)]
    cost = [math.inf] * n
    length = [0.0] * n
    parent = [-1] * n
    s = start[0] * nx + start[1]
    cost[s] = 0.0
    heap = [(0.0, s)]
    done = [False] * n
    while heap:
        c, u = heapq.heappop(heap)
        if done[u]:
            continue
        done[u] = True
        if c > max_cost:
            break
        ui, uj = divmod(u, nx)
        lu = length[u]
        pu = pen[u]
        for di, dj, d in steps:
            vi, vj = ui + di, uj + dj
            if vi < 0 or vj < 0 or vi >= ny or vj >= nx:
                continue
            v = vi * nx + vj
            if done[v] or not free[v]:
                continue
            if di and dj and not (free[ui * nx + vj] and free[vi * nx + uj]):
                continue  # no corner cutting between two blocked cells
            nc = c + d * (1.0 + 0.5 * (pu + pen[v]))
            if nc < cost[v]:
                cost[v] = nc
                length[v] = lu + d
                parent[v] = u
                heapq.heappush(heap, (nc, v))
    cost_a = np.array(cost)
    cost_a[~np.array(done)] = np.inf
    return cost_a, np.array(length), np.array(parent, dtype=np.int64)


def cell_path(parent: np.ndarray, goal: int) -> list[int]:
    """Cells from the tree's root to ``goal`` (inclusive) following parents."""
    out = [goal]
    while parent[out[-1]] >= 0:
        out.append(int(parent[out[-1]]))
    out.reverse()
    return out


def shortcut(grid: OccupancyGrid, pts: np.ndarray, cap: float = 0.3) -> np.ndarray:
    """String-pull a dense polyline: keep a vertex only where a straight line would lose clearance.

    A shortcut i -> j is accepted when the lower-bound clearance along it is
    at least min(radius + cap, the lowest clearance of the original points
    i..j): never worse than the grid path, and no more cautious than needed.
    """
    if len(pts) <= 2:
        return pts
    base = grid.clearance_lower_bound(pts)
    need_cap = grid.radius + cap
    out = [pts[0]]
    i = 0
    n = len(pts)
    while i < n - 1:
        best = i + 1
        # exponential then binary search for the farthest acceptable vertex
        step = 1
        j = i + 1
        while j <= n - 1 and _line_ok(grid, pts[i], pts[j], min(need_cap, float(base[i : j + 1].min()))):
            best = j
            step *= 2
            j = i + step
        lo, hi = best + 1, min(j, n - 1)
        while lo <= hi:
            mid = (lo + hi) // 2
            if _line_ok(grid, pts[i], pts[mid], min(need_cap, float(base[i : mid + 1].min()))):
                best = mid
                lo = mid + 1
            else:
                hi = mid - 1
        out.append(pts[best])
        i = best
    return np.array(out)


def _line_ok(grid: OccupancyGrid, a: np.ndarray, b: np.ndarray, need: float) -> bool:
    d = float(np.hypot(*(b - a)))
    k = max(2, int(math.ceil(d / (grid.res * 0.5))) + 1)
    t = np.linspace(0.0, 1.0, k)[:, None]
    seg = a[None, :] * (1 - t) + b[None, :] * t
    return bool(grid.clearance_lower_bound(seg).min() >= need - 1e-9)


def resample(poly: np.ndarray, ds: float) -> np.ndarray:
    """Points every ``ds`` metres along a polyline (both ends kept exactly)."""
    seg = np.hypot(*np.diff(poly, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    n = max(2, int(math.ceil(total / ds)) + 1)
    q = np.linspace(0.0, total, n)
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], axis=1)


def gaussian_smooth(dense: np.ndarray, sigma_m: float, ds: float) -> np.ndarray:
    """Smooth a uniformly sampled path; the ends are pinned exactly and the change fades in."""
    if sigma_m <= 0 or len(dense) < 5:
        return dense.copy()
    sig = sigma_m / ds
    half = int(math.ceil(3 * sig))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sig) ** 2)
    k /= k.sum()
    pad = np.concatenate([np.repeat(dense[:1], half, 0), dense, np.repeat(dense[-1:], half, 0)])
    sm = np.stack([np.convolve(pad[:, 0], k, mode="valid"), np.convolve(pad[:, 1], k, mode="valid")], axis=1)
    n = len(dense)
    idx = np.arange(n)
    w0 = np.clip(1.0 - idx / max(1.0, 2 * sig), 0.0, 1.0)[:, None]
    w1 = np.clip(1.0 - (n - 1 - idx) / max(1.0, 2 * sig), 0.0, 1.0)[:, None]
    sm = sm + w0 * (dense[0] - sm[0]) + w1 * (dense[-1] - sm[-1])
    sm[0], sm[-1] = dense[0], dense[-1]
    return sm


def add_weave(dense: np.ndarray, amplitude: float, period: float, phase: float) -> np.ndarray:
    """Superimpose a side-to-side sway, zero at both ends."""
    if amplitude <= 0 or len(dense) < 5:
        return dense
    nrm = _left_normals(dense)
    s = _arc_length(dense)
    total = max(float(s[-1]), 1e-9)
    taper = np.sin(np.pi * np.clip(s / total, 0, 1)) ** 2
    off = amplitude * taper * np.sin(2 * np.pi * s / period + phase)
    return dense + nrm * off[:, None]


#: A detour's shape along the route (metres of arc length): a quick swerve off the route, then a
#: slower return onto it; events start at least this far from either end of the leg.
DETOUR_SWERVE_M = 0.6
DETOUR_RETURN_M = 3.0
DETOUR_MARGIN_M = 1.0


@dataclass(frozen=True)
class Detour:
    """One excursion off the planned route: ``start_m`` along it, ``offset_m`` to the left (< 0: right)."""

    start_m: float
    offset_m: float


def draw_detours(rng: np.random.Generator, max_offset_m: float, length_m: float, every_m: tuple[float, float] = (4.0, 8.0)) -> list[Detour]:
    """Detours for a route of ``length_m``: the first 1-2.5 m in, then one every ``every_m`` metres (uniform), offsets of 0.5-1 x ``max_offset_m``, either side.

    The recorded future of a state inside a detour's return leads back onto the
    route: off-route states with corrective labels, as DART (Laskey et al.
    2017) collects them by perturbing the expert. No draws when
    ``max_offset_m`` is 0, so recordings without detours stay as they were.
    """
    if max_offset_m <= 0:
        return []
    out: list[Detour] = []
    s = DETOUR_MARGIN_M + float(rng.uniform(0.0, 1.5))  # early, so that a short leg holds one too
    while s + DETOUR_SWERVE_M + DETOUR_RETURN_M + DETOUR_MARGIN_M <= length_m:
        side = 1.0 if rng.random() < 0.5 else -1.0
        out.append(Detour(s, side * max_offset_m * float(rng.uniform(0.5, 1.0))))
        s += DETOUR_SWERVE_M + DETOUR_RETURN_M + float(rng.uniform(*every_m))
    return out


def detour_offsets(s: np.ndarray, detours: list[Detour]) -> np.ndarray:
    """Lateral offset (m, left > 0) at arc lengths ``s``: per detour a half-cosine up over the swerve, down over the return."""
    off = np.zeros_like(s)
    for d in detours:
        u = s - d.start_m
        up = (u >= 0) & (u < DETOUR_SWERVE_M)
        down = (u >= DETOUR_SWERVE_M) & (u < DETOUR_SWERVE_M + DETOUR_RETURN_M)
        off[up] += d.offset_m * 0.5 * (1 - np.cos(np.pi * u[up] / DETOUR_SWERVE_M))
        off[down] += d.offset_m * 0.5 * (1 + np.cos(np.pi * (u[down] - DETOUR_SWERVE_M) / DETOUR_RETURN_M))
    return off


def _arc_length(dense: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])


def _left_normals(dense: np.ndarray) -> np.ndarray:
    d = np.gradient(dense, axis=0)
    nrm = np.stack([-d[:, 1], d[:, 0]], axis=1)
    return nrm / np.maximum(np.hypot(nrm[:, 0], nrm[:, 1]), 1e-12)[:, None]


def add_detours(dense: np.ndarray, detours: list[Detour], scale: float = 1.0) -> np.ndarray:
    """The path moved sideways by :func:`detour_offsets` (times ``scale``); detours that would not end ``DETOUR_MARGIN_M`` before the path's end are left out."""
    if not detours or scale <= 0 or len(dense) < 5:
        return dense
    s = _arc_length(dense)
    fit = [d for d in detours if d.start_m + DETOUR_SWERVE_M + DETOUR_RETURN_M + DETOUR_MARGIN_M <= s[-1]]
    return dense + _left_normals(dense) * (scale * detour_offsets(s, fit))[:, None]


@dataclass
class PlannedPath:
    """A smoothed, collision-checked path, densely sampled (``ds`` apart)."""

    xy: np.ndarray  # (N, 2)
    grid_length: float
    sigma_m: float
    weave_m: float
    detour_scale: float = 0.0  # the share of the drawn detours' offsets the path kept (1: all, 0: none)


def plan_path(
    grid: OccupancyGrid,
    parent: np.ndarray,
    goal: int,
    smoothing_m: float,
    weave_amplitude: float = 0.0,
    weave_period: float = 6.0,
    phase: float = 0.0,
    start_xy: tuple[float, float] | None = None,
    detours: list[Detour] | None = None,
) -> PlannedPath | None:
    """Path from the tree's root to ``goal``: shortcut, smoothed, woven, detoured, checked.

    Where a version scrapes something, the detours shrink (to half, then none)
    before the weave and the smoothing do. Returns None when even the
    least-smoothed version fails the exact check (the caller then picks
    another goal).
    """
    cfg = grid.cfg
    world = grid.world
    cells = cell_path(parent, goal)
    pts = grid.centres(np.array(cells))
    if start_xy is not None:
        pts[0] = start_xy
    poly = shortcut(grid, pts)
    dense = resample(poly, cfg.path_ds_m)
    need = grid.radius + cfg.final_clearance_m
    length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
    for sigma in (smoothing_m, smoothing_m * 0.5, smoothing_m * 0.25, 0.1):
        sm = gaussian_smooth(dense, sigma, cfg.path_ds_m)
        for amp in ((weave_amplitude, weave_amplitude * 0.5, 0.0) if weave_amplitude > 0 else (0.0,)):
            woven = add_weave(sm, amp, weave_period, phase)
            for scale in (1.0, 0.5, 0.0) if detours else (0.0,):
                cand = resample(add_detours(woven, detours or [], scale), cfg.path_ds_m)
                if world.clearance(cand[:, 0], cand[:, 1]).min() >= need:
                    return PlannedPath(xy=cand, grid_length=length, sigma_m=sigma, weave_m=amp, detour_scale=scale)
    return None
