"""The tensors one training or evaluation step of the NoMaD policy consumes."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor


@dataclass
class NomadBatch:
    """A batch of B samples, already on the model's device.

    ``actions`` are the ground-truth waypoints in the current robot frame,
    divided by the scene's waypoint spacing (so one nominal step ~ 1.0);
    they are *positions*, not deltas: the diffusion target is derived from
    them by :meth:`policies.nomad.diffusion.ActionNormalizer.to_model`.
    """

    obs: Tensor  # (B, K, 3, H, W) float, ImageNet-normalised, oldest frame first
    goal: Tensor  # (B, 3, H, W) float, ImageNet-normalised
    actions: Tensor  # (B, T, 2) float
    distance: Tensor  # (B,) float, temporal distance label (max_dist_cat for negatives)
    action_mask: Tensor  # (B,) float, 1 where the action is supervised
    goal_mask: Tensor  # (B,) bool, True = goal hidden (unconditional sample)

    def __len__(self) -> int:
        return int(self.obs.shape[0])
