"""The ball maths against closed forms, geoopt and brute-force minimisation (float64)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hyperbolic import PoincareBall, float32_safe_norm


def _dist_formula(u: list[float], v: list[float], c: float) -> float:
    """The paper's arcosh distance with curvature c, in plain Python floats."""
    duv = sum((a - b) ** 2 for a, b in zip(u, v))
    nu = sum(a * a for a in u)
    nv = sum(b * b for b in v)
    return math.acosh(1.0 + 2.0 * c * duv / ((1.0 - c * nu) * (1.0 - c * nv))) / math.sqrt(c)


@pytest.mark.parametrize("c", [1.0, 0.5, 2.0])
def test_projection_is_the_closed_form(c: float) -> None:
    ball = PoincareBall(c, eps=1e-6)
    z = [[0.6, 0.8, 0.0], [0.01, -0.02, 0.005], [0.0, 0.0, 0.0], [-0.3, 0.2, 0.9]]
    got = ball.project(z)
    assert got.dtype == torch.float64
    for row, x in zip(z, got.tolist()):
        n = math.sqrt(sum(a * a for a in row))
        want = [math.tanh(math.sqrt(c) * n) * a / (math.sqrt(c) * (n + 1e-6)) for a in row]
        assert x == pytest.approx(want, rel=1e-13, abs=1e-15)
    # with eps = 0 it is geoopt's exponential map at the origin
    exact = PoincareBall(c, eps=0.0).project(z[:2] + z[3:])
    ref = ball.manifold.expmap0(torch.tensor(z[:2] + z[3:], dtype=torch.float64))
    assert torch.allclose(exact, ref, rtol=1e-12, atol=0)
    # far out, tanh rounds to 1 and geoopt's float64 clamp holds the point at (1 - 1e-5)/sqrt(c)
    far = ball.project([[30.0, 40.0, 0.0]])
    assert float(far.norm()) == pytest.approx((1 - 1e-5) / math.sqrt(c), rel=1e-12)
    # and the hyperbolic radius of phi(z) is 2|z|
    r = PoincareBall(c, eps=0.0).radius(exact)
    assert r.tolist() == pytest.approx([2 * 1.0, 2 * math.sqrt(0.01**2 + 0.02**2 + 0.005**2), 2 * math.sqrt(0.94)], rel=1e-9)


@pytest.mark.parametrize("c", [1.0, 0.3, 4.0])
def test_distance_is_the_arcosh_formula(c: float) -> None:
    ball = PoincareBall(c)
    rng = np.random.default_rng(1)
    r = 1 / math.sqrt(c)
    for _ in range(20):
        u = rng.normal(size=5)
        v = rng.normal(size=5)
        u = u / np.linalg.norm(u) * r * rng.uniform(0, 0.999)
        v = v / np.linalg.norm(v) * r * rng.uniform(0, 0.999)
        want = _dist_formula(u.tolist(), v.tolist(), c)
        got = float(ball.dist(u, v))
        assert got == pytest.approx(want, rel=1e-11)
        assert float(ball.manifold.dist(torch.tensor(u), torch.tensor(v))) == pytest.approx(want, rel=1e-7)
    # a hand-checked value: c = 1, u = (0.5, 0), v = (0, 0.5): arcosh(1 + 2*0.5/0.5625) = arcosh(25/9)
    assert float(PoincareBall(1.0).dist([0.5, 0.0], [0.0, 0.5])) == pytest.approx(math.acosh(25 / 9), rel=1e-14)


def test_distance_is_accurate_for_close_points_and_near_the_boundary() -> None:
    ball = PoincareBall(1.0)
    x = torch.tensor([0.6, 0.0], dtype=torch.float64)
    d = 1e-9
    # infinitesimally d_H = 2|dx| / (1 - |x|^2): plain acosh(1 + tiny) would lose most digits here
    assert float(ball.dist(x, x + torch.tensor([0.0, d], dtype=torch.float64))) == pytest.approx(2 * d / (1 - 0.36), rel=1e-6)
    assert float(ball.dist(x, x)) == 0.0
    # near the boundary: d(0, x) = 2 artanh |x| = log((1+|x|)/(1-|x|))
    for n in (0.999, 1 - 1e-6, 1 - 1e-10):
        want = math.log((1 + n) / (1 - n))
        assert float(ball.dist([0.0, 0.0], [n, 0.0])) == pytest.approx(want, rel=1e-6)
        assert float(ball.radius([n, 0.0])) == pytest.approx(want, rel=1e-6)
    pair = ball.pairwise_dist(torch.tensor([[0.1, 0.2], [0.3, -0.4], [0.0, 0.0]]))
    assert pair.shape == (3, 3)
    assert torch.allclose(pair, pair.T) and float(pair.diagonal().abs().max()) == 0.0


