"""Diffusion around the NoMaD networks: action normalisation, loss, sampling.

Uses diffusers' ``DDPMScheduler`` (10 train steps, squaredcos_cap_v2,
clip_sample, epsilon prediction). The weights' moving average is
:mod:`policies.nomad.ema`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import accumulate

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from policies.nomad.batch import NomadBatch
from policies.nomad.config import NomadConfig
from policies.nomad.model import NomadPolicy


class ActionNormalizer:
    """Waypoints <-> the [-1, 1] deltas the noise network models (NoMaD's get_delta/normalize_data)."""

    def __init__(self, cfg: NomadConfig) -> None:
        self.low = torch.tensor(cfg.action_min, dtype=torch.float32)
        self.high = torch.tensor(cfg.action_max, dtype=torch.float32)

    def to_model(self, waypoints: Tensor) -> Tensor:
        """(B, T, 2) positions -> per-step deltas (first relative to the origin) scaled to [-1, 1]."""
        deltas = torch.diff(waypoints, dim=1, prepend=torch.zeros_like(waypoints[:, :1]))
        low, high = self.low.to(waypoints), self.high.to(waypoints)
        return 2.0 * (deltas - low) / (high - low) - 1.0

    def to_waypoints(self, model_actions: Tensor) -> Tensor:
        """Inverse of :meth:`to_model`: unscale the deltas, then cumulative sum."""
        low, high = self.low.to(model_actions), self.high.to(model_actions)
        deltas = (model_actions + 1.0) / 2.0 * (high - low) + low
        return torch.cumsum(deltas, dim=1)


@dataclass(frozen=True)
class BatchShard:
    """This process's rows ``start:stop`` of a global batch of ``size`` samples (data-parallel training).

    DistributedDataParallel *averages* the ranks' gradients, so each rank's
    loss is ``world`` times its share of the global loss: sums over its rows
    divided by the *global* normalisers (sample count, goal-visible samples,
    supervised samples), which every rank computes from the global batch it
    knows. The average of the ranks' gradients is then the single-process
    gradient of the whole batch, up to float summation order. A rank whose
    slice is empty (a global batch smaller than the world) runs on row 0 with
    weight 0 (``padded``), so it still joins every collective.
    """

    start: int
    stop: int
    size: int
    world: int
    #: goal-visible samples in the global batch (the distance loss's denominator)
    visible: float
    #: sum of the global batch's action mask (the noise loss's denominator)
    supervised: float

    @property
    def padded(self) -> bool:
        return self.stop <= self.start

    @property
    def rows(self) -> slice:
        """The rows of the global batch this rank computes on (row 0 when padded)."""
        return slice(0, 1) if self.padded else slice(self.start, self.stop)

    def scaled_sum(self, per_sample: Tensor) -> Tensor:
        """``world * sum`` of this rank's per-sample values (0 when padded)."""
        total = per_sample.sum()
        return total * 0.0 if self.padded else total * float(self.world)

    def mean(self, per_sample: Tensor) -> Tensor:
        """This rank's share of the mean over the global batch, scaled for gradient averaging."""
        return self.scaled_sum(per_sample) / float(self.size)


@dataclass
class LossOutput:
    """The loss and the intermediate tensors methods such as LwF reuse.

    With a :class:`BatchShard` the tensors are this rank's rows and the
    losses its scaled share (their mean over ranks is the global loss).
    """

    total: Tensor
    diffusion: Tensor
    distance: Tensor
    noisy_actions: Tensor
    timesteps: Tensor
    noise: Tensor
    noise_pred: Tensor
    cond: Tensor
    shard: BatchShard | None = None


def masked_mean(per_sample: Tensor, mask: Tensor) -> Tensor:
    """NoMaD's action_reduce: mean over the masked samples, stabilised by +1e-2 in the denominator."""
    return (per_sample * mask).mean() / (mask.mean() + 1e-2)


def _action_masked_mean(per_sample: Tensor, mask: Tensor, shard: BatchShard | None) -> Tensor:
    """:func:`masked_mean`, or with ``shard`` this rank's scaled share of it over the global batch."""
    if shard is None:
        return masked_mean(per_sample, mask)
    return shard.mean(per_sample * mask) / (shard.supervised / shard.size + 1e-2)


class NomadDiffusion:
    """Training loss and DDPM sampling of a :class:`NomadPolicy`."""

    def __init__(self, cfg: NomadConfig) -> None:
        from diffusers import DDPMScheduler

        self.cfg = cfg
        kwargs = dict(
            num_train_timesteps=cfg.num_diffusion_iters,
            beta_schedule=cfg.beta_schedule,
            clip_sample=cfg.clip_sample,
            prediction_type=cfg.prediction_type,
        )
        # two schedulers: set_timesteps() mutates state, training only needs add_noise
        self.train_scheduler = DDPMScheduler(**kwargs)
        self.sample_scheduler = DDPMScheduler(**kwargs)
        self.sample_scheduler.set_timesteps(cfg.num_diffusion_iters)
        self.normalizer = ActionNormalizer(cfg)

    def loss(
        self,
        policy: nn.Module,
        batch: NomadBatch,
        generator: torch.Generator | None = None,
        shard: BatchShard | None = None,
    ) -> LossOutput:
        """alpha * distance MSE (goal-visible samples) + (1 - alpha) * noise MSE (action-masked samples).

        NoMaD reduces the distance MSE to a scalar *before* applying the goal
        mask, so goal-masked samples leak into it; here the mask is applied per
        sample, which is what its code evidently intends.

        ``policy`` is called through ``forward`` (a :class:`NomadPolicy` or the
        DistributedDataParallel module wrapping one). With ``shard``, ``batch``
        holds this rank's rows of a global batch: noise and diffusion steps are
        drawn for the whole global batch (the generator advances exactly as in
        a single process) and sliced, and the losses are the rank's scaled
        share (see :class:`BatchShard`).
        """
        target = self.normalizer.to_model(batch.actions)
        n = target.shape[0] if shard is None else shard.size
        noise = torch.randn((n, *target.shape[1:]), generator=generator, dtype=target.dtype)
        timesteps = torch.randint(0, self.cfg.num_diffusion_iters, (n,), generator=generator)
        if shard is not None:
            noise, timesteps = noise[shard.rows], timesteps[shard.rows]
        noise, timesteps = noise.to(target.device), timesteps.to(target.device)
        noisy = self.train_scheduler.add_noise(target, noise, timesteps)
        cond, noise_pred, dist_pred = policy(batch.obs, batch.goal, batch.goal_mask, noisy, timesteps)
        visible = (~batch.goal_mask).to(dist_pred.dtype)
        dist_sq = (dist_pred - batch.distance) ** 2 * visible
        noise_mse = F.mse_loss(noise_pred, noise, reduction="none").mean(dim=(1, 2))
        if shard is None:
            dist_loss = dist_sq.sum() / visible.sum().clamp_min(1.0)
        else:
            dist_loss = shard.scaled_sum(dist_sq) / max(shard.visible, 1.0)
        diff_loss = _action_masked_mean(noise_mse, batch.action_mask, shard)
        total = self.cfg.alpha * dist_loss + (1.0 - self.cfg.alpha) * diff_loss
        if self.cfg.action_aux_weight > 0:
            core = getattr(policy, "module", policy)  # DistributedDataParallel keeps the policy as .module
            read_mse = F.mse_loss(core.read_out_actions(cond), target, reduction="none").mean(dim=(1, 2))
            total = total + self.cfg.action_aux_weight * _action_masked_mean(read_mse, batch.action_mask, shard)
        return LossOutput(total, diff_loss, dist_loss, noisy, timesteps, noise, noise_pred, cond, shard)

    @torch.no_grad()
    def sample(self, policy: NomadPolicy, cond: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Waypoints (B, T, 2), in waypoint-spacing units, by ``num_diffusion_iters`` DDPM steps."""
        b = cond.shape[0]
        x = torch.randn((b, self.cfg.len_traj_pred, 2), generator=generator).to(cond.device)
        for t in self.sample_scheduler.timesteps:
            eps = policy.predict_noise(x, t.to(cond.device), cond)
            x = self.sample_scheduler.step(eps, t, x, generator=generator).prev_sample
        return self.normalizer.to_waypoints(x)

    @torch.no_grad()
    def sample_groups(
        self,
        policy: NomadPolicy,
        cond: Tensor,
        groups: Sequence[tuple[int, torch.Generator]],
        uncond: Tensor | None = None,
        guidance: float = 1.0,
    ) -> Tensor:
        """:meth:`sample` for consecutive row groups with a noise stream each: ``groups`` is (rows, generator) in row order.

        The noise network runs once per DDPM step over all rows (its cost is
        per call, hardly per row); each group's generator draws that group's
        initial noise and its scheduler steps' variance noise, exactly as
        :meth:`sample` would for those rows alone, so a group's draws do not
        depend on the other groups.

        With ``uncond`` (the same rows' context vectors with the goal masked),
        each step's noise is classifier-free guided (Ho & Salimans 2022):
        eps = eps(uncond) + guidance * (eps(cond) - eps(uncond)), both from one
        network call over the stacked rows. NoMaD trains the two modes it needs
        (goal masking); ``guidance`` > 1 weighs the goal more than it learned to.
        """
        sizes = [int(n) for n, _g in groups]
        if sum(sizes) != cond.shape[0]:
            raise ValueError(f"groups cover {sum(sizes)} rows, cond has {cond.shape[0]}")
        bounds = [0, *accumulate(sizes)]
        spans = [(a, b, g) for a, b, (_n, g) in zip(bounds[:-1], bounds[1:], groups)]
        shape = (self.cfg.len_traj_pred, 2)
        x = torch.cat([torch.randn((b - a, *shape), generator=g) for a, b, g in spans]).to(cond.device)
        both = None if uncond is None else torch.cat([cond, uncond])
        n = cond.shape[0]
        for t in self.sample_scheduler.timesteps:
            if both is None:
                eps = policy.predict_noise(x, t.to(cond.device), cond)
            else:
                e = policy.predict_noise(torch.cat([x, x]), t.to(cond.device), both)
                eps = e[n:] + guidance * (e[:n] - e[n:])
            # the scheduler step is elementwise: per group, so each draws its variance noise from its own generator
            x = torch.cat([self.sample_scheduler.step(eps[a:b], t, x[a:b], generator=g).prev_sample for a, b, g in spans])
        return self.normalizer.to_waypoints(x)


def nomad_optimizer(model: nn.Module, cfg: NomadConfig) -> torch.optim.AdamW:
    """NoMaD's AdamW (its learning rate and weight decay), updating all parameters in one multi-tensor pass.

    On CPU torch defaults to a Python loop over the tensors; ``foreach=True``
    updates the cpu preset's 214 tensors in a few grouped kernels instead and
    gives the same bits (tests/test_policy.py). benchmarks/bench_train.py
    times the whole step it is part of.
    """
    return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
