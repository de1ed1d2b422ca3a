"""Every formula the results rest on, against a reference computed here independently.

The existing tests hold each module to its own closed form at the values its
author thought of; these hold them to a second computation of the same number:
mpmath at 60 digits for the ball's distances, exact isometry arguments and an
off-the-shelf optimiser (scipy's BFGS) for Karcher means, DDPM written out from
Ho et al. / Nichol & Dhariwal instead of diffusers, NoMaD's data transform
re-derived in NumPy, SI's path integral from a recorded optimiser trajectory,
and the report's statistics against scipy. Each reference takes the parameter
values the existing tests leave out (curvature other than 1, weights, points
at the clamp, batch sizes above one, chunked streams).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch

from hyperbolic import PoincareBall

mpmath = pytest.importorskip("mpmath")
stats = pytest.importorskip("scipy.stats")

# ---- hyperbolic/ball.py -----------------------------------------------------------------------


def _mp_dist(u: np.ndarray, v: np.ndarray, c: float) -> float:
    """The paper's d_H at 60 digits, from the exact binary values of u, v and c."""
    with mpmath.workdps(60):
        cc = mpmath.mpf(c)
        uu = [mpmath.mpf(float(a)) for a in u]
        vv = [mpmath.mpf(float(b)) for b in v]
        duv = sum((a - b) ** 2 for a, b in zip(uu, vv))
        nu, nv = sum(a * a for a in uu), sum(b * b for b in vv)
        return float(mpmath.acosh(1 + 2 * cc * duv / ((1 - cc * nu) * (1 - cc * nv))) / mpmath.sqrt(cc))


def _mobius_add(x: np.ndarray, y: np.ndarray, c: float) -> np.ndarray:
    """x (+)_c y, Ganea et al. 2018: left translations by it are isometries of the ball."""
    xy, x2, y2 = float(x @ y), float(x @ x), float(y @ y)
    return ((1 + 2 * c * xy + c * y2) * x + (1 - c * x2) * y) / (1 + 2 * c * xy + c * c * x2 * y2)


def _ball_points(rng: np.random.Generator, n: int, d: int, c: float, lo: float, hi: float) -> np.ndarray:
    x = rng.normal(size=(n, d))
    return x * (rng.uniform(lo, hi, size=(n, 1)) / math.sqrt(c)) / np.linalg.norm(x, axis=1, keepdims=True)


#: the float64 clamp geoopt applies in ``project``: every stored point lies within it
CLAMP = 1 - 1e-5


@pytest.mark.parametrize("c", [0.1, 2.5, 7.0])
def test_every_distance_entry_point_matches_mpmath_up_to_the_clamp(c: float) -> None:
    """dist, dist_array, dist_array_grouped and pairwise_dist at 60 digits: close pairs, the centre, points at the clamp.

    At the clamp 1 - c|u|^2 ~ 2e-5 loses ~11 of float64's 16 digits to the
    cancellation of its own inputs, which bounds any float64 formula near 1e-11.
    """
    ball = PoincareBall(c)
    rng = np.random.default_rng(20)
    d = 16
    u = np.concatenate([_ball_points(rng, 6, d, c, 0.0, 0.5), _ball_points(rng, 6, d, c, 0.9, CLAMP), _ball_points(rng, 3, d, c, CLAMP, CLAMP)])
    v = np.concatenate([_ball_points(rng, 6, d, c, 0.9, CLAMP), _ball_points(rng, 6, d, c, 0.0, 0.5), np.zeros((3, d))])
    v[:4] = u[:4] + rng.normal(size=(4, d)) * 1e-9 / math.sqrt(c)  # arcosh(1 + tiny): acosh would lose half the digits
    ref = np.array([_mp_dist(a, b, c) for a, b in zip(u, v)])
    assert ref.min() > 0
    for got in (ball.dist(u, v).numpy(), ball.dist_array(u, v), ball.pairwise_dist(u, v).numpy().diagonal()):
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=0)
    sizes = np.array([4, 1, 5, 5])  # each group of rows of u against one row of v
    centres = v[np.cumsum(sizes) - sizes]
    grouped_ref = np.array([_mp_dist(a, b, c) for a, b in zip(u, np.repeat(centres, sizes, axis=0))])
    np.testing.assert_allclose(ball.dist_array_grouped(u, centres, sizes), grouped_ref, rtol=1e-10, atol=0)
    # d(0, x) is the radius: the same number through the artanh form
    np.testing.assert_allclose(ball.radius(u).numpy(), [_mp_dist(np.zeros(d), a, c) for a in u], rtol=1e-10)