def test_float32_saturation_limit_matches_geoopt() -> None:
    for c in (1.0, 2.0):
        big = torch.full((1, 128), 10.0, dtype=torch.float32)
        capped = PoincareBall(c).manifold.projx(big / big.norm() * 10.0)
        assert float(capped.norm()) == pytest.approx(float32_safe_norm(c), rel=1e-6)


def _grid_minimum_2d(ball: PoincareBall, x: torch.Tensor) -> torch.Tensor:
    """Brute force: the objective on a grid over the disk, then grids zoomed around the best cell."""
    r = 1 / math.sqrt(ball.c)
    centre = torch.zeros(2, dtype=torch.float64)
    half = r
    for steps in (401, 101, 101, 101, 101):
        t = torch.linspace(-half, half, steps, dtype=torch.float64)
        g = torch.stack(torch.meshgrid(t, t, indexing="ij"), -1).reshape(-1, 2) + centre
        g = g[(g**2).sum(-1) * ball.c < 1 - 1e-12]
        obj = (ball.dist(g[:, None, :], x[None, :, :]) ** 2).sum(-1)
        centre = g[int(obj.argmin())]
        half = half * 4 / steps
    return centre


def _unit_vectors(n: int, d: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, d, generator=g, dtype=torch.float64)
    return v / v.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("c", [1.0, 2.0])
def test_karcher_mean_matches_brute_force_in_2d(c: float) -> None:
    ball = PoincareBall(c)
    r = 1 / math.sqrt(c)
    u = _unit_vectors(30, 2, 0)
    radii = torch.linspace(0.05, 0.97, 30, dtype=torch.float64)[:, None] * r
    x = u * radii
    x[:4] = u[:4] * r * (1 - 1e-9)  # four points almost on the boundary
    mu, iters = ball.karcher_mean(x, return_iterations=True)
    brute = _grid_minimum_2d(ball, x)
    assert iters < 100
    assert float(ball.karcher_objective(mu, x)) <= float(ball.karcher_objective(brute, x)) + 1e-9
    assert float(ball.dist(mu, brute)) < 1e-5


def _riemannian_grad_norm(ball: PoincareBall, mu: torch.Tensor, x: torch.Tensor, w: torch.Tensor | None = None) -> float:
    y = mu.clone().requires_grad_(True)
    ball.karcher_objective(y, x, w).backward()
    assert y.grad is not None
    lam = 2 / (1 - ball.c * float((mu**2).sum()))  # conformal factor: Riemannian grad = egrad / lam^2
    return float(y.grad.norm()) / lam**2


@pytest.mark.parametrize("spread,near_boundary", [(3.0, False), (8.0, True)])
def test_karcher_mean_is_a_stationary_minimum_in_128d(spread: float, near_boundary: bool) -> None:
    ball = PoincareBall(1.0)
    g = torch.Generator().manual_seed(3)
    z = torch.randn(64, 128, generator=g, dtype=torch.float64) * spread / math.sqrt(128)
    x = ball.project(z)
    if near_boundary:
        x[:8] = x[:8] / x[:8].norm(dim=-1, keepdim=True) * (1 - 1e-9)
    mu, iters = ball.karcher_mean(x, return_iterations=True)
    assert iters < 100
    f0 = float(ball.karcher_objective(mu, x))
    assert _riemannian_grad_norm(ball, mu, x) < 1e-8 * f0
    # no direction around mu lowers the objective (a brute-force local check)
    d = _unit_vectors(300, 128, 4) * 1e-4
    assert float((ball.dist(mu[None, None, :] + d[:, None, :], x[None]) ** 2).sum(-1).min()) >= f0
    # and an independent optimiser, Riemannian gradient descent in geoopt, ends no lower
    import geoopt

    p = geoopt.ManifoldParameter(x.mean(0).clone(), manifold=ball.manifold)
    opt = geoopt.optim.RiemannianSGD([p], lr=0.05)
    for _ in range(400):
        opt.zero_grad()
        (ball.manifold.dist(p[None], x) ** 2).mean().backward()
        opt.step()
    assert f0 <= float(ball.karcher_objective(p.detach(), x)) + 1e-9 * f0


