"""Settings of the sequential training recipe (what is not the policy nor a method).

Every field can change results, so all of them enter the run id. Settings
that only change speed (``--threads``, the device) are arguments of the
trainer, not fields here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from pipeline.errors import ConfigError
from pipeline.overrides import replace_fields


@dataclass(frozen=True)
class TrainConfig:
    #: epochs per scene (paper: 20); the ``cpu`` preset's demo default is set by the CLI
    epochs_per_scene: int = 20
    #: test cases per scene: a fixed, seeded subset of the test split (same for every method and seed)
    eval_cases: int = 96
    #: seed of the test-case subset and of the evaluation's DDPM noise
    eval_seed: int = 0
    #: success radius delta, in waypoint-spacing units (1.0 = one nominal 4 Hz step of that scene's robot);
    #: 2.0 puts the joint model's SR(1~X) on the demo scenes at 47-75% (see training.evaluate)
    success_delta: float = 2.0
    #: a case succeeds when more than this fraction of its waypoints lie within delta (paper: 90%)
    success_fraction: float = 0.9
    #: also checkpoint every this many epochs inside a stage (0: only at stage ends)
    checkpoint_every_epochs: int = 2
    #: metres per waypoint step, per scene; a scene not listed uses its median step length
    waypoint_spacing: dict[str, float] = field(default_factory=dict)
    #: restart the weights' EMA (and its decay schedule) at each stage's start, so the weights evaluated after
    #: a stage average that stage's training alone. Off, as one NoMaD training would run it, the EMA goes on
    #: through the run and the weights evaluated after stages B..E still carry 7-31 % of the weights before
    #: the stage at the cpu preset's ~160 steps a scene, less for joint's longer stages (README, the policy section)
    ema_per_stage: bool = False

    def __post_init__(self) -> None:
        problems = []
        if self.epochs_per_scene < 1:
            problems.append("epochs_per_scene must be >= 1")
        if self.eval_cases < 1:
            problems.append("eval_cases must be >= 1")
        if self.eval_seed < 0:  # NumPy's SeedSequence refuses it, but only once the scenes are loaded
            problems.append("eval_seed must be >= 0")
        if self.success_delta <= 0 or not 0 <= self.success_fraction < 1:
            problems.append("success_delta must be > 0 and success_fraction in [0, 1)")
        if self.checkpoint_every_epochs < 0:
            problems.append("checkpoint_every_epochs must be >= 0")
        if any(v <= 0 for v in self.waypoint_spacing.values()):
            problems.append("waypoint_spacing values must be > 0 metres")
        if problems:
            raise ConfigError("train config: " + "; ".join(problems))

    def replace(self, **changes: Any) -> TrainConfig:
        return replace_fields(self, "train", changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if not d["ema_per_stage"]:
            del d["ema_per_stage"]  # runs trained before the option keep their settings (and run ids)
        return d
