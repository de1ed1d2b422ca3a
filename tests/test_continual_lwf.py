"""LwF: zero distillation loss when teacher equals student; the MSE otherwise."""

from __future__ import annotations

import torch

from continual.lwf import distillation_loss, freeze
from policies.nomad.batch import NomadBatch
from policies.nomad.config import preset
from policies.nomad.diffusion import NomadDiffusion
from policies.nomad.model import NomadPolicy

TINY = dict(image_size=(16, 16), conv_channels=(8, 16), encoding_size=16, mha_num_layers=1, mha_ff_dim=32,
            down_dims=(8, 16, 32), diffusion_step_embed_dim=8, dist_hidden=(8,), mha_dropout=0.0)


def batch(b: int = 6, seed: int = 0) -> NomadBatch:
    g = torch.Generator().manual_seed(seed)
    return NomadBatch(
        obs=torch.randn(b, 4, 3, 16, 16, generator=g),
        goal=torch.randn(b, 3, 16, 16, generator=g),
        actions=torch.randn(b, 8, 2, generator=g),
        distance=torch.full((b,), 7.0),
        action_mask=torch.ones(b),
        goal_mask=torch.tensor([True, False] * (b // 2)),
    )


def test_loss_is_zero_when_teacher_equals_student() -> None:
    cfg = preset("cpu", **TINY)
    torch.manual_seed(0)
    student = NomadPolicy(cfg).train()
    teacher = freeze(student)
    diff = NomadDiffusion(cfg)
    b = batch()
    out = diff.loss(student, b, torch.Generator().manual_seed(1))
    loss = distillation_loss(teacher, out, b)
    # zero up to rounding: the frozen teacher runs in eval mode under no_grad, where torch takes
    # TransformerEncoderLayer's fused fast path; it rounds differently from the training path
    assert float(loss.detach()) < 1e-10
    assert float(((out.noise_pred.detach()) ** 2).mean()) > 1e-3  # ... while the predictions are not tiny
    assert all(not p.requires_grad for p in teacher.parameters())


def test_loss_is_the_mse_to_the_teachers_noise_on_the_same_inputs() -> None:
    cfg = preset("cpu", **TINY)
    torch.manual_seed(0)
    student = NomadPolicy(cfg)
    teacher = freeze(student)
    with torch.no_grad():
        for p in student.noise_pred_net.parameters():
            p.add_(0.05)
    diff = NomadDiffusion(cfg)
    b = batch()
    out = diff.loss(student, b, torch.Generator().manual_seed(1))
    loss = distillation_loss(teacher, out, b)
    with torch.no_grad():
        cond = teacher.encode(b.obs, b.goal, b.goal_mask)
        target = teacher.predict_noise(out.noisy_actions, out.timesteps, cond)
    assert float(loss.detach()) > 0
    assert torch.allclose(loss, ((out.noise_pred - target) ** 2).mean())
    loss.backward()  # gradients reach the student only
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in student.parameters())
