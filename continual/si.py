"""``si``: Synaptic Intelligence (Zenke et al. 2017).

Per optimizer step, with g the gradient of the *task* loss alone (the policy
loss, without the SI penalty) and Delta the parameter change the step made:

    w += -g * Delta                              (path integral of the task-loss decrease)

The step itself follows the penalised gradient, but the importance measures
how much each parameter moved the task loss, as in Zenke et al.'s reference
code (pathint), which integrates the unregularised gradient. The penalty's
gradient is known in closed form, lambda * Omega * (theta - theta*), so
``before_step`` subtracts it from the summed gradient ``backward`` left
instead of running a second backward pass. The trainer calls the hook before
gradient clipping, so the subtraction sees the unclipped sum.

At the end of a scene, with D = theta_end - theta_start:

    Omega += max(w / (D^2 + xi), 0);  w <- 0;  theta* <- theta_end

and later scenes add ``(lambda / 2) * sum Omega (theta - theta*)^2``. The clamp
at 0 is a guard: with Adam's momentum a parameter can end up with w < 0, and
a negative Omega would *reward* moving it, an unbounded loss. On plain
gradient descent w >= 0 and the clamp never acts (see tests/test_continual_si.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

# torch is imported where it is used, so that the method table (continual.registry) loads without it
from continual.base import ContinualMethod, MethodSpec, to_model_device, trainable

if TYPE_CHECKING:
    import torch
    from torch import Tensor

    from policies.nomad.batch import NomadBatch
    from policies.nomad.diffusion import LossOutput
    from continual.hooks import StepInfo, TrainContext


class SIState:
    """The SI bookkeeping for a list of parameters, independent of the trainer (unit-testable)."""

    def __init__(self, params: list[torch.nn.Parameter], xi: float) -> None:
        import torch

        self.params = params
        self.xi = xi
        self.w = [torch.zeros_like(p) for p in params]
        self.omega: list[Tensor] | None = None
        self.star: list[Tensor] | None = None
        self.start = [p.detach().clone() for p in params]
        self._before: list[Tensor] | None = None
        self._grad: list[Tensor] | None = None

    def begin(self) -> None:
        self.start = [p.detach().clone() for p in self.params]

    def before_step(self, lam: float = 0.0) -> None:
        """Record theta and the task-loss gradient; ``lam`` is the penalty strength the loss was built with."""
        import torch

        self._before = [p.detach().clone() for p in self.params]
        grads = [p.grad.detach().clone() if p.grad is not None else torch.zeros_like(p) for p in self.params]
        if lam and self.omega is not None and self.star is not None:
            # d/dtheta (lam / 2) sum Omega (theta - theta*)^2 = lam Omega (theta - theta*)
            grads = [g - lam * o * (p.detach() - s) for g, o, p, s in zip(grads, self.omega, self.params, self.star)]
        self._grad = grads

    def after_step(self) -> None:
        assert self._before is not None and self._grad is not None, "before_step must run first"
        for w, p, b, g in zip(self.w, self.params, self._before, self._grad):
            w.add_(-g * (p.detach() - b))
        self._before = self._grad = None

    def end(self) -> None:
        import torch

        new = [torch.clamp(w / ((p.detach() - s) ** 2 + self.xi), min=0.0) for w, p, s in zip(self.w, self.params, self.start)]
        self.omega = new if self.omega is None else [o + n for o, n in zip(self.omega, new)]
        self.w = [torch.zeros_like(p) for p in self.params]
        self.star = [p.detach().clone() for p in self.params]

    def penalty(self, lam: float) -> Tensor | None:
        import torch

        if self.omega is None or self.star is None:
            return None
        total = sum(((o * (p - s) ** 2).sum() for o, p, s in zip(self.omega, self.params, self.star)), torch.zeros(()))
        return 0.5 * lam * total


class SynapticIntelligence(ContinualMethod):
    spec = MethodSpec("si", "NoMaD-CL + SI", "SI", ("si_lambda", "si_xi"))

    def __init__(self, config: Any, seed: int = 0) -> None:
        super().__init__(config)
        self.state: SIState | None = None

    def _ensure(self, ctx: TrainContext) -> SIState:
        if self.state is None:
            self.state = SIState(trainable(ctx.model), self.config.si_xi)
        return self.state

    def begin_scene(self, ctx: TrainContext) -> None:
        self._ensure(ctx).begin()

    def extra_loss(self, out: LossOutput, batch: NomadBatch, ctx: TrainContext) -> Tensor | None:
        if self.config.si_lambda == 0:
            return None
        return self._ensure(ctx).penalty(self.config.si_lambda)

    def before_optimizer_step(self, ctx: TrainContext) -> None:
        self._ensure(ctx).before_step(self.config.si_lambda)

    def after_optimizer_step(self, step: StepInfo, ctx: TrainContext) -> None:
        self._ensure(ctx).after_step()

    def end_scene(self, ctx: TrainContext) -> None:
        self._ensure(ctx).end()

    def state_dict(self) -> dict[str, Any]:
        s = self.state
        if s is None:
            return {}
        return {"w": s.w, "omega": s.omega, "star": s.star, "start": s.start}

    def load_state_dict(self, state: dict[str, Any], ctx: TrainContext) -> None:
        if not state:
            return
        s = self._ensure(ctx)
        s.w, s.omega, s.star, s.start = (to_model_device(state[k], ctx.model) for k in ("w", "omega", "star", "start"))


__all__ = ["SIState", "SynapticIntelligence"]
