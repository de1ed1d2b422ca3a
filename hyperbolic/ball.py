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

Everything returns float64 tensors. ``dist_array`` (``dist_array_grouped``
for rows against their group's point) and ``karcher_mean``
(``karcher_mean_array``, ``karcher_means_array`` for several groups at once)
compute in NumPy float64: the cluster memory calls them on about a thousand
points per training step, where torch's per-operation overhead was most of
the cost (measured in ``benchmarks/bench_train.py``). At that size NumPy's
own per-call cost (a few microseconds) still outweighs the arithmetic, so
these keep the number of calls per Lou iteration low.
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
    if xp is torch and delta.requires_grad:
        # sqrt's derivative is infinite at 0, so d(u, u) would back-propagate NaN (0 * inf) even into d^2,
        # whose gradient there is 0; the same values, with delta = 0 kept out of the sqrt
        zero = delta == 0
        safe = torch.where(zero, torch.ones_like(delta), delta)
        return torch.where(zero, torch.zeros_like(delta), torch.log1p(safe + torch.sqrt(safe * (safe + 2.0))))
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

    def dist_array_grouped(self, u: Any, v: Any, sizes: Any) -> np.ndarray:
        """``dist_array(u, np.repeat(v, sizes, axis=0))`` bit for bit: d_H of each row of ``u`` (N, D) to the row of ``v`` (G, D) of its group.

        ``sizes`` (G,) counts the consecutive rows of each group. The same expression, with the
        (N, D) copy of ``v`` and its squared norms per row left out: the cluster memory measures
        every member of the refreshed clusters to its new centre each training step.
        """
        u, v = _a64(u), _a64(v)
        c = self.c
        diff = np.empty_like(u)
        a = 0
        for i, n in enumerate(np.asarray(sizes).tolist()):
            np.subtract(u[a : a + n], v[i], out=diff[a : a + n])
            a += n
        num = 2.0 * c * np.add.reduce(np.square(diff, out=diff), axis=-1)  # x**2 is np.square, .sum np.add.reduce
        den = (1.0 - c * np.add.reduce(np.square(u), axis=-1)) * (1.0 - c * np.add.reduce(np.square(v), axis=-1)).repeat(sizes)
        return _arcosh1p(num / den, np) / math.sqrt(c)  # _dist's d_H, term by term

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
        self, x: Any, sizes: Any, weights: Any | None = None, max_iter: int = 200, tol: float = 1e-12, start: Any | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The Karcher means of groups of consecutive rows of ``x`` (N, D): (G, D) means, (G,) iterations used.

        ``sizes`` (G,) are the groups' row counts, each >= 1, summing to N. All groups
        iterate together, each until its own step is below ``tol``: the cluster memory
        refreshes several clusters per training step, and the per-group NumPy calls
        cost more than the arithmetic (see benchmarks/bench_train.py). The iteration
        starts from the groups' weighted Euclidean means, or from ``start`` (G, D)
        points inside the ball (benchmarks/bench_karcher_starts.py compares starts).
        """
        x = _a64(x)
        sizes = np.asarray(sizes, dtype=np.int64)
        if x.ndim != 2 or x.shape[0] == 0 or sizes.ndim != 1 or len(sizes) == 0 or int(sizes.min()) < 1 or int(sizes.sum()) != x.shape[0]:
            raise ValueError(f"karcher_means needs a non-empty (N, D) array and group sizes >= 1 summing to N, got {tuple(x.shape)} and {sizes.tolist()}")
        starts = np.cumsum(sizes) - sizes
        if weights is None:
            w = np.ones(x.shape[0])
            w_sum = sizes.astype(np.float64)  # a sum of ones is exact
        else:
            w = _a64(weights)
            w_sum = np.add.reduceat(w, starts) if w.shape == (x.shape[0],) else np.zeros(0)
            if w.shape != (x.shape[0],) or bool((w < 0).any()) or not bool((w_sum > 0).all()):
                raise ValueError("weights must be (N,), non-negative, with a positive sum in every group")
        sc = math.sqrt(self.c)
        p = x * sc if sc != 1.0 else x  # points of the unit ball
        p_sq = np.add.reduce(np.square(p), axis=-1)  # (p**2).sum(-1)
        if np.count_nonzero(p_sq >= 1.0):
            raise ValueError("karcher_mean: a point lies on or outside the ball's boundary")
        # the loop is dominated by the per-call cost of NumPy on a few hundred rows, not by the arithmetic:
        # per-group products go into preallocated rows, what does not move with mu is computed once, and
        # ufunc reductions stand in for the ndarray methods (.sum is np.add.reduce, x**2 is np.square) and
        # for .all/.any (np.count_nonzero), which cost several microseconds a call
        spans = list(enumerate(slice(a, a + n) for a, n in zip(starts.tolist(), sizes.tolist())))
        groups = [p[g] for _, g in spans]  # views made once, not per iteration
        n_groups = len(sizes)
        if start is None:
            mu = np.empty((n_groups, x.shape[1]))
            for i, g in spans:
                np.matmul(w[g], groups[i], out=mu[i])
            mu /= w_sum[:, None]  # Euclidean means: inside the ball, a good start
        else:
            mu = _a64(start).reshape(n_groups, x.shape[1]) * sc
            if np.count_nonzero(np.add.reduce(np.square(mu), axis=-1) >= 1.0):
                raise ValueError("karcher_means: a start point lies on or outside the ball's boundary")
        one_minus_p_sq = 1.0 - p_sq
        w_in = w / one_minus_p_sq  # the part of Lou's weight that does not move with mu
        lift = 1.0 + p_sq
        pm = np.empty(x.shape[0])
        pm_groups = [pm[g] for _, g in spans]
        b = np.empty_like(mu)
        iterations = np.zeros(n_groups, dtype=np.int64)
        active = np.ones(n_groups, dtype=bool)
        all_active = True
        for it in range(1, max_iter + 1):
            for i, g in spans:
                np.matmul(groups[i], mu[i], out=pm_groups[i])
            mu_sq = np.add.reduce(np.square(mu), axis=-1).repeat(sizes)  # the method: np.repeat's wrapper costs more than the copy
            # |p - mu|^2 expanded: a matrix-vector product instead of an (N, D) difference; its rounding
            # moves the mean by ~1e-16
            y = np.maximum(p_sq - 2.0 * pm + mu_sq, 0.0) / (one_minus_p_sq * (1.0 - mu_sq))
            alpha = w_in * _lou_g(y)
            for i, g in spans:
                np.matmul(alpha[g], groups[i], out=b[i])
            s = np.add.reduceat(alpha * lift, starts)
            # Lou et al. (2020), Frechet mean in the ball: mu = (s - sqrt(s^2 - 4|b|^2)) / (2|b|^2) * b,
            # written as 2 b / (s + sqrt(s^2 - 4|b|^2)) so that |b| -> 0 stays exact.
            new = 2.0 * b / (s + np.sqrt(np.maximum(s * s - 4.0 * np.add.reduce(np.square(b), axis=-1), 0.0)))[:, None]
            # a group whose step falls below tol keeps its mean and its count from then on
            if all_active:
                iterations[:] = it
                if it == max_iter:  # the last step's size decides nothing
                    mu = new
                    break
                diff = new - mu
                step = np.sqrt(np.add.reduce(np.square(diff), axis=-1))  # np.linalg.norm(new - mu, axis=-1)
                mu = new
                done = step < tol
                if np.count_nonzero(done):
                    active = ~done
                    all_active = False
                    if not np.count_nonzero(active):
                        break
                continue
            iterations[active] = it
            diff = new - mu
            step = np.sqrt(np.add.reduce(np.square(diff), axis=-1))
            mu[active] = new[active]
            active &= ~(step < tol)
            if not np.count_nonzero(active):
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
    far = y > 1e-12
    if np.count_nonzero(far) == len(y):  # the common case: no point at its centre, so neither the guard nor the series is needed
        return 2.0 * np.log1p(2.0 * (y + s)) / s  # 2y + 2s exactly: doubling rounds nothing
    safe = np.where(s > 0, s, 1.0)
    # arcosh(1+2y) = log1p(2y + 2 sqrt(y^2+y)); for y < 1e-12 the series 4 - 8y/3 is exact to float64
    g = 2.0 * np.log1p(2.0 * y + 2.0 * s) / safe
    return np.where(far, g, 4.0 - 8.0 * y / 3.0)
