"""SI: the path-integral importance on a quadratic toy problem, against a hand-run recursion."""

from __future__ import annotations

import pytest
import torch

from continual.si import SIState

A = [2.0, 0.5]  # curvatures of L = sum_i a_i (theta_i - c_i)^2 / 2
C = [1.0, -3.0]
START = [0.0, 0.0]


def run_sgd(lr: float, steps: int, xi: float) -> tuple[SIState, torch.nn.Parameter]:
    theta = torch.nn.Parameter(torch.tensor(START, dtype=torch.float64))
    opt = torch.optim.SGD([theta], lr=lr)
    si = SIState([theta], xi)
    si.begin()
    a, c = torch.tensor(A, dtype=torch.float64), torch.tensor(C, dtype=torch.float64)
    for _ in range(steps):
        opt.zero_grad()
        (0.5 * a * (theta - c) ** 2).sum().backward()
        si.before_step()
        opt.step()
        si.after_step()
    return si, theta


def reference(lr: float, steps: int, xi: float) -> tuple[list[float], list[float], list[float]]:
    """Plain-Python SGD: w_i = sum_k lr * g_k^2, Omega_i = w_i / (Delta_i^2 + xi)."""
    w, theta = [0.0, 0.0], list(START)
    for _ in range(steps):
        for i in range(2):
            g = A[i] * (theta[i] - C[i])
            new = theta[i] - lr * g
            w[i] += -g * (new - theta[i])
            theta[i] = new
    omega = [w[i] / ((theta[i] - START[i]) ** 2 + xi) for i in range(2)]
    return w, omega, theta


def test_importance_matches_the_hand_recursion() -> None:
    si, theta = run_sgd(lr=0.1, steps=25, xi=1e-3)
    w_ref, omega_ref, theta_ref = reference(0.1, 25, 1e-3)
    assert si.w[0].tolist() == pytest.approx(w_ref, rel=1e-12)
    assert theta.detach().tolist() == pytest.approx(theta_ref, rel=1e-12)
    si.end()
    assert si.omega[0].tolist() == pytest.approx(omega_ref, rel=1e-12)
    assert si.w[0].tolist() == [0.0, 0.0]
    assert si.star[0].tolist() == pytest.approx(theta_ref, rel=1e-12)


def test_w_is_the_loss_decrease_for_small_steps() -> None:
    """The path integral of -grad . dtheta is the drop in loss, parameter by parameter."""
    lr, steps = 1e-3, 4000
    si, theta = run_sgd(lr, steps, 1e-3)
    for i in range(2):
        t = float(theta[i].detach())
        drop = 0.5 * A[i] * ((START[i] - C[i]) ** 2 - (t - C[i]) ** 2)
        assert float(si.w[0][i]) == pytest.approx(drop, rel=2e-3)


def test_penalty_by_hand_and_negative_importance_is_clamped() -> None:
    theta = torch.nn.Parameter(torch.tensor([1.0, 2.0], dtype=torch.float64))
    si = SIState([theta], xi=0.0)
    si.begin()
    si.w = [torch.tensor([4.0, -1.0], dtype=torch.float64)]
    with torch.no_grad():
        theta.copy_(torch.tensor([3.0, 3.0], dtype=torch.float64))  # Delta = (2, 1)
    si.end()
    # Omega = (4 / 4, max(-1 / 1, 0)) = (1, 0)
    assert si.omega[0].tolist() == [1.0, 0.0]
    with torch.no_grad():
        theta.copy_(torch.tensor([5.0, 10.0], dtype=torch.float64))
    # (lambda / 2) * (1 * 2^2 + 0 * 7^2) with lambda = 3
    assert float(si.penalty(3.0).detach()) == pytest.approx(6.0)
    assert SIState([theta], 1e-3).penalty(3.0) is None
