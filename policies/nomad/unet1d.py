"""The noise network: a 1D temporal U-Net conditioned by FiLM (Chi et al.'s ConditionalUnet1D).

Input is a noisy action sequence (B, T, input_dim); output is the predicted
noise of the same shape. The condition is the diffusion step (sinusoidal
embedding -> MLP) concatenated with a global vector (NoMaD: the 256-d
observation/goal context). Every residual block adds a per-channel FiLM
term computed from that condition after its first convolution; NoMaD uses the
bias-only variant (``cond_predict_scale=False``), scale+bias is available.

Layout: one level per entry of ``down_dims``; each level has two residual
blocks and halves the length (a stride-2 conv) except the last; two blocks
in the middle; the up path mirrors it with skip connections from the
lower levels and transposed-conv upsampling; a final conv block and a 1x1 conv return to
``input_dim``. With T = 8 and three levels the lengths are 8 -> 4 -> 2.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class SinusoidalStepEmbedding(nn.Module):
    """Transformer-style sin/cos embedding of the integer diffusion step."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"step embedding dim must be even, got {dim}")
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
        args = t.float()[:, None] * freqs[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class ConvBlock1d(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, cin: int, cout: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(cin, cout, kernel, padding=kernel // 2),
            nn.GroupNorm(groups, cout),
            nn.Mish(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class FiLMResidualBlock1d(nn.Module):
    """Two conv blocks; FiLM from the condition between them; 1x1 residual when widths differ."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int, predict_scale: bool) -> None:
        super().__init__()
        self.first = ConvBlock1d(cin, cout, kernel, groups)
        self.second = ConvBlock1d(cout, cout, kernel, groups)
        self.predict_scale = predict_scale
        self.cout = cout
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, cout * (2 if predict_scale else 1)))
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        out = self.first(x)
        film = self.film(cond)[:, :, None]  # (B, C or 2C, 1): broadcast over time
        if self.predict_scale:
            scale, bias = film[:, : self.cout], film[:, self.cout :]
            out = scale * out + bias
        else:
            out = out + film
        out = self.second(out)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """eps_theta(x_t, t, global_cond) for action sequences (B, T, input_dim)."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        down_dims: tuple[int, ...] = (64, 128, 256),
        diffusion_step_embed_dim: int = 256,
        kernel_size: int = 3,
        n_groups: int = 8,
        cond_predict_scale: bool = False,
    ) -> None:
        super().__init__()
        dsed = diffusion_step_embed_dim
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(dsed),
            nn.Linear(dsed, dsed * 4),
            nn.Mish(),
            nn.Linear(dsed * 4, dsed),
        )
        cond_dim = dsed + global_cond_dim
        widths = [input_dim, *down_dims]
        pairs = list(zip(widths[:-1], widths[1:]))

        def block(cin: int, cout: int) -> FiLMResidualBlock1d:
            return FiLMResidualBlock1d(cin, cout, cond_dim, kernel_size, n_groups, cond_predict_scale)

        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(
                nn.ModuleList([block(cin, cout), block(cout, cout), nn.Conv1d(cout, cout, 3, 2, 1) if not last else nn.Identity()])
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        # every up level upsamples, mirroring the len(down_dims) - 1 downsamplings; the skip of the
        # first (full-length) level is not consumed, as in the reference architecture
        for cin, cout in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([block(cout * 2, cin), block(cin, cin), nn.ConvTranspose1d(cin, cin, 4, 2, 1)]))
        start = down_dims[0]
        self.head = nn.Sequential(ConvBlock1d(start, start, kernel_size, n_groups), nn.Conv1d(start, input_dim, 1))

    def forward(self, sample: Tensor, timestep: Tensor | int, global_cond: Tensor) -> Tensor:
        x = sample.transpose(1, 2)  # (B, C, T)
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], dtype=torch.long, device=sample.device)
        if timestep.dim() == 0:
            timestep = timestep[None]
        timestep = timestep.expand(x.shape[0])
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        skips = []
        for first, second, downsample in self.down:
            x = second(first(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for m in self.mid:
            x = m(x, cond)
        for first, second, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = second(first(x, cond), cond)
            x = upsample(x)
        return self.head(x).transpose(1, 2)
