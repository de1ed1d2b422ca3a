"""The Poincare ball of curvature -c: projection, distance, Karcher mean.

A thin layer over ``geoopt.PoincareBall`` that writes out the HyperDCM
paper's formulas (its Poincaré mapping and the memory's distances and
centres) and computes them in float64:

* ``project``: phi(z) = tanh(sqrt(c)|z|) z / (sqrt(c)(|z| + eps)), the map of
  a Euclidean embedding into the ball (geoopt's ``expmap0`` up to eps).
* ``dist``: d_H(u, v) = (1/sqrt(c)) arcosh(1 + 2c|u-v|^2 / ((1-c|u|^2)(1-c|v|^2))).
* ``karcher_mean``: argmin_y sum_i w_i d_H(y, x_i)^2 by the step-free
  fixed-point iteration of Lou et al. 2020 ("Differentiating through the
  Frechet mean"), which needs no learning rate and converges in a few
  dozen iterations even for spread-out or near-boundary points.

Everything returns float64 tensors. ``dist_array`` and ``karcher_mean``
(``karcher_mean_array``, ``karcher_means_array`` for several groups at once)
compute in NumPy float64: the cluster memory calls them on about a thousand
points per training step, where torch's per-operation overhead was most of
the cost (measured in ``benchmarks/bench_train.py``).
``dist`` stays in torch, differentiable. Callers that store float32 should keep
points well inside ``float32_safe_norm(c)``: geoopt clamps float32 points at
norm (1 - 4e-3)/sqrt(c), where every distance saturates near 6.2/sqrt(c).
"""

from __future__ import annotations

import math
from typing import Any

import geoopt
import numpy as np
import torch
from torch import Tensor

# geoopt's boundary margins (PoincareBall.projx): float32 points are capped at
# norm (1 - 4e-3)/sqrt(c), float64 ones at (1 - 1e-5)/sqrt(c).
_GEOOPT_EPS = {torch.float32: 4e-3, torch.float64: 1e-5}


def float32_safe_norm(c: float) -> float:
    """The largest Euclidean norm that a float32 ball point keeps under geoopt."""
    return (1.0 - _GEOOPT_EPS[torch.float32]) / math.sqrt(c)


def _arcosh1p(delta: Any, xp: Any = np) -> Any:
    """arcosh(1 + delta) without the cancellation of acosh near 1 (``xp``: numpy or torch)."""
    return xp.log1p(delta + xp.sqrt(delta * (delta + 2.0)))


def _dist(u: Any, v: Any, c: float, xp: Any) -> Any:
    num = 2.0 * c * ((u - v) ** 2).sum(-1)
    den = (1.0 - c * (u**2).sum(-1)) * (1.0 - c * (v**2).sum(-1))
    return _arcosh1p(num / den, xp) / math.sqrt(c)  # paper Eq. d_H (arcosh form), curvature c


def _f64(x: Any) -> Tensor:
    return torch.as_tensor(x, dtype=torch.float64)


