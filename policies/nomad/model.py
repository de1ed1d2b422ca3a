"""NoMaD's networks: image encoders, transformer fusion with goal masking, distance head.

The observation encoder embeds each of the ``context_size + 1`` frames; the
goal encoder embeds the current frame and the goal image stacked on the
channel axis (6 channels), so it sees both at once, as NoMaD does. The
``context_size + 2`` tokens get sinusoidal positions and go through a
pre-norm GELU transformer encoder. Goal masking removes the goal token from
attention (key padding) *and* from the mean pool, which turns the same
network into the unconditional (exploration) policy. The pooled vector
conditions the noise network and feeds the temporal-distance head.

:class:`NomadPolicy` exposes one method per use (``encode``,
``predict_noise``, ``predict_distance``) instead of NoMaD's
``forward(func_name, ...)`` string dispatch, which hides signatures and
breaks ``DataParallel``/``DistributedDataParallel`` (they only wrap
``forward``); ``forward`` here is the full training pass.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from policies.nomad.config import NomadConfig
from policies.nomad.unet1d import ConditionalUnet1D


def replace_batchnorm_with_groupnorm(module: nn.Module, features_per_group: int = 16) -> nn.Module:
    """Swap every BatchNorm2d for a GroupNorm with C/16 groups, in place.

    NoMaD trains with small, highly correlated batches (consecutive frames);
    batch statistics then drift between training and the single-sample
    inference of a robot, and EMA weights would not cover the BN buffers.
    """
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            groups = max(1, child.num_features // features_per_group)
            setattr(module, name, nn.GroupNorm(groups, child.num_features))
        else:
            replace_batchnorm_with_groupnorm(child, features_per_group)
    return module


class EfficientNetEncoder(nn.Module):
    """EfficientNet-B0 trunk (random init, GroupNorm), global average pool -> 1280 features."""

    out_dim = 1280

    def __init__(self, in_channels: int, dropout: float = 0.0) -> None:
        super().__init__()
        try:
            from efficientnet_pytorch import EfficientNet
        except ImportError:  # pragma: no cover - depends on the environment
            from pipeline.errors import ConfigError

            raise ConfigError(
                "the 'paper' preset needs efficientnet-pytorch: `pip install efficientnet-pytorch` "
                "(or use --preset cpu)"
            ) from None
        net = EfficientNet.from_name("efficientnet-b0", in_channels=in_channels)
        self.net = replace_batchnorm_with_groupnorm(net)
        # NoMaD applies the net's own head dropout after pooling (NoMaD_ViNT.forward); a module, so eval() turns it off
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        feats = self.net.extract_features(x)
        return self.dropout(self.net._avg_pooling(feats).flatten(1))


class ConvEncoder(nn.Module):
    """A small strided conv net for the ``cpu`` preset: one 3x3/2 conv + GroupNorm + SiLU per stage.

    32x32 inputs shrink 32 -> 16 -> 8 -> 4 -> 2 over four stages, then a
    global average pool. GroupNorm for the same reason as the EfficientNet path.
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        cin = in_channels
        for cout in channels:
            layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(max(1, cout // 16), cout), nn.SiLU()]
            cin = cout
        self.net = nn.Sequential(*layers)
        self.out_dim = cin

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x).mean(dim=(2, 3))


def make_image_encoder(cfg: NomadConfig, in_channels: int) -> nn.Module:
    if cfg.encoder == "efficientnet-b0":
        return EfficientNetEncoder(in_channels, cfg.encoder_dropout)
    return ConvEncoder(in_channels, cfg.conv_channels)


def sinusoidal_positions(n: int, dim: int) -> Tensor:
    """(n, dim) fixed sin/cos position table (Vaswani et al.)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(n, dim)
    table[:, 0::2] = torch.sin(pos * div)
    table[:, 1::2] = torch.cos(pos * div[: dim // 2])
    return table


class ContextGoalEncoder(nn.Module):
    """Context frames + goal -> one ``encoding_size`` vector (NoMaD's vision_encoder)."""

    def __init__(self, cfg: NomadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.obs_encoder = make_image_encoder(cfg, 3)
        self.goal_encoder = make_image_encoder(cfg, 6)
        d = cfg.encoding_size
        self.compress_obs = nn.Linear(self.obs_encoder.out_dim, d)
        self.compress_goal = nn.Linear(self.goal_encoder.out_dim, d)
        n_tokens = cfg.num_context_frames + 1
        self.register_buffer("positions", sinusoidal_positions(n_tokens, d), persistent=False)
        layer = nn.TransformerEncoderLayer(
            d_model=d,
            nhead=cfg.mha_num_heads,
            dim_feedforward=cfg.mha_ff_dim,
            dropout=cfg.mha_dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        # the nested-tensor fast path only applies to post-norm layers; say so instead of warning
        self.transformer = nn.TransformerEncoder(layer, num_layers=cfg.mha_num_layers, enable_nested_tensor=False)

    def forward(self, obs: Tensor, goal: Tensor, goal_mask: Tensor) -> Tensor:
        """obs (B, K, 3, H, W) oldest first, goal (B, 3, H, W), goal_mask (B,) bool -> (B, encoding_size)."""
        b, k = obs.shape[:2]
        obs_tokens = self.compress_obs(self.obs_encoder(obs.flatten(0, 1))).view(b, k, -1)
        goal_token = self.compress_goal(self.goal_encoder(torch.cat([obs[:, -1], goal], dim=1)))
        tokens = torch.cat([obs_tokens, goal_token[:, None]], dim=1) + self.positions
        goal_mask = goal_mask.bool()
        padding = torch.zeros(b, k + 1, dtype=torch.bool, device=obs.device)
        padding[:, -1] = goal_mask
        encoded = self.transformer(tokens, src_key_padding_mask=padding)
        keep = (~padding).to(encoded.dtype)[:, :, None]
        return (encoded * keep).sum(1) / keep.sum(1)


class DistanceHead(nn.Module):
    """Temporal distance to the goal from the context vector: encoding-64-16-1 MLP with ReLU."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        layers.append(nn.Linear(d, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, cond: Tensor) -> Tensor:
        return self.net(cond).squeeze(-1)


class NomadPolicy(nn.Module):
    """Vision encoder + ConditionalUnet1D noise net + distance head."""

    def __init__(self, cfg: NomadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.vision_encoder = ContextGoalEncoder(cfg)
        self.noise_pred_net = ConditionalUnet1D(
            input_dim=2,
            global_cond_dim=cfg.encoding_size,
            down_dims=cfg.down_dims,
            diffusion_step_embed_dim=cfg.diffusion_step_embed_dim,
            kernel_size=cfg.kernel_size,
            n_groups=cfg.n_groups,
            cond_predict_scale=cfg.cond_predict_scale,
        )
        self.dist_pred_net = DistanceHead(cfg.encoding_size, cfg.dist_hidden)
        # created last and only when used: the other modules' initial weights, and old checkpoints, stay as they were
        self.action_head = nn.Linear(cfg.encoding_size, cfg.len_traj_pred * 2) if cfg.action_aux_weight > 0 else None

    def encode(self, obs: Tensor, goal: Tensor, goal_mask: Tensor) -> Tensor:
        return self.vision_encoder(obs, goal, goal_mask)

    def predict_noise(self, noisy_actions: Tensor, timesteps: Tensor | int, cond: Tensor) -> Tensor:
        return self.noise_pred_net(noisy_actions, timesteps, cond)

    def predict_distance(self, cond: Tensor) -> Tensor:
        return self.dist_pred_net(cond)

    def read_out_actions(self, cond: Tensor) -> Tensor:
        """The auxiliary linear read-out (``policy.action_aux_weight``): (B, T, 2) normalised actions."""
        assert self.action_head is not None, "policy.action_aux_weight is 0: no read-out"
        return self.action_head(cond).view(cond.shape[0], self.cfg.len_traj_pred, 2)

    def forward(self, obs: Tensor, goal: Tensor, goal_mask: Tensor, noisy_actions: Tensor, timesteps: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(context vector, predicted noise, predicted distance) in one call."""
        cond = self.encode(obs, goal, goal_mask)
        return cond, self.predict_noise(noisy_actions, timesteps, cond), self.predict_distance(cond)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