@pytest.mark.parametrize("c", [0.3, 4.0])
def test_karcher_mean_of_a_translated_symmetric_set_is_its_centre(c: float) -> None:
    """Points p (+) b for b in {b_i, -b_i, 0} (paired weights): the mean of the symmetric set is 0, and the
    Möbius translation is an isometry, so the mean is exactly p, with a member at the mean (g's series branch)."""
    rng = np.random.default_rng(5)
    ball = PoincareBall(c)
    for p_norm in (0.2, 0.95):
        p = _ball_points(rng, 1, 8, c, p_norm, p_norm)[0]
        b = rng.normal(size=(7, 8)) * 0.4 / math.sqrt(c * 8)
        base = np.concatenate([b, -b, np.zeros((1, 8))])
        x = np.stack([_mobius_add(p, q, c) for q in base])
        w_half = rng.uniform(0.2, 3.0, size=7)
        w = np.concatenate([w_half, w_half, [5.0]])
        mu, its = ball.karcher_mean_array(x, w)
        assert _mp_dist(mu, p, c) < 1e-10 and its < 100, (p_norm, _mp_dist(mu, p, c), its)


@pytest.mark.parametrize("c", [0.5, 3.0])
def test_weighted_mean_of_two_points_divides_their_geodesic_by_the_weights(c: float) -> None:
    """argmin_t w_a t^2 + w_b (D - t)^2 on the geodesic: t = w_b D / (w_a + w_b), so weights 1 : 3 put the mean 3/4 of the way."""
    ball = PoincareBall(c)
    a = np.array([0.9, 0.0, 0.1]) / math.sqrt(c)
    b = np.array([-0.2, -0.7, 0.0]) / math.sqrt(c)
    mu, _ = ball.karcher_mean_array(np.stack([a, b]), np.array([1.0, 3.0]))
    dab, dma, dmb = _mp_dist(a, b, c), _mp_dist(mu, a, c), _mp_dist(mu, b, c)
    assert dma == pytest.approx(0.75 * dab, rel=1e-10) and dmb == pytest.approx(0.25 * dab, rel=1e-9)


def test_zero_weights_drop_their_points_from_the_mean() -> None:
    rng = np.random.default_rng(8)
    for c in (0.4, 2.0):
        ball = PoincareBall(c)
        x = _ball_points(rng, 20, 6, c, 0.1, 0.95)
        w = rng.uniform(0.5, 2.0, size=20)
        w[::3] = 0.0
        keep = w > 0
        np.testing.assert_allclose(ball.karcher_mean_array(x, w)[0], ball.karcher_mean_array(x[keep], w[keep])[0], rtol=0, atol=1e-13)


