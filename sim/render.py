"""First-person RGB camera: a column ray caster in vectorised numpy.

Why a ray caster and not a mesh renderer: the world is 2.5-D (vertical walls,
upright boxes and cylinders), so one ray per image column finds every wall
and object hit, and each hit becomes a vertical run of pixels. Perspective,
occlusion (a per-pixel depth buffer), top faces of objects below the camera,
textured floors and ceilings, and distance shading all follow from closed-form
expressions per row or column. No OpenGL, no GPU, a few milliseconds a frame.

Camera pitch is modelled by shearing the image vertically (the horizon moves,
vertical edges stay vertical): exact enough for learning, and it keeps every
pass separable into rows x columns.

All shading multiplies brightness only, so each object keeps the hue and
saturation of its category colour (the colour-segmentation captioner relies
on that).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sim.catalog import category

if TYPE_CHECKING:
    from sim.world import World

#: Direction of the (fixed) key light in the floor plane; faces turned toward
#: it are brighter, which gives boxes readable corners.
_LIGHT = np.array([0.6, 0.8])
#: An object needs this many pixels in the image to count as visible.
MIN_VISIBLE_PIXELS = 4


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera on the robot.

    ``fov_deg`` is the horizontal field of view; ``pitch_deg`` > 0 looks down;
    ``yaw_offset_deg`` > 0 turns the camera left of the robot's heading.
    """

    width: int = 160
    height: int = 120
    fov_deg: float = 90.0
    height_m: float = 0.5
    pitch_deg: float = 0.0
    yaw_offset_deg: float = 0.0
    max_range_m: float = 80.0

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16:
            raise ValueError(f"image size {self.width}x{self.height} is too small (min 16x16)")
        if not 20.0 <= self.fov_deg <= 170.0:
            raise ValueError(f"fov_deg {self.fov_deg} outside 20..170")

    @property
    def focal_px(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def horizon_row(self) -> float:
        """Image row (fractional, 0 = top) where the horizon projects."""
        return self.height / 2.0 - self.focal_px * math.tan(math.radians(self.pitch_deg))


@dataclass(frozen=True)
class VisibleObject:
    """Ground truth about one object the camera sees.

    ``bearing`` (rad, > 0 to the left) and ``distance`` (m, horizontal) are
    from the camera to the object's centre, in the camera's frame (mount yaw
    offset included). ``bbox`` is (x0, y0, x1, y1), inclusive pixel indices,
    x = column.
    """

    index: int
    id: str
    category: str
    colour: str
    room: str
    bearing: float
    distance: float
    bbox: tuple[int, int, int, int]
    pixels: int


@dataclass
class Observation:
    """One render: the image and what produced each pixel."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    ids: np.ndarray  # (H, W) int16, index into world.objects, -1 for background
    depth: np.ndarray  # (H, W) float32 forward depth in metres, inf for sky
    visible: list[VisibleObject]


_NOISE = np.random.default_rng(12345).random(4096).astype(np.float64)


def _hash2(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Deterministic value noise in [0, 1) from integer lattice coordinates (given as floats)."""
    h = (i.astype(np.int64) * 73856093) ^ (j.astype(np.int64) * 19349663)
    return _NOISE[h & 4095]


def _frac(a: np.ndarray, period: float) -> np.ndarray:
    """Position within the period, in [0, 1) (cheaper than np.mod on floats)."""
    q = a * (1.0 / period)
    return q - np.floor(q)


def floor_pattern(kind: str, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Brightness factor of a floor/ceiling texture at world points (x, y)."""
    if kind == "checker":
        return 1.0 - 0.14 * ((np.floor(x * (1 / 0.6)) + np.floor(y * (1 / 0.6))) % 2.0)
    if kind == "tiles":
        return np.where((_frac(x, 0.5) < 0.07) | (_frac(y, 0.5) < 0.07), 0.72, 1.0)
    if kind == "planks":
        row = np.floor(y * 5.0)
        fx = (x + row * 0.37) * (1 / 1.3)
        board = np.floor(fx)
        return np.where(fx - board < 0.025, 0.75, 0.88 + 0.2 * _hash2(row, board))
    if kind == "mowed":
        return 1.0 + 0.12 * ((np.floor(x * (1 / 1.6)) % 2.0) - 0.5)
    if kind == "gravel":
        return 0.9 + 0.2 * _hash2(np.floor(x * (1 / 0.12)), np.floor(y * (1 / 0.12)))
    if kind == "lanes":
        fy = _frac(y, 6.0)
        seam = (_frac(x, 4.0) < 0.0125) | (fy < 0.0083)
        line = np.abs(fy - 0.5) < 0.0117
        return np.where(line, 1.7, np.where(seam, 0.8, 1.0))
    if kind == "road":
        fx, fy = _frac(x, 10.0), _frac(y, 10.0)
        dash_x = (np.abs(fy - 0.5) < 0.008) & (_frac(x, 3.0) < 0.5)
        dash_y = (np.abs(fx - 0.5) < 0.008) & (_frac(y, 3.0) < 0.5)
        return np.where(dash_x | dash_y, 2.4, 0.95 + 0.1 * _hash2(np.floor(x * (1 / 0.3)), np.floor(y * (1 / 0.3))))
    if kind == "panels":
        fx, fy = _frac(x, 1.2), _frac(y, 1.2)
        light = (np.abs(fx - 0.5) < 0.25) & (np.abs(fy - 0.5) < 0.25)
        seam = (fx < 0.033) | (fy < 0.033)
        return np.where(light, 1.08, np.where(seam, 0.8, 0.95))
    if kind == "beams":
        return np.where(_frac(x, 3.0) < 0.117, 0.55, 1.0)
    return np.ones_like(x)


def wall_pattern(kind: str, u: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Brightness factor of a wall texture; ``u`` (1, C) along the wall, ``z`` (H, C) height in m."""
    base = np.where(z < 0.1, 0.7, 1.0)  # a skirting board grounds walls visually
    if kind == "panels":
        return base * np.where(_frac(u, 1.2) < 0.033, 0.78, 1.0)
    if kind == "corrugated":
        return base * (0.9 + 0.1 * np.cos(u * (2 * np.pi / 0.25)))
    if kind == "hedge":
        return 0.8 + 0.35 * _hash2(np.floor(u * (1 / 0.18)) + 0 * z, np.floor(z * (1 / 0.15)))
    if kind == "brick":
        row = np.floor(z * 4.0)
        odd = row - 2.0 * np.floor(row * 0.5)
        fu = (u + 0.3 * odd) * (1 / 0.6)
        brick = np.floor(fu)
        mortar = (fu - brick < 0.067) | (z * 4.0 - row < 0.12)
        return np.where(mortar, 1.25, 0.95 + 0.1 * _hash2(row, brick))
    if kind == "windows":
        fu = _frac(u, 3.0)
        fz = _frac(z, 3.0)
        window = (np.abs(fu - 0.5) < 0.233) & (fz > 0.333) & (fz < 0.767) & (z > 2.5)
        return np.where(window, 0.45, base)
    return base


class Renderer:
    """Renders a :class:`~sim.world.World` through a :class:`CameraSpec`.

    Everything that does not depend on the pose (row and column rays, sky
    gradient, per-row floor depth, wall and object arrays, zone raster) is
    computed once here; :meth:`observe` then costs a handful of array
    operations per frame plus a short loop over the objects actually hit.
    """

    def __init__(self, world: World, camera: CameraSpec) -> None:
        self.world = world
        self.cam = camera
        th = world.theme
        W, H = camera.width, camera.height
        self.W, self.H = W, H
        self.f = camera.focal_px
        self.vh = camera.horizon_row
        self.cam_h = camera.height_m
        self.yaw_off = math.radians(camera.yaw_offset_deg)
        self.fade = th.fade_m
        self.tan_half = math.tan(math.radians(camera.fov_deg) / 2.0)

        # per column: left-offset of the (unnormalised) ray, forward component 1
        self.a_col = (W / 2.0 - (np.arange(W) + 0.5)) / self.f
        self.rc = np.arange(H, dtype=np.float64) + 0.5  # row centres
        dv = self.rc - self.vh
        self.dv = dv
        self.rc32 = self.rc.astype(np.float32)
        self.dv32 = dv.astype(np.float32)

        # background: sky gradient or ceiling, and floor rows
        self.floor_rows = np.nonzero(dv > 1e-6)[0]
        self.upper_rows = np.nonzero(dv <= 1e-6)[0]
        bg = np.zeros((H, W, 3), dtype=np.float32)
        depth0 = np.full((H, W), np.inf, dtype=np.float64)
        self.floor_depth = self.f * self.cam_h / dv[self.floor_rows]
        depth0[self.floor_rows, :] = self.floor_depth[:, None]
        self.ceiling = th.ceiling_rgb is not None
        if self.ceiling:
            up = np.maximum(-dv[self.upper_rows], 1e-6)
            self.ceil_depth = self.f * max(th.ceiling_height_m - self.cam_h, 0.05) / up
            depth0[self.upper_rows, :] = self.ceil_depth[:, None]
        else:
            elev = np.arctan2(-dv[self.upper_rows], self.f)  # radians above the horizon
            w = np.clip(elev / math.radians(50.0), 0.0, 1.0)[:, None]
            top, hor = np.array(th.sky_top_rgb, np.float32), np.array(th.sky_horizon_rgb, np.float32)
            bg[self.upper_rows, :, :] = (hor * (1 - w) + top * w)[:, None, :]
        self.bg = bg
        self.depth0 = depth0
        # textures fade to their mean far away (limits aliasing shimmer)
        self.floor_atten = np.exp(-self.floor_depth / (0.8 * self.fade)).astype(np.float32)[:, None]
        self.floor_depth32 = self.floor_depth.astype(np.float32)
        if self.ceiling:
            self.ceil_atten = np.exp(-self.ceil_depth / (0.8 * self.fade)).astype(np.float32)[:, None]

        # zones rasterised at 0.25 m for floor colour lookup
        x0, y0, x1, y1 = world.bounds
        self.zres = 0.25
        nx, ny = int(math.ceil((x1 - x0) / self.zres)) + 1, int(math.ceil((y1 - y0) / self.zres)) + 1
        grid = np.zeros((ny, nx), dtype=np.int16)
        gx = x0 + (np.arange(nx) + 0.5) * self.zres
        gy = y0 + (np.arange(ny) + 0.5) * self.zres
        for zi, z in enumerate(world.zones):
            ix = (gx >= z.x0) & (gx <= z.x1)
            iy = (gy >= z.y0) & (gy <= z.y1)
            grid[np.ix_(iy, ix)] = zi
        self.zone_grid = grid
        self.zone_origin = (x0, y0)
        self.zone_rgb = np.array([z.rgb for z in world.zones] or [th.floor_rgbs[0]], dtype=np.float32)
        patterns = sorted({z.pattern for z in world.zones} or {th.floor_pattern})
        self.patterns = patterns
        self.zone_pat = np.array([patterns.index(z.pattern) for z in world.zones] or [0], dtype=np.int16)

        # walls
        walls = world.walls
        self.wp0 = np.array([[w.x0, w.y0] for w in walls], dtype=np.float64).reshape(-1, 2)
        self.we = np.array([[w.x1 - w.x0, w.y1 - w.y0] for w in walls], dtype=np.float64).reshape(-1, 2)
        self.wlen = np.hypot(self.we[:, 0], self.we[:, 1])
        self.wh = np.array([w.height for w in walls], dtype=np.float64)
        self.wrgb = np.array([w.rgb for w in walls], dtype=np.float32).reshape(-1, 3)
        styles = sorted({w.style for w in walls})
        self.wstyles = styles
        self.wstyle = np.array([styles.index(w.style) for w in walls], dtype=np.int16)
        # unit normals (either side; oriented toward the camera per frame)
        nrm = np.stack([-self.we[:, 1], self.we[:, 0]], axis=1) / np.maximum(self.wlen, 1e-9)[:, None]
        self.wn = nrm

        # objects
        objs = world.objects
        self.n_obj = len(objs)
        cats = [category(o.category) for o in objs]
        self.oc = np.array([[o.x, o.y] for o in objs], dtype=np.float64).reshape(-1, 2)
        self.oyaw = np.array([o.yaw for o in objs], dtype=np.float64)
        self.ohx = np.array([c.width / 2 for c in cats], dtype=np.float64)
        self.ohy = np.array([c.depth / 2 for c in cats], dtype=np.float64)
        self.oz0 = np.array([o.z0 for o in objs], dtype=np.float64)
        self.oz1 = np.array([o.z0 + c.height for o, c in zip(objs, cats)], dtype=np.float64)
        self.orgb = np.array([c.rgb for c in cats], dtype=np.float32).reshape(-1, 3)
        self.ocyl = np.array([c.shape == "cylinder" for c in cats], dtype=bool)
        self.orad = np.hypot(self.ohx, self.ohy)

    # ------------------------------------------------------------------ passes
    def _rays(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray, float, float]:
        th = yaw + self.yaw_off
        c, s = math.cos(th), math.sin(th)
        dx = c - self.a_col * s
        dy = s + self.a_col * c
        return dx, dy, c, s

    def _floor(self, img: np.ndarray, x: float, y: float, dx: np.ndarray, dy: np.ndarray) -> None:
        rows = self.floor_rows
        if rows.size == 0:
            return
        fd = self.floor_depth32[:, None]
        X = np.float32(x) + fd * dx.astype(np.float32)[None, :]
        Y = np.float32(y) + fd * dy.astype(np.float32)[None, :]
        ox, oy = self.zone_origin
        gh, gw = self.zone_grid.shape
        inv = np.float32(1.0 / self.zres)
        ix = np.clip(((X - np.float32(ox)) * inv).astype(np.int32), 0, gw - 1)
        iy = np.clip(((Y - np.float32(oy)) * inv).astype(np.int32), 0, gh - 1)
        zi = self.zone_grid[iy, ix]
        rgb = self.zone_rgb[zi]
        if len(self.patterns) == 1:
            fac = floor_pattern(self.patterns[0], X, Y)
        else:
            pid = self.zone_pat[zi]
            fac = np.ones_like(X)
            for k, kind in enumerate(self.patterns):
                m = pid == k
                if m.any():
                    fac[m] = floor_pattern(kind, X[m], Y[m])
        fac = (1.0 + (fac - 1.0) * self.floor_atten).astype(np.float32)
        img[rows[0] : rows[-1] + 1] = rgb * fac[..., None]

    def _ceiling(self, img: np.ndarray, x: float, y: float, dx: np.ndarray, dy: np.ndarray) -> None:
        rows = self.upper_rows
        if not self.ceiling or rows.size == 0:
            return
        cd = self.ceil_depth.astype(np.float32)[:, None]
        X = np.float32(x) + cd * dx.astype(np.float32)[None, :]
        Y = np.float32(y) + cd * dy.astype(np.float32)[None, :]
        fac = floor_pattern(self.world.theme.ceiling_pattern, X, Y)
        fac = 1.0 + (fac - 1.0) * self.ceil_atten
        rgb = np.array(self.world.theme.ceiling_rgb, dtype=np.float32)
        img[rows[0] : rows[-1] + 1] = rgb[None, None, :] * fac[..., None].astype(np.float32)

    def _walls(
        self, img: np.ndarray, depth: np.ndarray, x: float, y: float, dx: np.ndarray, dy: np.ndarray
    ) -> np.ndarray:
        """Draw the nearest wall of every column; returns its depth per column (inf: none)."""
        W = self.W
        if self.wp0.shape[0] == 0:
            return np.full(W, np.inf)
        ex, ey = self.we[:, 0][None, :], self.we[:, 1][None, :]
        wx, wy = (self.wp0[:, 0] - x)[None, :], (self.wp0[:, 1] - y)[None, :]
        dxc, dyc = dx[:, None], dy[:, None]
        den = dxc * ey - dyc * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (wx * ey - wy * ex) / den
            u = (wx * dyc - wy * dxc) / den
        ok = (np.abs(den) > 1e-12) & (u >= 0.0) & (u <= 1.0) & (t > 1e-4)
        t = np.where(ok, t, np.inf)
        k = np.argmin(t, axis=1)
        cols = np.arange(W)
        tw = t[cols, k]
        hit = np.isfinite(tw)
        if not hit.any():
            return tw
        tws = np.where(hit, tw, 1.0)
        um = u[cols, k] * self.wlen[k]
        top = self.vh + self.f * (self.cam_h - self.wh[k]) / tws
        bot = self.vh + self.f * self.cam_h / tws
        rr = self.rc32[:, None]
        mask = (rr >= top.astype(np.float32)[None, :]) & (rr < bot.astype(np.float32)[None, :]) & hit[None, :]
        z = np.float32(self.cam_h) - self.dv32[:, None] * (tws / self.f).astype(np.float32)[None, :]
        # face shading: normal toward the camera, lit by the key light
        n = self.wn[k]
        sgn = np.where(n[:, 0] * dx + n[:, 1] * dy > 0, -1.0, 1.0)
        lam = sgn * (n[:, 0] * _LIGHT[0] + n[:, 1] * _LIGHT[1])
        face = (0.78 + 0.22 * lam).astype(np.float32)
        fac = np.ones_like(z)
        styles = self.wstyle[k]
        for si, kind in enumerate(self.wstyles):
            cm = styles == si
            if cm.any():
                fac[:, cm] = wall_pattern(kind, um[cm].astype(np.float32)[None, :], z[:, cm])
        col = self.wrgb[k][None, :, :] * (fac * face[None, :])[..., None]
        np.copyto(img, col, where=mask[..., None])
        np.copyto(depth, np.broadcast_to(tws[None, :], depth.shape), where=mask)
        return tw

    def _object_hits(
        self, x: float, y: float, dx: np.ndarray, dy: np.ndarray, fwd: tuple[float, float], tw: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Ray/object intersections for the objects that can be in view.

        Returns (index (K,), t_in (W, K), t_out (W, K), face shade (W, K), hit (W, K)).
        """
        W = self.W
        empty = np.zeros((W, 0))
        if self.n_obj == 0:
            return np.zeros(0, np.int64), empty, empty, empty, empty.astype(bool)
        relx, rely = self.oc[:, 0] - x, self.oc[:, 1] - y
        fo = relx * fwd[0] + rely * fwd[1]
        lo = -relx * fwd[1] + rely * fwd[0]
        R = self.orad
        keep = (fo + R > 0.05) & (fo - R < self.cam.max_range_m) & (np.abs(lo) - R <= (np.maximum(fo, 0) + R) * self.tan_half)
        idx = np.nonzero(keep)[0]
        if idx.size == 0:
            return idx, empty, empty, empty, empty.astype(bool)
        K = idx.size
        t_in = np.full((W, K), np.inf)
        t_out = np.full((W, K), np.inf)
        shade = np.ones((W, K))
        dxc, dyc = dx[:, None], dy[:, None]
        lx, ly = _LIGHT

        box = ~self.ocyl[idx]
        if box.any():
            bi = idx[box]
            c, s = np.cos(self.oyaw[bi]), np.sin(self.oyaw[bi])
            ox, oy = x - self.oc[bi, 0], y - self.oc[bi, 1]
            pox, poy = c * ox + s * oy, -s * ox + c * oy  # camera in box frame
            pdx = c[None, :] * dxc + s[None, :] * dyc
            pdy = -s[None, :] * dxc + c[None, :] * dyc
            pdx = np.where(np.abs(pdx) < 1e-12, 1e-12, pdx)
            pdy = np.where(np.abs(pdy) < 1e-12, 1e-12, pdy)
            hx, hy = self.ohx[bi][None, :], self.ohy[bi][None, :]
            ax1, ax2 = (-hx - pox) / pdx, (hx - pox) / pdx
            ay1, ay2 = (-hy - poy) / pdy, (hy - poy) / pdy
            tminx, tmaxx = np.minimum(ax1, ax2), np.maximum(ax1, ax2)
            tminy, tmaxy = np.minimum(ay1, ay2), np.maximum(ay1, ay2)
            ti = np.maximum(tminx, tminy)
            to = np.minimum(tmaxx, tmaxy)
            ok = (ti < to) & (ti > 1e-3)
            xface = tminx > tminy
            # entering face normal in world coordinates
            sx = -np.sign(pdx)
            sy = -np.sign(pdy)
            nx = np.where(xface, sx * c[None, :], -sy * s[None, :])
            ny = np.where(xface, sx * s[None, :], sy * c[None, :])
            t_in[:, box] = np.where(ok, ti, np.inf)
            t_out[:, box] = np.where(ok, to, np.inf)
            shade[:, box] = 0.72 + 0.28 * (nx * lx + ny * ly)
        cyl = ~box
        if cyl.any():
            ci = idx[cyl]
            ox, oy = (x - self.oc[ci, 0])[None, :], (y - self.oc[ci, 1])[None, :]
            r = self.ohx[ci][None, :]
            a = (dx * dx + dy * dy)[:, None]
            b = 2.0 * (ox * dxc + oy * dyc)
            cc = ox * ox + oy * oy - r * r
            disc = b * b - 4.0 * a * cc
            sq = np.sqrt(np.maximum(disc, 0.0))
            ti = (-b - sq) / (2.0 * a)
            to = (-b + sq) / (2.0 * a)
            ok = (disc > 0) & (ti > 1e-3)
            px, py = ox + ti * dxc, oy + ti * dyc
            lam = (px * lx + py * ly) / r
            t_in[:, cyl] = np.where(ok, ti, np.inf)
            t_out[:, cyl] = np.where(ok, to, np.inf)
            shade[:, cyl] = 0.72 + 0.28 * lam
        hit = np.isfinite(t_in) & (t_in < tw[:, None])
        return idx, t_in, t_out, shade, hit

    def _objects(
        self, img: np.ndarray, depth: np.ndarray, ids: np.ndarray, hits: tuple[np.ndarray, ...]
    ) -> None:
        idx, t_in, t_out, shade, hit = hits
        H, f, vh, ch = self.H, self.f, self.vh, self.cam_h
        for j in np.nonzero(hit.any(axis=0))[0]:
            k = int(idx[j])
            cols = np.nonzero(hit[:, j])[0]
            c0, c1 = int(cols[0]), int(cols[-1]) + 1
            hk = hit[c0:c1, j]
            ti = np.where(hk, t_in[c0:c1, j], 1.0)
            to = np.where(hk, np.minimum(t_out[c0:c1, j], 1e6), 1.0)
            z0, z1 = self.oz0[k], self.oz1[k]
            top_f = vh + f * (ch - z1) / ti
            bot_f = vh + f * (ch - z0) / ti
            top = np.minimum(top_f, vh + f * (ch - z1) / to)
            bot = np.maximum(bot_f, vh + f * (ch - z0) / to)
            r0 = int(np.clip(np.floor(top[hk].min()), 0, H))
            r1 = int(np.clip(np.ceil(bot[hk].max()) + 1, 0, H))
            if r1 <= r0:
                continue
            rr = self.rc[r0:r1][:, None]
            span = (rr >= top[None, :]) & (rr < bot[None, :]) & hk[None, :]
            dpx = np.broadcast_to(ti[None, :], span.shape).copy()
            fac = np.broadcast_to(shade[c0:c1, j][None, :], span.shape).copy()
            dvr = rr - vh
            if ch > z1:  # top face visible above the front face
                tf = rr < top_f[None, :]
                with np.errstate(divide="ignore", invalid="ignore"):
                    dtop = f * (ch - z1) / dvr
                dpx = np.where(tf, np.broadcast_to(dtop, span.shape), dpx)
                fac = np.where(tf, 1.0, fac)
            if ch < z0:  # bottom face visible below the front face
                bf = rr >= bot_f[None, :]
                with np.errstate(divide="ignore", invalid="ignore"):
                    dbot = f * (z0 - ch) / (-dvr)
                dpx = np.where(bf, np.broadcast_to(dbot, span.shape), dpx)
                fac = np.where(bf, 0.5, fac)
            dsub = depth[r0:r1, c0:c1]
            draw = span & (dpx < dsub)
            if not draw.any():
                continue
            isub = img[r0:r1, c0:c1]
            isub[draw] = self.orgb[k][None, :] * fac[draw][:, None].astype(np.float32)
            dsub[draw] = dpx[draw]
            ids[r0:r1, c0:c1][draw] = k

    # ------------------------------------------------------------------ public
    def observe(self, x: float, y: float, yaw: float, with_visible: bool = True) -> Observation:
        """Render the view of a robot at (x, y) heading ``yaw`` (camera offset added)."""
        dx, dy, c, s = self._rays(x, y, yaw)
        img = self.bg.copy()
        depth = self.depth0.copy()
        ids = np.full((self.H, self.W), -1, dtype=np.int16)
        self._floor(img, x, y, dx, dy)
        self._ceiling(img, x, y, dx, dy)
        tw = self._walls(img, depth, x, y, dx, dy)
        hits = self._object_hits(x, y, dx, dy, (c, s), tw)
        self._objects(img, depth, ids, hits)
        fin = np.isfinite(depth)
        dist = np.where(fin, 0.35 + 0.65 * np.exp(-np.where(fin, depth, 0.0) / self.fade), 1.0)
        out = img * dist[..., None].astype(np.float32)
        image = np.clip(out + 0.5, 0, 255).astype(np.uint8)
        visible = self._visible(ids, x, y, c, s) if with_visible else []
        return Observation(image=image, ids=ids, depth=depth.astype(np.float32), visible=visible)

    def _visible(self, ids: np.ndarray, x: float, y: float, c: float, s: float) -> list[VisibleObject]:
        if self.n_obj == 0:
            return []
        flat = ids[ids >= 0]
        if flat.size == 0:
            return []
        counts = np.bincount(flat.astype(np.int64), minlength=self.n_obj)
        out: list[VisibleObject] = []
        for k in np.nonzero(counts >= MIN_VISIBLE_PIXELS)[0]:
            k = int(k)
            o = self.world.objects[k]
            m = ids == k
            cols = np.flatnonzero(m.any(axis=0))
            rows = np.flatnonzero(m.any(axis=1))
            relx, rely = o.x - x, o.y - y
            fo = relx * c + rely * s
            lo = -relx * s + rely * c
            cat = category(o.category)
            out.append(
                VisibleObject(
                    index=k,
                    id=o.id,
                    category=o.category,
                    colour=cat.colour_name,
                    room=o.room,
                    bearing=math.atan2(lo, fo),
                    distance=math.hypot(relx, rely),
                    bbox=(int(cols.min()), int(rows.min()), int(cols.max()), int(rows.max())),
                    pixels=int(counts[k]),
                )
            )
        return out
