"""EWC: the diagonal empirical Fisher and the penalty on a 2-parameter model, by hand."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from torch import nn

from continual.base import ContinualConfig
from continual.ewc import EWC, empirical_fisher, ewc_penalty


class TwoParams(nn.Module):
    """f(x) = w1 x1 + w2 x2, with a dropout that must be off while the Fisher is taken."""

    def __init__(self, w1: float, w2: float) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.tensor([w1, w2], dtype=torch.float64))
        self.drop = nn.Dropout(0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(x) @ self.w


BATCHES = [
    (torch.tensor([[1.0, 2.0]], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64)),
    (torch.tensor([[3.0, -1.0]], dtype=torch.float64), torch.tensor([0.0], dtype=torch.float64)),
]


def loss_fn(model: TwoParams):
    return lambda b: ((model(b[0]) - b[1]) ** 2).mean()


def test_fisher_of_a_two_parameter_model() -> None:
    model = TwoParams(0.5, -0.5)
    model.train()
    fisher = empirical_fisher(model, loss_fn(model), BATCHES)
    # batch 1: f = 0.5 - 1 = -0.5, r = f - y = -1.5, grad = 2 r x = (-3, -6)
    # batch 2: f = 1.5 + 0.5 = 2,  r = 2,            grad = (12, -4)
    # F = mean of squares = ((9 + 144) / 2, (36 + 16) / 2)
    assert fisher[0].tolist() == pytest.approx([76.5, 26.0])
    assert model.training  # restored
    assert model.w.grad is None


def test_penalty_by_hand() -> None:
    fisher = [torch.tensor([76.5, 26.0], dtype=torch.float64)]
    anchor = [torch.tensor([0.5, -0.5], dtype=torch.float64)]
    theta = [torch.tensor([1.0, 0.0], dtype=torch.float64, requires_grad=True)]
    pen = ewc_penalty(theta, fisher, anchor, lam=2.0)
    # 2 * (76.5 * 0.25 + 26 * 0.25) = 51.25
    assert float(pen.detach()) == pytest.approx(51.25)
    pen.backward()
    # d/dtheta = 2 lambda F (theta - theta*) = 4 * (76.5 * 0.5, 26 * 0.5)
    assert theta[0].grad.tolist() == pytest.approx([153.0, 52.0])


def test_online_update_and_method_hooks() -> None:
    model = TwoParams(0.5, -0.5)
    ctx = SimpleNamespace(model=model, scene_batches=lambda n: BATCHES[:n], policy_loss=lambda b: SimpleNamespace(total=loss_fn(model)(b)))
    ewc = EWC(ContinualConfig(ewc_lambda=2.0, ewc_gamma=0.5, ewc_fisher_batches=2))
    assert ewc.extra_loss(None, None, ctx) is None  # type: ignore[arg-type]  (nothing learned yet)
    ewc.end_scene(ctx)  # type: ignore[arg-type]
    assert ewc.fisher[0].tolist() == pytest.approx([76.5, 26.0])
    assert ewc.anchor[0].tolist() == [0.5, -0.5]
    with torch.no_grad():
        model.w.copy_(torch.tensor([1.0, 0.0], dtype=torch.float64))
    assert float(ewc.extra_loss(None, None, ctx).detach()) == pytest.approx(51.25)  # type: ignore[arg-type]
    # second scene at w = (1, 0): batch 1 r = 0, grad 0; batch 2 r = 3, grad (18, -6)
    ewc.end_scene(ctx)  # type: ignore[arg-type]
    # F = 0.5 * (76.5, 26) + ((0 + 324) / 2, (0 + 36) / 2)
    assert ewc.fisher[0].tolist() == pytest.approx([38.25 + 162.0, 13.0 + 18.0])
    assert ewc.anchor[0].tolist() == [1.0, 0.0]
    assert float(ewc.extra_loss(None, None, ctx).detach()) == 0.0  # type: ignore[arg-type]


def test_the_default_strength_at_another_batch_size_is_warned_about() -> None:
    """ewc_lambda's default was chosen at batch 32; the mini-batch Fisher shrinks as 1/B, so at 256 it is ~8x weaker."""
    ewc = EWC(ContinualConfig())
    assert ewc.setting_warnings(32) == []
    (line,) = ewc.setting_warnings(256)
    assert line.startswith("WARNING ewc:") and "8x weaker" in line and "method.ewc_lambda=8e+08" in line
    assert "stronger" in ewc.setting_warnings(16)[0]
    assert EWC(ContinualConfig(ewc_lambda=5e8)).setting_warnings(256) == []  # a strength the user chose stands
