"""Configuration of the NoMaD policy and its two presets.

:class:`NomadConfig` holds everything that defines the policy: how samples
are cut from trajectories, the network sizes, the diffusion process, the
loss and the optimiser recipe NoMaD trains it with. The defaults are the
reference values of NoMaD's public training code (``config/nomad.yaml``), so
``NomadConfig()`` *is* the ``paper`` preset.

Presets
-------
``paper``
    The exact NoMaD sizes: 96x96 input, EfficientNet-B0 observation encoder
    and a 6-channel EfficientNet-B0 goal encoder (random init, BatchNorm ->
    GroupNorm), 1280 -> 256 projection, 4-layer / 4-head transformer with
    feed-forward 1024, ConditionalUnet1D down_dims (64, 128, 256), distance
    head 256-64-16-1, batch 256, AdamW lr 1e-4; 18.3 M parameters (NoMaD
    reports ~19 M). For GPUs: one EfficientNet-B0 forward+backward over 160
    images of 96x96 takes ~6 s on the 2-core demo machine.
``cpu``
    Same structure, sized so that the nine-method, five-scene demo trains on
    two CPU cores in about 20 minutes: 32x32 input, a 4-stage strided conv
    encoder (channels 16-32-64-96, GroupNorm, SiLU) for observations and
    goals instead of EfficientNet-B0, 96-d tokens, a 2-layer / 4-head
    transformer (feed-forward 192), down_dims (32, 64, 128) with a 32-d
    diffusion-step embedding, distance head 96-64-16-1, batch 32 (1.06 M
    parameters, ~13 optimizer steps/s on one core),
    lr 3e-3 (batch 32 and ~160 steps per scene instead of 256 and tens of
    thousands; on demo scene A after 12 epochs, SR at delta 2: lr 1e-4 0%
    (loss still 0.38), 1e-3 25%, 3e-3 35-50%), warm-up 1 epoch of the 12 the
    demo trains per scene.
    Everything else (context 4 frames, 8 waypoints, goal offsets 0..20,
    negatives, goal masking 0.5, 10 DDPM steps, squaredcos_cap_v2, clipping,
    epsilon prediction, alpha 1e-4, EMA power 0.75) is NoMaD's.

Any field can be overridden per run (``--set policy.lr=3e-4``); overrides are
part of the run id, so a changed config is a new run, never a silent resume.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

EncoderKind = Literal["efficientnet-b0", "conv"]
#: the schedules diffusers' DDPMScheduler implements
BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2", "laplace", "sigmoid")


#: Upper bound of ``action_aux_weight``. NoMaD's two loss terms weigh at most 1 (alpha, 1 - alpha); a read-out
#: weighted beyond 100 drowns them, and a weight near float32's range (1e308 was accepted) makes the first loss
#: infinite, which the trainer then reports as a diverged run and blames on the learning rate.
MAX_ACTION_AUX_WEIGHT = 100.0
#: Range of ``camera_fov_deg``. The focal length is (W / 2) / tan(fov / 2): towards 180 deg it goes to 0 (179.9999999
#: was accepted: f = 7e-9 px, so a 1-pixel shift stood for a 90 deg turn), towards 0 to infinity (no shift stands for
#: any turn). Pinhole cameras, and the simulator's (90 deg), lie well inside.
MIN_CAMERA_FOV_DEG, MAX_CAMERA_FOV_DEG = 1.0, 170.0


@dataclass(frozen=True)
class NomadConfig:
    """One NoMaD policy: sample construction, networks, diffusion, loss, optimiser."""

    # ---- samples (NoMaD's ViNT_Dataset) ------------------------------------
    #: context frames before the current one (NoMaD context_size 3 -> 4 frames, oldest first)
    context_size: int = 3
    #: predicted waypoints (len_traj_pred)
    len_traj_pred: int = 8
    #: goal offsets are drawn uniformly from min_dist_cat..max_dist_cat frames; 0 = negative
    min_dist_cat: int = 0
    max_dist_cat: int = 20
    #: actions are supervised only when min_action_distance < distance < max_action_distance
    min_action_distance: int = 3
    max_action_distance: int = 20
    #: per-sample probability of masking the goal (unconditional / exploration mode)
    goal_mask_prob: float = 0.5
    #: NoMaD's action_stats: deltas (in waypoint-spacing units) are mapped from [min, max] to [-1, 1]
    action_min: tuple[float, float] = (-2.5, -4.0)
    action_max: tuple[float, float] = (5.0, 4.0)
    #: input images are resized to (height, width); NoMaD: 96x96 after a 4:3 centre crop
    image_size: tuple[int, int] = (96, 96)
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    #: simulated heading errors in training (0: off, as NoMaD): each training sample's views shift
    #: horizontally by k pixels, |k| <= this, and its waypoint labels rotate by -atan(k / f), the turn that
    #: shift stands for (f: the policy image's focal length in pixels, from ``camera_fov_deg``)
    yaw_augment_px: int = 0
    #: horizontal field of view of the training images as decoded, i.e. after decode's crop to the policy's
    #: aspect (the simulator's cameras: 90, which the crop leaves whole); a wider camera cropped to 4:3 shows less
    #: than its lens's field of view: give what the frames show, 2 atan((w1 / w0) tan(fov / 2)) for a crop of w0 to w1 pixels
    camera_fov_deg: float = 90.0

    # ---- vision encoder + fusion -------------------------------------------
    encoder: EncoderKind = "efficientnet-b0"
    #: channels of the strided conv stages when ``encoder == "conv"``
    conv_channels: tuple[int, ...] = (16, 32, 64, 96)
    #: dropout on the pooled EfficientNet features while training: NoMaD keeps EfficientNet-B0's head
    #: dropout (p = 0.2) on both encoders' features; the ``conv`` encoder has none
    encoder_dropout: float = 0.2
    #: token width; EfficientNet's 1280 features are projected to it
    encoding_size: int = 256
    mha_num_layers: int = 4
    mha_num_heads: int = 4
    mha_ff_dim: int = 1024
    #: dropout inside the transformer layers (torch's default, as NoMaD leaves it)
    mha_dropout: float = 0.1

    # ---- noise network (ConditionalUnet1D) ---------------------------------
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 3
    n_groups: int = 8
    diffusion_step_embed_dim: int = 256
    #: FiLM with scale and bias (True) or bias only (False, NoMaD)
    cond_predict_scale: bool = False

    # ---- distance head -----------------------------------------------------
    dist_hidden: tuple[int, ...] = (64, 16)

    # ---- diffusion (diffusers DDPMScheduler) -------------------------------
    num_diffusion_iters: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    prediction_type: str = "epsilon"

    # ---- loss --------------------------------------------------------------
    #: loss = alpha * distance MSE + (1 - alpha) * masked noise MSE
    alpha: float = 1e-4
    #: + this weight x the MSE of a linear read-out of the context vector against the (normalised)
    #: actions, action-masked samples (0: off, as NoMaD). The noise loss alone teaches the encoders
    #: slowly what the actions depend on; the read-out asks the context vector to carry it.
    action_aux_weight: float = 0.0

    # ---- optimiser recipe --------------------------------------------------
    lr: float = 1e-4
    #: AdamW's weight decay; NoMaD passes none, so torch's default 0.01 applies
    weight_decay: float = 0.01
    batch_size: int = 256
    #: linear warm-up epochs of the cosine schedule (restarted at every scene)
    warmup_epochs: float = 4.0
    #: EMA decay 1 - (1 + step)^-power, capped at ema_max_decay (NoMaD's EMAModel(power=0.75))
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    #: gradient-norm clip; None = no clipping (NoMaD does not clip)
    grad_clip_norm: float | None = None

    def __post_init__(self) -> None:
        from pipeline.errors import ConfigError

        problems = []
        if self.context_size < 0 or self.len_traj_pred < 1:
            problems.append("context_size must be >= 0 and len_traj_pred >= 1")
        if not 0 <= self.min_dist_cat < self.max_dist_cat:
            problems.append("need 0 <= min_dist_cat < max_dist_cat")
        if not 0.0 <= self.goal_mask_prob <= 1.0:
            problems.append("goal_mask_prob must lie in [0, 1]")
        if any(lo >= hi for lo, hi in zip(self.action_min, self.action_max)):
            problems.append("action_min must be below action_max in every coordinate")
        if self.mha_num_heads > 0 and self.encoding_size % self.mha_num_heads:  # a 0 is reported below
            problems.append(f"encoding_size {self.encoding_size} is not divisible by mha_num_heads {self.mha_num_heads}")
        if self.n_groups > 0 and any(d % self.n_groups for d in self.down_dims):
            problems.append(f"every down_dims entry must be divisible by n_groups {self.n_groups}")
        if self.len_traj_pred % (2 ** (len(self.down_dims) - 1)):
            problems.append(f"len_traj_pred {self.len_traj_pred} must be divisible by 2^(len(down_dims)-1) for the U-Net")
        if self.num_diffusion_iters < 1 or self.batch_size < 1 or self.lr <= 0:
            problems.append("num_diffusion_iters, batch_size and lr must be positive")
        if min(self.image_size) < 16:
            problems.append(f"image_size {self.image_size} is below 16 pixels")
        # Below: values torch or diffusers refuse only while the model is built (a traceback), or
        # accept and train nonsense without a sign (a negative alpha maximises the distance loss,
        # a zero clip norm or image_std stops learning or gives NaN inputs).
        if self.min_action_distance >= self.max_action_distance:
            problems.append("min_action_distance must be below max_action_distance (no action would be supervised)")
        if min(self.image_std) <= 0:
            problems.append("image_std must be > 0 in every channel")
        sizes = {"encoding_size": self.encoding_size, "mha_num_layers": self.mha_num_layers, "mha_num_heads": self.mha_num_heads,
                 "mha_ff_dim": self.mha_ff_dim, "kernel_size": self.kernel_size, "n_groups": self.n_groups,
                 "diffusion_step_embed_dim": self.diffusion_step_embed_dim}  # fmt: skip
        small = [f"{k}={v}" for k, v in sizes.items() if v < 1]
        if small:
            problems.append(f"{', '.join(small)} must be >= 1")
        if not self.down_dims:  # conv_channels and dist_hidden may be empty: no conv stage, a linear head
            problems.append("down_dims must list at least one width")
        layers = {"down_dims": self.down_dims, "conv_channels": self.conv_channels, "dist_hidden": self.dist_hidden}
        bad_layers = [k for k, v in layers.items() if v and min(v) < 1]
        if bad_layers:
            problems.append(f"every width in {', '.join(bad_layers)} must be >= 1")
        if not 0.0 <= self.mha_dropout < 1.0 or not 0.0 <= self.alpha <= 1.0:
            problems.append("mha_dropout must lie in [0, 1) and alpha in [0, 1]")
        if self.weight_decay < 0 or self.warmup_epochs < 0 or self.ema_power <= 0 or not 0.0 <= self.ema_max_decay < 1.0:
            problems.append("weight_decay and warmup_epochs must be >= 0, ema_power > 0 and ema_max_decay in [0, 1)")
        if self.grad_clip_norm is not None and self.grad_clip_norm <= 0:
            problems.append("grad_clip_norm must be > 0 (or unset for no clipping)")
        if self.beta_schedule not in BETA_SCHEDULES:
            problems.append(f"beta_schedule {self.beta_schedule!r} is not one of {', '.join(BETA_SCHEDULES)}")
        if self.prediction_type != "epsilon":  # the loss regresses the noise; a sampler told otherwise misreads it
            problems.append(f"prediction_type {self.prediction_type!r}: only 'epsilon' is trained")
        if not 0.0 <= self.encoder_dropout < 1.0:  # also NaN
            problems.append(f"encoder_dropout must lie in [0, 1), got {self.encoder_dropout}")
        problems.extend(self._heading_problems())
        if problems:
            raise ConfigError("policy config: " + "; ".join(problems))

    def _heading_problems(self) -> list[str]:
        """What is wrong with the read-out weight and the heading augmentation (empty: nothing).

        Checked for type as well: a Python caller's ``NomadConfig(yaw_augment_px=2.5)`` was accepted and
        handed the trainer a fractional pixel count, ``NomadConfig(camera_fov_deg="90")`` ended in a
        TypeError from the comparison below (``--set`` converts its values before they get here).
        """
        out: list[str] = []
        w = self.action_aux_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)):
            out.append(f"action_aux_weight must be a number, got {w!r}")
        elif not 0.0 <= w <= MAX_ACTION_AUX_WEIGHT:
            out.append(f"action_aux_weight must lie in 0..{MAX_ACTION_AUX_WEIGHT:g} (0: off), got {w}")
        k, half = self.yaw_augment_px, self.image_size[1] // 2
        if isinstance(k, bool) or not isinstance(k, int):
            out.append(f"yaw_augment_px must be a whole number of pixels, got {k!r}")
        elif not 0 <= k < half:
            # from half the width on, most of the shifted view would be the repeated edge column
            out.append(f"yaw_augment_px must lie in 0..{half - 1} (under half the policy image's width {self.image_size[1]}), got {k}")
        fov = self.camera_fov_deg
        if isinstance(fov, bool) or not isinstance(fov, (int, float)):
            out.append(f"camera_fov_deg must be a number, got {fov!r}")
        elif not MIN_CAMERA_FOV_DEG <= fov <= MAX_CAMERA_FOV_DEG:
            out.append(f"camera_fov_deg must lie in {MIN_CAMERA_FOV_DEG:g}..{MAX_CAMERA_FOV_DEG:g} degrees, got {fov}")
        elif fov != 90.0 and k == 0:
            # to_dict drops the field when yaw_augment_px is 0 (it changes nothing then), so the run id would
            # be the run without it: a setting that is silently ignored
            out.append(f"camera_fov_deg={fov:g} only matters with yaw_augment_px > 0: set policy.yaw_augment_px too, or leave camera_fov_deg at 90")
        return out

    @property
    def num_context_frames(self) -> int:
        return self.context_size + 1

    @property
    def focal_px(self) -> float:
        """The policy image's horizontal focal length in pixels (pinhole camera)."""
        return (self.image_size[1] / 2.0) / math.tan(math.radians(self.camera_fov_deg) / 2.0)

    def to_dict(self) -> dict[str, Any]:
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
        # runs trained before these options keep their settings (and run ids)
        if not d["yaw_augment_px"]:
            del d["yaw_augment_px"], d["camera_fov_deg"]
        if not d["action_aux_weight"]:
            del d["action_aux_weight"]
        if d["encoder"] == "conv":
            del d["encoder_dropout"]  # it changes nothing there, and the cpu preset's runs keep their ids
        return d

    def replace(self, **changes: Any) -> NomadConfig:
        """A copy with ``changes`` applied, converted to the fields' types; unknown names are an error."""
        from pipeline.overrides import replace_fields

        return replace_fields(self, "policy", changes)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NomadConfig:
        if "encoder_dropout" not in data and data.get("encoder", cls.encoder) != "conv":
            # an EfficientNet run stored before the field was trained without the dropout: resumed, it goes on without
            data = {**data, "encoder_dropout": 0.0}
        return cls().replace(**data)


def paper_preset() -> NomadConfig:
    """NoMaD's reference sizes (its ``config/nomad.yaml``)."""
    return NomadConfig()


def cpu_preset() -> NomadConfig:
    """The 2-core demo preset; sizes and the reasons are in the module docstring."""
    return NomadConfig(
        image_size=(32, 32),
        encoder="conv",
        conv_channels=(16, 32, 64, 96),
        encoding_size=96,
        mha_num_layers=2,
        mha_num_heads=4,
        mha_ff_dim=192,
        down_dims=(32, 64, 128),
        diffusion_step_embed_dim=32,
        batch_size=32,
        lr=3e-3,
        warmup_epochs=1.0,
    )


PRESETS = {"paper": paper_preset, "cpu": cpu_preset}


def preset(name: str, **overrides: Any) -> NomadConfig:
    """The named preset with ``overrides`` applied."""
    from pipeline.errors import ConfigError

    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}")
    return PRESETS[name]().replace(**overrides)


__all__ = ["NomadConfig", "PRESETS", "preset", "paper_preset", "cpu_preset"]
