"""NoMaD's exponential moving average of the policy weights, computed as diffusers' ``EMAModel`` does.

NoMaD averages with diffusers' ``EMAModel(model, power=0.75)``: decay
1 - (1 + step)^-0.75, capped at 0.9999. Two traps come with it. The current
diffusers API ignores ``power`` unless ``use_ema_warmup=True`` (without it
the decay is (1 + step) / (10 + step)), and importing
``diffusers.training_utils`` imports diffusers' whole model zoo, transformers
and scipy.stats: 3.5 s of every `train` and `eval` process on the project's
2-core machine, for a class whose update the trainer had already replaced by
one fused call. So the average lives here, in a few lines:

* the decay is ``EMAModel.get_decay`` with ``use_ema_warmup=True,
  inv_gamma=1, update_after_step=0, min_decay=0``;
* the update is ``EMAModel.step`` with ``foreach=True``: frozen parameters
  are copied, the others move by s - w (s - p) with w = 1 - decay; once w is
  below 0.5 (from the third step on) as ``torch._foreach_lerp_`` s + w (p - s),
  the same fused multiply-add and the same bits without the temporary copy of
  every weight;
* the checkpoint is ``EMAModel.state_dict``'s dict (the same keys), so
  checkpoints written through diffusers load here and the other way round.

``tests/test_policy.py`` holds this class to diffusers' ``EMAModel`` step by
step, warm-up and frozen parameters included.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn

# EMAModel's settings that NoMaD's schedule fixes; kept in the checkpoint under diffusers' names
_FIXED = {"min_decay": 0.0, "update_after_step": 0, "use_ema_warmup": True, "inv_gamma": 1.0}


class EmaWeights:
    """The averaged copy of a module's parameters, with NoMaD's power warm-up."""

    def __init__(self, module: nn.Module, power: float, max_decay: float) -> None:
        if not 0.0 <= max_decay <= 1.0:
            raise ValueError(f"ema max_decay must lie in [0, 1], got {max_decay}")
        self.power = float(power)
        self.max_decay = float(max_decay)
        self.steps = 0  # EMAModel's optimization_step, which the decay depends on
        self.cur_decay = 0.0
        self.shadow = [p.detach().clone() for p in module.parameters()]
        self._module: nn.Module | None = None
        self._params: list[nn.Parameter] = []

    def decay(self, step: int) -> float:
        """The decay applied at optimisation step ``step`` (counted from 1): 0, then 1 - step'^-power."""
        n = max(0, step - 1)  # EMAModel: step - update_after_step - 1
        if n <= 0:
            return 0.0
        return max(min(1 - (1 + n / _FIXED["inv_gamma"]) ** -self.power, self.max_decay), _FIXED["min_decay"])

    @torch.no_grad()
    def step(self, module: nn.Module) -> None:
        """One averaging step towards ``module``'s current parameters."""
        if module is not self._module:  # walking the module tree costs as much as the update itself
            self._module, self._params = module, list(module.parameters())
        params = self._params
        self.steps += 1
        decay = self.decay(self.steps)
        self.cur_decay = decay
        weight = 1 - decay
        if weight < 0.5 and all(p.requires_grad for p in params):
            torch._foreach_lerp_(self.shadow, params, weight)
            return
        # lerp computes weights >= 0.5 as p - (1 - w)(p - s), which rounds differently: EMAModel's own update
        frozen = [(s, p) for s, p in zip(self.shadow, params) if not p.requires_grad]
        if frozen:
            torch._foreach_copy_([s for s, _ in frozen], [p for _, p in frozen], non_blocking=True)
        moving = [(s, p) for s, p in zip(self.shadow, params) if p.requires_grad]
        shadow, live = [s for s, _ in moving], [p for _, p in moving]
        torch._foreach_sub_(shadow, torch._foreach_sub(shadow, live), alpha=weight)

    def averaged(self, module: nn.Module) -> nn.Module:
        """A copy of ``module`` holding the averaged weights, in eval mode."""
        out = copy.deepcopy(module)
        targets = [p.data for p in out.parameters()]
        if len(targets) != len(self.shadow):
            raise ValueError(f"the average holds {len(self.shadow)} tensors, the module has {len(targets)} parameters")
        torch._foreach_copy_(targets, [s.to(t.device) for s, t in zip(self.shadow, targets)])
        return out.eval()

    def state_dict(self) -> dict[str, Any]:
        """``EMAModel.state_dict()``'s keys and values (the shadow tensors by reference, as torch does)."""
        return {"decay": self.max_decay, "optimization_step": self.steps, "power": self.power, **_FIXED, "shadow_params": self.shadow}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (or diffusers' ``EMAModel.state_dict()``); ValueError on contents of the wrong kind or shape."""
        if not isinstance(state, dict):
            raise ValueError(f"the EMA state is a {type(state).__name__}, not a dict")
        shadow, steps = state.get("shadow_params"), state.get("optimization_step")
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
            raise ValueError(f"the EMA state's optimization_step is {steps!r}, not a count")
        if not isinstance(shadow, list) or not all(isinstance(t, torch.Tensor) for t in shadow):
            raise ValueError("the EMA state's shadow_params is not a list of tensors")
        shapes = [tuple(t.shape) for t in self.shadow]
        if [tuple(t.shape) for t in shadow] != shapes:
            raise ValueError(f"the EMA state holds {len(shadow)} tensors that do not match the model's {len(shapes)} parameters")
        for name, value in (("decay", self.max_decay), ("power", self.power), *_FIXED.items()):
            if name in state and state[name] != value:
                raise ValueError(f"the EMA state's {name} is {state[name]!r}, this run's policy uses {value!r}")
        self.shadow = [t.detach().clone() for t in shadow]
        self.steps = steps
