"""``ewc``: online Elastic Weight Consolidation with a diagonal empirical Fisher.

After each scene (the "online" form of Schwarz et al., "Progress & Compress", 2018):

    F_new = mean over B mini-batches of (d loss / d theta)^2   (model in eval mode)
    F     = gamma * F + F_new
    theta* = the weights at the end of the scene

and while training later scenes the loss gets ``lambda * sum F (theta - theta*)^2``.
The loss whose gradient is squared is the policy's own training loss on the
finished scene's samples (fresh noise and diffusion steps per batch), i.e. the
empirical Fisher of the diffusion objective. The paper estimates it "from
replay samples"; EWC keeps no replay memory, so it uses the scene's training
set, which is what the replay samples of that scene would have been drawn from.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

# torch is imported where it is used, so that the method table (continual.registry) loads without it
from continual.base import ContinualMethod, MethodSpec, parameters_snapshot, to_model_device, trainable

if TYPE_CHECKING:
    from torch import Tensor, nn

    from policies.nomad.batch import NomadBatch
    from policies.nomad.diffusion import LossOutput
    from continual.hooks import TrainContext


def empirical_fisher(model: nn.Module, loss_fn: Callable[[Any], Tensor], batches: Iterable[Any]) -> list[Tensor]:
    """Diagonal empirical Fisher: the mean over ``batches`` of the squared gradient of ``loss_fn(batch)``.

    The model is put in eval mode (no dropout) while the gradients are taken
    and restored afterwards; ``.grad`` is left zeroed.
    """
    import torch

    params = trainable(model)
    fisher = [torch.zeros_like(p) for p in params]
    was_training = model.training
    model.eval()
    n = 0
    for batch in batches:
        model.zero_grad(set_to_none=True)
        loss_fn(batch).backward()
        for f, p in zip(fisher, params):
            if p.grad is not None:
                f.add_(p.grad.detach() ** 2)
        n += 1
    model.zero_grad(set_to_none=True)
    model.train(was_training)
    if n == 0:
        return fisher
    return [f / n for f in fisher]


def ewc_penalty(params: Iterable[Tensor], fisher: Iterable[Tensor], anchor: Iterable[Tensor], lam: float) -> Tensor:
    """lambda * sum_i F_i (theta_i - theta*_i)^2."""
    total: Tensor | None = None
    for p, f, a in zip(params, fisher, anchor):
        term = (f * (p - a) ** 2).sum()
        total = term if total is None else total + term
    assert total is not None, "no parameters"
    return lam * total


#: the batch size ``ContinualConfig.ewc_lambda``'s default was chosen at (the ``cpu`` preset's)
TUNED_BATCH = 32


class EWC(ContinualMethod):
    spec = MethodSpec("ewc", "NoMaD-CL + EWC", "EWC", ("ewc_lambda", "ewc_gamma", "ewc_fisher_batches"))

    def setting_warnings(self, batch_size: int) -> list[str]:
        # the mini-batch Fisher shrinks about as 1 / batch size (ContinualConfig's docstring), so the default
        # strength chosen at 32 is another regulariser at another batch size: a row that looks like EWC's is not
        if batch_size == TUNED_BATCH or self.config.ewc_lambda != type(self.config)().ewc_lambda:
            return []
        scaled = self.config.ewc_lambda * batch_size / TUNED_BATCH
        return [
            f"WARNING ewc: method.ewc_lambda {self.config.ewc_lambda:g} was chosen at batch size {TUNED_BATCH}; its Fisher "
            f"(squared mini-batch gradients) shrinks about as 1/batch size, so at {batch_size} the penalty is about "
            f"{batch_size / TUNED_BATCH:.3g}x {'weaker' if batch_size > TUNED_BATCH else 'stronger'}: "
            f"--set method.ewc_lambda={scaled:g} keeps its strength"
        ]

    def __init__(self, config: Any, seed: int = 0) -> None:
        super().__init__(config)
        self.fisher: list[Tensor] | None = None
        self.anchor: list[Tensor] | None = None

    def extra_loss(self, out: LossOutput, batch: NomadBatch, ctx: TrainContext) -> Tensor | None:
        if self.fisher is None or self.anchor is None or self.config.ewc_lambda == 0:
            return None
        return ewc_penalty(trainable(ctx.model), self.fisher, self.anchor, self.config.ewc_lambda)

    def end_scene(self, ctx: TrainContext) -> None:
        batches = ctx.scene_batches(self.config.ewc_fisher_batches)
        new = empirical_fisher(ctx.model, lambda b: ctx.policy_loss(b).total, batches)
        if self.fisher is None:
            self.fisher = new
        else:
            self.fisher = [self.config.ewc_gamma * f + n for f, n in zip(self.fisher, new)]
        self.anchor = parameters_snapshot(ctx.model)

    def state_dict(self) -> dict[str, Any]:
        return {"fisher": self.fisher, "anchor": self.anchor}

    def load_state_dict(self, state: dict[str, Any], ctx: TrainContext) -> None:
        self.fisher = to_model_device(state.get("fisher"), ctx.model)
        self.anchor = to_model_device(state.get("anchor"), ctx.model)