def test_karcher_mean_special_cases() -> None:
    ball = PoincareBall(1.0)
    a = torch.tensor([0.9, 0.0], dtype=torch.float64)
    b = torch.tensor([0.0, -0.7], dtype=torch.float64)
    # one point: itself; two points: the geodesic midpoint
    assert torch.allclose(ball.karcher_mean(a[None]), a, atol=1e-14)
    m = ball.karcher_mean(torch.stack([a, b]))
    dab = float(ball.dist(a, b))
    assert float(ball.dist(m, a)) == pytest.approx(dab / 2, rel=1e-9)
    assert float(ball.dist(m, b)) == pytest.approx(dab / 2, rel=1e-9)
    # a symmetric set: the origin
    sym = torch.tensor([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.8], [0.0, -0.8]], dtype=torch.float64)
    assert float(ball.karcher_mean(sym).norm()) < 1e-14
    # integer weights = repeating points
    x = _unit_vectors(5, 3, 7) * 0.6
    w = torch.tensor([1.0, 3.0, 1.0, 2.0, 1.0], dtype=torch.float64)
    rep = torch.cat([x[i : i + 1].repeat(int(w[i]), 1) for i in range(5)])
    assert torch.allclose(ball.karcher_mean(x, w), ball.karcher_mean(rep), atol=1e-12)
    assert _riemannian_grad_norm(ball, ball.karcher_mean(x, w), x, w) < 1e-10
    # curvature c: the unit-ball mean of sqrt(c) x, scaled back
    c = 3.0
    xc = x / math.sqrt(c)
    mc = PoincareBall(c).karcher_mean(xc)
    assert torch.allclose(mc, ball.karcher_mean(x) / math.sqrt(c), atol=1e-13)
    assert _riemannian_grad_norm(PoincareBall(c), mc, xc) < 1e-10
    with pytest.raises(ValueError, match="on or outside the ball's boundary"):
        ball.karcher_mean(torch.tensor([[1.0, 0.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match="non-empty"):
        ball.karcher_mean(torch.zeros(0, 2))


def _lou_direct(x: np.ndarray, w: np.ndarray, max_iter: int, tol: float, start: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Lou et al.'s iteration for one group of unit-ball points, written out directly: |x - mu|^2 as a difference, plain loops."""
    p_sq = (x**2).sum(-1)
    mu = w @ x / w.sum() if start is None else start
    used = 0
    for it in range(1, max_iter + 1):
        y = np.maximum(((x - mu) ** 2).sum(-1), 0.0) / ((1 - p_sq) * (1 - mu @ mu))
        g = np.array([4 - 8 * v / 3 if v <= 1e-12 else 2 * math.acosh(1 + 2 * v) / math.sqrt(v * v + v) for v in y])
        alpha = w * g / (1 - p_sq)
        b, s = alpha @ x, alpha.sum() + alpha @ p_sq
        new = 2 * b / (s + math.sqrt(max(s * s - 4 * (b @ b), 0.0)))
        step, mu, used = float(np.linalg.norm(new - mu)), new, it
        if step < tol:
            break
    return mu, used


@pytest.mark.parametrize("c", [1.0, 2.0])
def test_batched_karcher_means_are_each_groups_own_lou_iteration(c: float) -> None:
    """Groups of every kind in one call (lone points, coincident points, weights, groups that converge early and late):
    each group's mean is its own Lou iteration to 1e-12, with its own iteration count."""
    rng = np.random.default_rng(11)
    ball = PoincareBall(c)
    for trial in range(6):
        sizes = rng.integers(1, 60, size=int(rng.integers(1, 9)))
        sizes[0] = 1
        dim = [2, 16, 128][trial % 3]
        x = rng.normal(size=(int(sizes.sum()), dim))
        x *= rng.uniform(0.0, 0.9, size=(len(x), 1)) / np.linalg.norm(x, axis=1, keepdims=True)
        starts = np.cumsum(sizes) - sizes
        if len(sizes) > 1:
            x[starts[1] : starts[1] + sizes[1]] = x[starts[1]]  # coincident points: y = 0, the series branch
        if len(sizes) > 2:
            x[starts[2] : starts[2] + sizes[2]] *= 1e-3  # a tight group: converges in a few iterations
        w = rng.uniform(0.2, 3.0, size=len(x)) if trial % 2 else np.ones(len(x))
        x /= math.sqrt(c)
        for max_iter in (5, 200):
            means, its = ball.karcher_means_array(x, sizes, None if trial % 2 == 0 else w, max_iter=max_iter)
            for k, (a, n) in enumerate(zip(starts, sizes)):
                expected, used = _lou_direct(x[a : a + n] * math.sqrt(c), w[a : a + n], max_iter, 1e-12)
                np.testing.assert_allclose(means[k], expected / math.sqrt(c), rtol=0, atol=1e-12)
                # the stopping step is ~1e-12, where the two formulas' rounding may disagree by one iteration
                assert abs(int(its[k]) - used) <= (1 if max_iter == 200 else 0), (trial, k, its[k], used)


@pytest.mark.parametrize("c", [1.0, 2.0])
def test_karcher_means_from_a_given_start_run_the_same_iteration_from_there(c: float) -> None:
    """``start`` replaces the Euclidean means as the first iterate: the same Lou steps follow, a fixed point stays put."""
    rng = np.random.default_rng(3)
    ball = PoincareBall(c)
    sizes = np.array([5, 40, 12])
    x = rng.normal(size=(int(sizes.sum()), 16))
    x *= rng.uniform(0.1, 0.8, size=(len(x), 1)) / np.linalg.norm(x, axis=1, keepdims=True) / math.sqrt(c)
    converged, _ = ball.karcher_means_array(x, sizes, max_iter=500, tol=1e-15)
    far = rng.normal(size=(3, 16))
    far *= 0.5 / np.linalg.norm(far, axis=1, keepdims=True) / math.sqrt(c)
    starts = np.cumsum(sizes) - sizes
    for k_iter in (1, 4):
        means, its = ball.karcher_means_array(x, sizes, max_iter=k_iter, tol=0.0, start=far)
        assert its.tolist() == [k_iter] * 3
        for g, (a, n) in enumerate(zip(starts, sizes)):
            expected, _ = _lou_direct(x[a : a + n] * math.sqrt(c), np.ones(n), k_iter, 0.0, start=far[g] * math.sqrt(c))
            np.testing.assert_allclose(means[g], expected / math.sqrt(c), rtol=0, atol=1e-12)
    kept, _ = ball.karcher_means_array(x, sizes, max_iter=3, tol=0.0, start=converged)
    np.testing.assert_allclose(kept, converged, rtol=0, atol=1e-13)
    # today's start, given explicitly, gives today's result (to rounding: BLAS and np.mean sum in other orders)
    euclid = np.stack([x[a : a + n].mean(0) for a, n in zip(starts, sizes)])
    np.testing.assert_allclose(ball.karcher_means_array(x, sizes, max_iter=5, start=euclid)[0], ball.karcher_means_array(x, sizes, max_iter=5)[0], rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="start point"):
        ball.karcher_means_array(x, sizes, start=np.full((3, 16), 1.0 / math.sqrt(c)))


def test_grouped_distance_is_dist_array_against_the_repeated_rows_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    for c in (1.0, 0.5, 3.0):
        ball = PoincareBall(c)
        sizes = np.array([1, 7, 30, 2])
        u = rng.normal(size=(int(sizes.sum()), 128)) * (0.04 / math.sqrt(c))
        v = rng.normal(size=(4, 128)) * (0.04 / math.sqrt(c))
        v[1] = u[1]  # a member at its centre: distance 0
        got = ball.dist_array_grouped(u, v, sizes)
        np.testing.assert_array_equal(got, ball.dist_array(u, np.repeat(v, sizes, axis=0)))
        assert got[1] == 0.0


def test_distance_of_a_point_to_itself_back_propagates_zero_not_nan() -> None:
    ball = PoincareBall(1.0)
    u = torch.tensor([0.3, 0.1], dtype=torch.float64, requires_grad=True)
    v = torch.tensor([0.3, 0.1], dtype=torch.float64)
    d = ball.dist(u, v)
    (d**2).backward()
    assert float(d) == 0.0
    assert u.grad is not None and torch.equal(u.grad, torch.zeros(2, dtype=torch.float64))
    # away from u = v the values and gradients are geoopt's
    w = torch.tensor([[0.3, 0.1], [-0.2, 0.5]], dtype=torch.float64, requires_grad=True)
    x = torch.tensor([[0.1, -0.4], [0.6, 0.2]], dtype=torch.float64)
    ours = ball.dist(w, x)
    ref = ball.manifold.dist(w.detach().requires_grad_(), x)
    torch.testing.assert_close(ours, ref.detach(), rtol=1e-12, atol=0)
    (g_ours,) = torch.autograd.grad(ours.sum(), w)
    w2 = w.detach().clone().requires_grad_()
    (g_ref,) = torch.autograd.grad(ball.manifold.dist(w2, x).sum(), w2)
    torch.testing.assert_close(g_ours, g_ref, rtol=1e-9, atol=1e-12)
