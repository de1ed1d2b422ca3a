"""``lwf``: Learning without Forgetting for a diffusion policy (distil the predicted noise).

At the end of each scene a frozen copy of the model becomes the teacher.
While training the next scenes, every step feeds the teacher the *same*
inputs the student just saw -- context and goal images, goal mask, the noised
actions x_t and the diffusion steps t -- and adds

    lambda * MSE(eps_student(x_t, t, cond_student), eps_teacher(x_t, t, cond_teacher))

where each network computes its own condition from the images, so the whole
image-to-noise map is distilled, not only the U-Net. The teacher runs in eval
mode (no dropout) under ``no_grad``. It uses the current batch (the new
scene's data, classic LwF); with no memory there are no replay samples.
In data-parallel training the MSE is each rank's share of the mean over the
global batch (:class:`policies.nomad.diffusion.BatchShard`), like the policy loss.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any

# torch is imported where it is used, so that the method table (continual.registry) loads without it
from continual.base import ContinualMethod, MethodSpec

if TYPE_CHECKING:
    from torch import Tensor, nn

    from policies.nomad.batch import NomadBatch
    from policies.nomad.diffusion import LossOutput
    from policies.nomad.model import NomadPolicy
    from continual.hooks import TrainContext


def freeze(model: nn.Module) -> nn.Module:
    teacher = copy.deepcopy(model).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    return teacher


def distillation_loss(teacher: NomadPolicy, out: LossOutput, batch: NomadBatch) -> Tensor:
    """MSE between the student's noise prediction in ``out`` and the teacher's on the same inputs."""
    import torch
    import torch.nn.functional as F

    with torch.no_grad():
        cond = teacher.encode(batch.obs, batch.goal, batch.goal_mask)
        target = teacher.predict_noise(out.noisy_actions, out.timesteps, cond)
    if out.shard is None:
        return F.mse_loss(out.noise_pred, target)
    return out.shard.mean(F.mse_loss(out.noise_pred, target, reduction="none").mean(dim=(1, 2)))


class LwF(ContinualMethod):
    spec = MethodSpec("lwf", "NoMaD-CL + LwF", "LwF", ("lwf_lambda",))

    def __init__(self, config: Any, seed: int = 0) -> None:
        super().__init__(config)
        self.teacher: NomadPolicy | None = None

    def extra_loss(self, out: LossOutput, batch: NomadBatch, ctx: TrainContext) -> Tensor | None:
        if self.teacher is None or self.config.lwf_lambda == 0:
            return None
        return self.config.lwf_lambda * distillation_loss(self.teacher, out, batch)

    def end_scene(self, ctx: TrainContext) -> None:
        self.teacher = freeze(ctx.model)  # type: ignore[assignment]

    def state_dict(self) -> dict[str, Any]:
        return {"teacher": self.teacher.state_dict() if self.teacher is not None else None}

    def load_state_dict(self, state: dict[str, Any], ctx: TrainContext) -> None:
        if state.get("teacher") is None:
            self.teacher = None
            return
        teacher = freeze(ctx.model)
        teacher.load_state_dict(state["teacher"])
        self.teacher = teacher  # type: ignore[assignment]