def _bfgs_mean(ball: PoincareBall, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """An independent minimiser: scipy's BFGS on sum w d_H^2 over y = expmap0(v), v unconstrained (never leaves the ball)."""
    from scipy.optimize import minimize

    xt, wt, sc = torch.from_numpy(x), torch.from_numpy(w), math.sqrt(ball.c)

    def f_and_grad(v: np.ndarray) -> tuple[float, np.ndarray]:
        t = torch.tensor(v, requires_grad=True)
        n = t.norm().clamp_min(1e-300)
        f = ball.karcher_objective(torch.tanh(sc * n) * t / (sc * n), xt, wt)
        f.backward()
        assert t.grad is not None
        return float(f.detach()), t.grad.numpy().copy()

    v = minimize(f_and_grad, np.full(x.shape[1], 1e-3), jac=True, method="BFGS", options={"gtol": 1e-10, "maxiter": 500}).x
    n = float(np.linalg.norm(v))
    return np.tanh(sc * n) * v / (sc * n)


@pytest.mark.parametrize("c", [0.3, 4.0])
def test_weighted_mean_near_the_boundary_is_what_an_independent_optimiser_finds(c: float) -> None:
    """Six of 25 points 1e-8 from the boundary (where plain Karcher flow stalls), random weights, c != 1."""
    rng = np.random.default_rng(int(10 * c))
    ball = PoincareBall(c)
    x = _ball_points(rng, 25, 6, c, 0.05, 0.95)
    x[:6] *= (1 - 1e-8) / (math.sqrt(c) * np.linalg.norm(x[:6], axis=1, keepdims=True))
    w = rng.uniform(0.1, 3.0, size=25)
    mu, its = ball.karcher_mean_array(x, w)
    ref = _bfgs_mean(ball, x, w)
    f_mu, f_ref = float(ball.karcher_objective(mu, x, w)), float(ball.karcher_objective(ref, x, w))
    assert its < 100
    assert f_mu <= f_ref * (1 + 1e-14)
    assert float(ball.dist(mu, ref)) < 1e-7  # BFGS cannot resolve closer: f is flat to float64 there


# ---- policies/nomad: DDPM, EMA, actions --------------------------------------------------------


def _cosine_schedule(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Nichol & Dhariwal's squared-cosine betas (s = 0.008, capped at 0.999) and their cumulative alphas, float64."""
    ab = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    betas = np.array([min(1 - ab((i + 1) / steps) / ab(i / steps), 0.999) for i in range(steps)])
    return betas, np.cumprod(1 - betas)


def test_ddpm_schedule_noising_and_reverse_steps_are_ho_et_als_formulas() -> None:
    """NoMaD's settings (10 steps, squaredcos_cap_v2, clipped x0, epsilon): q(x_t | x_0) and the posterior step."""
    from policies.nomad.config import NomadConfig
    from policies.nomad.diffusion import NomadDiffusion

    cfg = NomadConfig()
    diff = NomadDiffusion(cfg)
    T = cfg.num_diffusion_iters
    betas, abar = _cosine_schedule(T)
    np.testing.assert_allclose(diff.train_scheduler.alphas_cumprod.double().numpy(), abar, rtol=0, atol=1e-7)  # float32 storage
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(T, 8, 2, generator=g) * 2 - 1
    eps = torch.randn(T, 8, 2, generator=g)
    t = torch.arange(T)
    want = np.sqrt(abar)[:, None, None] * x0.double().numpy() + np.sqrt(1 - abar)[:, None, None] * eps.double().numpy()
    np.testing.assert_allclose(diff.train_scheduler.add_noise(x0, eps, t).double().numpy(), want, rtol=0, atol=1e-6)
    assert diff.sample_scheduler.timesteps.tolist() == list(range(T - 1, -1, -1))
    for step in range(T):
        xt = torch.randn(5, 8, 2, generator=g) * 1.5
        e = torch.randn(5, 8, 2, generator=g)
        got = diff.sample_scheduler.step(e, torch.tensor(step), xt, generator=torch.Generator().manual_seed(9)).prev_sample
        z = torch.randn(5, 8, 2, generator=torch.Generator().manual_seed(9)).double().numpy()
        ab_t, ab_prev = abar[step], (abar[step - 1] if step > 0 else 1.0)
        x0_hat = np.clip((xt.double().numpy() - math.sqrt(1 - ab_t) * e.double().numpy()) / math.sqrt(ab_t), -1, 1)
        mean = math.sqrt(ab_prev) * betas[step] / (1 - ab_t) * x0_hat + math.sqrt(1 - betas[step]) * (1 - ab_prev) / (1 - ab_t) * xt.double().numpy()
        sigma = math.sqrt(betas[step] * (1 - ab_prev) / (1 - ab_t)) if step > 0 else 0.0  # no noise on the last step
        np.testing.assert_allclose(got.double().numpy(), mean + sigma * z, rtol=0, atol=2e-6, err_msg=f"t={step}")


def test_sampling_is_the_reverse_chain_then_unnormalised_cumulative_deltas() -> None:
    """NomadDiffusion.sample against the chain written out: x_T ~ N(0, I), posterior steps t = T-1..0 with the
    generator's draws in that order (none at t = 0), then NoMaD's unnormalise-and-cumsum; a stub noise network."""
    from policies.nomad.config import NomadConfig
    from policies.nomad.diffusion import NomadDiffusion

    cfg = NomadConfig()
    diff = NomadDiffusion(cfg)
    T = cfg.num_diffusion_iters

    class Stub:
        def predict_noise(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
            return 0.4 * x + 0.01 * float(t) + 0.1 * cond[:, :1, None]

    betas, abar = _cosine_schedule(T)
    cond = torch.randn(3, 4, generator=torch.Generator().manual_seed(1))
    got = diff.sample(Stub(), cond, torch.Generator().manual_seed(7)).double().numpy()  # type: ignore[arg-type]
    g = torch.Generator().manual_seed(7)
    x = torch.randn((3, cfg.len_traj_pred, 2), generator=g).double().numpy()
    c1 = 0.1 * cond[:, :1, None].double().numpy()
    for t in range(T - 1, -1, -1):
        e = 0.4 * x + 0.01 * t + c1
        ab_t, ab_prev = abar[t], (abar[t - 1] if t > 0 else 1.0)
        x0 = np.clip((x - math.sqrt(1 - ab_t) * e) / math.sqrt(ab_t), -1, 1)
        x = math.sqrt(ab_prev) * betas[t] / (1 - ab_t) * x0 + math.sqrt(1 - betas[t]) * (1 - ab_prev) / (1 - ab_t) * x
        if t > 0:
            x = x + math.sqrt(betas[t] * (1 - ab_prev) / (1 - ab_t)) * torch.randn(x.shape, generator=g).double().numpy()
    low, high = np.array(cfg.action_min), np.array(cfg.action_max)
    np.testing.assert_allclose(got, np.cumsum((x + 1) / 2 * (high - low) + low, axis=1), rtol=0, atol=2e-5)


def _nomad_actions(xy: np.ndarray, yaw: float, spacing: float, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """NoMaD's transform in NumPy: to the robot frame, / spacing, first (zero) waypoint dropped, deltas, to [-1, 1]."""
    c, s = math.cos(yaw), math.sin(yaw)
    local = (xy - xy[0]) @ np.array([[c, -s], [s, c]])
    pos = local[1:] / spacing
    deltas = np.diff(np.concatenate([np.zeros((1, 2)), pos]), axis=0)
    return 2 * (deltas - low) / (high - low) - 1


def test_actions_are_nomads_rotated_scaled_normalised_deltas_and_come_back() -> None:
    from policies.nomad.config import NomadConfig
    from policies.nomad.diffusion import ActionNormalizer
    from training.samples import future_waypoints

    cfg = NomadConfig()
    norm = ActionNormalizer(cfg)
    low, high = np.array(cfg.action_min), np.array(cfg.action_max)
    rng = np.random.default_rng(3)
    for _ in range(20):
        xy = np.cumsum(rng.normal(0.2, 0.3, size=(cfg.len_traj_pred + 1, 2)), axis=0) + rng.normal(size=2) * 50
        yaw, spacing = float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(0.05, 0.8))
        wp = future_waypoints(xy, np.full(len(xy), yaw), 0, cfg.len_traj_pred, spacing)
        model = norm.to_model(torch.from_numpy(wp)[None].double())[0].numpy()
        np.testing.assert_allclose(model, _nomad_actions(xy, yaw, spacing, low, high), rtol=0, atol=1e-5)  # wp is float32
        # the inverse (unnormalise, cumsum), then back to metres in the world frame, is the recorded path
        back = norm.to_waypoints(torch.from_numpy(model)[None])[0].numpy() * spacing
        c, s = math.cos(yaw), math.sin(yaw)
        np.testing.assert_allclose(back @ np.array([[c, s], [-s, c]]) + xy[0], xy[1:], rtol=0, atol=1e-5)


def test_ema_decay_and_average_are_the_power_warmup_recursion() -> None:
    """decay_k = 0 at k = 1, then min(1 - k'^-p, cap) with k' = k (the 1-based count; 1 + (k - 1)); shadow_k = d_k s + (1 - d_k) p_k."""
    from policies.nomad.ema import EmaWeights

    lin = torch.nn.Linear(1, 1, bias=False).double()
    ema = EmaWeights(lin, power=0.75, max_decay=0.9999)
    cap_step = math.ceil(1e4 ** (1 / 0.75))  # 1 - k^-0.75 reaches 0.9999 at k = 10^(16/3)
    for k in (0, 1, 2, 3, 10, 1000, cap_step - 1, cap_step, cap_step + 1, 10**8):
        want = 0.0 if k <= 1 else min(1 - float(k) ** -0.75, 0.9999)
        assert ema.decay(k) == pytest.approx(want, rel=1e-15, abs=1e-18), k
    assert ema.decay(cap_step - 1) < 0.9999 == ema.decay(cap_step)
    shadow, values = 0.0, [3.0, -1.0, 2.5, 0.25, 7.0, -4.0]
    for k, v in enumerate(values, start=1):
        with torch.no_grad():
            lin.weight.fill_(v)
        ema.step(lin)
        d = 0.0 if k == 1 else 1 - k**-0.75
        shadow = d * shadow + (1 - d) * v
        assert float(ema.shadow[0]) == pytest.approx(shadow, rel=1e-14), k


# ---- continual/ ---------------------------------------------------------------------------------


def test_si_path_integral_and_omega_under_adamw_from_the_recorded_trajectory() -> None:
    """w_i = sum_k -g_k (theta_{k+1} - theta_k) with g the task gradient alone, whatever the optimiser (AdamW,
    weight decay, a penalty in the loss); Omega = max(w / (Delta^2 + xi), 0). Reference: the gradients taken
    by a second autograd pass on the task loss, not by subtracting the penalty's closed form."""
    from continual.si import SIState

    a = torch.tensor([2.0, 0.5, 4.0], dtype=torch.float64)
    target = torch.tensor([1.0, -3.0, 0.5], dtype=torch.float64)
    theta = torch.nn.Parameter(torch.tensor([0.3, 0.2, -0.4], dtype=torch.float64))
    task = lambda: (0.5 * a * (theta - target) ** 2).sum()  # noqa: E731
    lam, xi = 0.7, 1e-3
    si = SIState([theta], xi)
    si.omega = [torch.tensor([1.5, 0.0, 3.0], dtype=torch.float64)]  # an earlier scene's importance ...
    si.star = [torch.tensor([0.0, 0.5, -1.0], dtype=torch.float64)]  # ... and its end point
    si.begin()
    start = theta.detach().clone()
    opt = torch.optim.AdamW([theta], lr=0.05, weight_decay=0.1)
    w_ref = torch.zeros(3, dtype=torch.float64)
    for _ in range(40):
        (g_task,) = torch.autograd.grad(task(), theta)
        before = theta.detach().clone()
        opt.zero_grad()
        penalty = si.penalty(lam)
        assert penalty is not None
        (task() + penalty).backward()
        si.before_step(lam)
        opt.step()
        si.after_step()
        w_ref += -g_task * (theta.detach() - before)
    torch.testing.assert_close(si.w[0], w_ref, rtol=1e-12, atol=1e-15)
    old = si.omega[0].clone()
    si.end()
    want = old + torch.clamp(w_ref / ((theta.detach() - start) ** 2 + xi), min=0.0)
    torch.testing.assert_close(si.omega[0], want, rtol=1e-12, atol=1e-15)


def test_ewc_fisher_squares_the_gradient_of_each_batch_mean_loss() -> None:
    """SPEC's empirical Fisher: mean over mini-batches of (grad of the batch's mean loss)^2. With batches of two
    samples that is not the per-sample Fisher (Kirkpatrick et al.): by hand, f = w x, loss (f - y)^2 averaged.

    batch 1: x = (1, 2), y = 1 and x = (3, -1), y = 0 at w = (0.5, -0.5): residuals -1.5 and 2, per-sample grads
    2 r x = (-3, -6) and (12, -4), batch gradient their mean (4.5, -5); batch 2: x = (0, 1), y = 0.5 alone:
    r = -1, grad (0, -2). F = ((4.5^2 + 0) / 2, (5^2 + 2^2) / 2); the per-sample Fisher would be ((9 + 144 + 0) / 3, ...).
    """
    from continual.ewc import empirical_fisher

    w = torch.nn.Parameter(torch.tensor([0.5, -0.5], dtype=torch.float64))
    model = torch.nn.Module()
    model.w = w
    batches = [
        (torch.tensor([[1.0, 2.0], [3.0, -1.0]], dtype=torch.float64), torch.tensor([1.0, 0.0], dtype=torch.float64)),
        (torch.tensor([[0.0, 1.0]], dtype=torch.float64), torch.tensor([0.5], dtype=torch.float64)),
    ]
    fisher = empirical_fisher(model, lambda b: ((b[0] @ w - b[1]) ** 2).mean(), batches)
    assert fisher[0].tolist() == pytest.approx([4.5**2 / 2, (25.0 + 4.0) / 2], rel=1e-14)


def _subset_chi2(add_chunks: list[int], n: int, m: int, trials: int, draw: Callable[[int], Any] | None = None) -> float:
    """Chi-square of how often each m-subset of n streamed items ends in the buffer (uniform: all C(n, m) alike)."""
    from continual.reservoir import ReservoirBuffer
    from training.sample_records import SAMPLE_DTYPE

    subsets = {s: i for i, s in enumerate(itertools.combinations(range(n), m))}
    counts = np.zeros(len(subsets))
    items = np.zeros(n, dtype=SAMPLE_DTYPE)
    items["anchor"] = np.arange(n)
    bounds = np.cumsum([0, *add_chunks])
    assert bounds[-1] == n
    for t in range(trials):
        buf = ReservoirBuffer(m, seed=t)
        if draw is not None:
            buf.rng = draw(t)
        for a, b in zip(bounds[:-1], bounds[1:]):
            buf.add(items[a:b])
        counts[subsets[tuple(sorted(buf.stored()["anchor"].tolist()))]] += 1
    expected = trials / len(subsets)
    return float(((counts - expected) ** 2 / expected).sum())


def test_reservoir_keeps_every_subset_equally_often_across_chunked_adds() -> None:
    """Algorithm R's whole output, not only each item's inclusion: 6 items into 3 slots in chunks (2, 1, 3),
    20 equally likely subsets. An off-by-one in randint's range (j in 0..seen-1) biases the subsets and fails."""
    n, m, trials = 6, 3, 6000
    limit = float(stats.chi2.isf(1e-6, math.comb(n, m) - 1))  # fixed seeds: deterministic; the bound is loose
    assert _subset_chi2([2, 1, 3], n, m, trials) < limit

    class OffByOne:
        """integers(0, seen + 1) made integers(0, seen): the i-th item enters with m / i instead of m / (i + 1)."""

        def __init__(self, seed: int) -> None:
            self.rng = np.random.default_rng(seed)

        def integers(self, lo: int, hi: int) -> int:
            return int(self.rng.integers(lo, hi - 1))

    assert _subset_chi2([2, 1, 3], n, m, trials, OffByOne) > 10 * limit  # the statistic has the power to see it


# ---- reporting/ and evaluation/metrics.py ------------------------------------------------------


def test_binomial_std_is_scipys() -> None:
    from reporting.statistics import binomial_std

    for n in (1, 7, 96, 288):
        for p in (0.0, 0.1, 0.5, 0.93, 1.0):
            assert binomial_std(n, p) == pytest.approx(100 * float(stats.binom(n, p).std()) / n, rel=1e-12, abs=1e-12)


def test_bootstrap_interval_agrees_with_scipys_percentile_bootstrap() -> None:
    """Other random streams, the same estimator: the ends agree to a few Monte Carlo errors.

    The expanded interval is scipy's percentile interval at the level 1 - 2 alpha'/2, with
    alpha'/2 = Phi(-sqrt(n / (n - 1)) t(0.975, n - 1)) (Hesterberg 2015), from scipy's own quantiles.
    """
    from reporting.statistics import bootstrap_ci

    rng = np.random.default_rng(1)
    for n in (5, 8, 20):
        d = rng.normal(2.0, 5.0, n)
        tail = float(stats.norm.cdf(-np.sqrt(n / (n - 1)) * stats.t.ppf(0.975, n - 1)))
        ref = stats.bootstrap(
            (d,), np.mean, method="percentile", n_resamples=10_000, random_state=3, confidence_level=1.0 - 2.0 * tail
        ).confidence_interval
        lo, hi = bootstrap_ci(d)
        tol = 0.1 * float(np.std(d))
        assert lo == pytest.approx(ref.low, abs=tol) and hi == pytest.approx(ref.high, abs=tol), n


def test_drop_stage_sr_forgetting_and_bwt_of_a_five_stage_run_against_numpy() -> None:
    """Drop = R[1,1] - mean_j R[T,j]; SR(1~X) = mean over the X seen scenes; Forgetting's best over stages j..T-1."""
    from reporting.metrics import SRMatrix, run_metrics
    from training.results import summarise

    scenes, T = "ABCDE", 5
    rng = np.random.default_rng(4)
    for _ in range(10):
        R = rng.uniform(0, 100, (T, T))
        rows = [
            {"stage": t + 1, "eval_scene": scenes[j], "stage_scene": scenes[t], "sr": float(R[t, j]), "gc_waypoint_cos": 0.0,
             "gc_action_mse": 0.0, "stage_seconds": 1.0, "stage_steps": 1, "train_loss": 0.0}
            for t in range(T) for j in range(t + 1)
        ]  # fmt: skip
        s = summarise(rows)
        assert [st["sr_seen"] for st in s["stages"]] == pytest.approx([R[t, : t + 1].mean() for t in range(T)], rel=1e-13)
        assert s["drop"] == pytest.approx(R[0, 0] - R[T - 1].mean(), rel=1e-12)
        m = run_metrics(SRMatrix.from_rows(rows, tuple(scenes)))
        assert m["Final SR"] == pytest.approx(R[T - 1].mean(), rel=1e-13)
        assert m["Forgetting"] == pytest.approx(np.mean([R[j : T - 1, j].max() - R[T - 1, j] for j in range(T - 1)]), rel=1e-12)
        assert m["BWT"] == pytest.approx(np.mean([R[T - 1, j] - R[j, j] for j in range(T - 1)]), rel=1e-12)
    one = [{"stage": 1, "eval_scene": "A", "sr": 40.0}]
    assert run_metrics(SRMatrix.from_rows(one, ("A",))) == {"Final SR": 40.0, "Forgetting": None, "BWT": None}


def test_spl_and_collisions_per_metre_against_their_formulas() -> None:
    from evaluation.metrics import collisions_per_metre, spl

    rng = np.random.default_rng(2)
    s = rng.random(300) < 0.6
    l = rng.uniform(0.5, 10.0, 300)
    p = l * rng.uniform(0.3, 3.0, 300)
    c = rng.integers(0, 4, 300)
    assert spl(s, l, p) == pytest.approx(float(np.mean(np.where(s, l / np.maximum(p, l), 0.0))), rel=1e-14)
    assert collisions_per_metre(c, p) == pytest.approx(float(c.sum() / p.sum()), rel=1e-14)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -1.0])
def test_an_impossible_path_length_is_an_error_not_a_rate(bad: float) -> None:
    """A NaN metres-driven made collisions per metre 0.0 (a perfect score) and SPL NaN: a number that is no measurement."""
    from evaluation.metrics import collisions_per_metre, episode_spl

    with pytest.raises(ValueError, match="path length"):
        collisions_per_metre([0, 0], [1.0, bad])
    with pytest.raises(ValueError, match="path length"):
        episode_spl(True, 2.0, bad)


def test_the_sign_test_refuses_differences_that_are_not_numbers() -> None:
    """A NaN difference used to count as a negative one: [+1, +1, NaN] gave p = 1.0 (two of three positive), not an error."""
    from reporting.statistics import sign_test_p

    with pytest.raises(ValueError, match="finite"):
        sign_test_p(np.array([1.0, 1.0, float("nan")]))