def _a64(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().to(torch.float64).cpu().numpy()
    return np.asarray(x, dtype=np.float64)


class PoincareBall:
    """The ball {x : c|x|^2 < 1} with curvature -c (c > 0), in float64."""

    def __init__(self, c: float = 1.0, eps: float = 1e-6) -> None:
        if not c > 0:
            raise ValueError(f"curvature c must be > 0 (got {c})")
        self.c = float(c)
        self.eps = float(eps)  # the paper's epsilon in phi
        # c as a float64 tensor: geoopt stores a Python float as float32, which costs
        # ~1e-8 relative error in every float64 formula that uses sqrt(c)
        self.manifold = geoopt.PoincareBall(c=torch.tensor(self.c, dtype=torch.float64))

    # ---- projection ------------------------------------------------------
    def project(self, z: Any) -> Tensor:
        """phi(z) for each row of ``z`` (..., D); then geoopt's float64 boundary clamp."""
        z = _f64(z)
        sc = math.sqrt(self.c)
        n = z.norm(dim=-1, keepdim=True)
        x = torch.tanh(sc * n) * z / (sc * (n + self.eps))  # the paper's Poincaré mapping phi(z)
        return self.manifold.projx(x)

    def radius(self, x: Any) -> Tensor:
        """d_H(0, x) = (2/sqrt(c)) artanh(sqrt(c)|x|); equals 2|z| for x = phi(z) (eps -> 0)."""
        sc = math.sqrt(self.c)
        return 2.0 / sc * torch.atanh(sc * _f64(x).norm(dim=-1))

    # ---- distance ----------------------------------------------------------
    def dist(self, u: Any, v: Any) -> Tensor:
        """Geodesic distance between rows of ``u`` and ``v`` (broadcasting), float64, differentiable."""
        return _dist(_f64(u), _f64(v), self.c, torch)

    def dist_array(self, u: Any, v: Any) -> np.ndarray:
        """:meth:`dist` in NumPy (no autograd, no per-op overhead)."""
        return np.asarray(_dist(_a64(u), _a64(v), self.c, np))

    def pairwise_dist(self, x: Any, y: Any | None = None) -> Tensor:
        """(N, M) matrix of d_H between the rows of ``x`` (N, D) and ``y`` (M, D)."""
        x = _f64(x)
        y = x if y is None else _f64(y)
        return self.dist(x[:, None, :], y[None, :, :])

    # ---- Karcher (Frechet) mean ---------------------------------------------
    def karcher_mean(
        self,
        x: Any,
        weights: Any | None = None,
        max_iter: int = 200,
        tol: float = 1e-12,
        return_iterations: bool = False,
    ) -> Tensor | tuple[Tensor, int]:
        """argmin_y sum_i w_i d_H(y, x_i)^2 of the points ``x`` (N, D); float64.

        Lou et al.'s update, written for the unit ball: points are mapped by
        sqrt(c) (an isometry up to the factor 1/sqrt(c) in every distance,
        which leaves the argmin unchanged) and the result is mapped back.
        """
        out, it = self.karcher_mean_array(x, weights, max_iter, tol)
        return (torch.from_numpy(out), it) if return_iterations else torch.from_numpy(out)

    def karcher_mean_array(self, x: Any, weights: Any | None = None, max_iter: int = 200, tol: float = 1e-12) -> tuple[np.ndarray, int]:
        """:meth:`karcher_mean` as (NumPy array, iterations used)."""
        x = _a64(x)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"karcher_mean needs a non-empty (N, D) array, got shape {tuple(x.shape)}")
        means, iterations = self.karcher_means_array(x, [x.shape[0]], weights, max_iter, tol)
        return means[0], int(iterations[0])

    def karcher_means_array(
        self, x: Any, sizes: Any, weights: Any | None = None, max_iter: int = 200, tol: float = 1e-12
    ) -> tuple[np.ndarray, np.ndarray]:
        """The Karcher means of groups of consecutive rows of ``x`` (N, D): (G, D) means, (G,) iterations used.

        ``sizes`` (G,) are the groups' row counts, each >= 1, summing to N. All groups
        iterate together, each until its own step is below ``tol``: the cluster memory
        refreshes several clusters per training step, and the per-group NumPy calls
        cost more than the arithmetic (see benchmarks/bench_train.py).
        """
        x = _a64(x)
        sizes = np.asarray(sizes, dtype=np.int64)
        if x.ndim != 2 or x.shape[0] == 0 or sizes.ndim != 1 or bool((sizes < 1).any()) or int(sizes.sum()) != x.shape[0]:
            raise ValueError(f"karcher_means needs a non-empty (N, D) array and group sizes >= 1 summing to N, got {tuple(x.shape)} and {sizes.tolist()}")
        w = np.ones(x.shape[0]) if weights is None else _a64(weights)
        starts = np.cumsum(sizes) - sizes
        if w.shape != (x.shape[0],) or bool((w < 0).any()) or not bool((np.add.reduceat(w, starts) > 0).all()):
            raise ValueError("weights must be (N,), non-negative, with a positive sum in every group")
        sc = math.sqrt(self.c)
        p = x * sc if sc != 1.0 else x  # points of the unit ball
        p_sq = (p**2).sum(-1)
        if bool((p_sq >= 1.0).any()):
            raise ValueError("karcher_mean: a point lies on or outside the ball's boundary")
        spans = [slice(a, a + n) for a, n in zip(starts.tolist(), sizes.tolist())]
        mu = np.stack([w[g] @ p[g] for g in spans]) / np.add.reduceat(w, starts)[:, None]  # Euclidean means: inside the ball, a good start
        w_in = w / (1.0 - p_sq)  # the part of Lou's weight that does not move with mu
        lift = 1.0 + p_sq
        pm = np.empty(x.shape[0])
        iterations = np.zeros(len(sizes), dtype=np.int64)
        active = np.ones(len(sizes), dtype=bool)
        for it in range(1, max_iter + 1):
            for g, m in zip(spans, mu):
                pm[g] = p[g] @ m
            mu_sq = np.repeat((mu**2).sum(-1), sizes)
            # |p - mu|^2 expanded: a matrix-vector product instead of an (N, D) difference; its rounding
            # moves the mean by ~1e-16
            y = np.maximum(p_sq - 2.0 * pm + mu_sq, 0.0) / ((1.0 - p_sq) * (1.0 - mu_sq))
            alpha = w_in * _lou_g(y)
            b = np.stack([alpha[g] @ p[g] for g in spans])
            s = np.add.reduceat(alpha * lift, starts)
            # Lou et al. (2020), Frechet mean in the ball: mu = (s - sqrt(s^2 - 4|b|^2)) / (2|b|^2) * b,
            # written as 2 b / (s + sqrt(s^2 - 4|b|^2)) so that |b| -> 0 stays exact.
            new = 2.0 * b / (s + np.sqrt(np.maximum(s * s - 4.0 * (b**2).sum(-1), 0.0)))[:, None]
            step = np.linalg.norm(new - mu, axis=-1)
            mu[active] = new[active]
            iterations[active] = it
            active &= ~(step < tol)
            if not active.any():
                break
        return mu / sc, iterations

    def karcher_objective(self, y: Any, x: Any, weights: Any | None = None) -> Tensor:
        """sum_i w_i d_H(y, x_i)^2, the quantity the Karcher mean minimises."""
        d = self.dist(_f64(y)[None, :], _f64(x))
        w = torch.ones_like(d) if weights is None else _f64(weights)
        return (w * d**2).sum()

    # ---- geoopt passthroughs used by plots and the memory -------------------
    def mobius_add(self, x: Any, y: Any) -> Tensor:
        return self.manifold.mobius_add(_f64(x), _f64(y))

    def logmap0(self, x: Any) -> Tensor:
        return self.manifold.logmap0(_f64(x))

    def expmap0(self, u: Any) -> Tensor:
        return self.manifold.expmap0(_f64(u))


def _lou_g(y: np.ndarray) -> np.ndarray:
    """g(y) = 2 arcosh(1 + 2y) / sqrt(y^2 + y), with its limit g(0) = 4."""
    s = np.sqrt(y * y + y)
    safe = np.where(s > 0, s, 1.0)
    # arcosh(1+2y) = log1p(2y + 2 sqrt(y^2+y)); for y < 1e-12 the series 4 - 8y/3 is exact to float64
    g = 2.0 * np.log1p(2.0 * y + 2.0 * s) / safe
    return np.where(y > 1e-12, g, 4.0 - 8.0 * y / 3.0)
