"""``joint``: the upper bound, retraining on every scene seen so far at each stage.

Stage X trains ``epochs_per_scene`` epochs over the union of scenes 1..X
(each epoch visits every sample of every seen scene once), so its cost grows
linearly with X -- the curve of the paper's Fig. 6. The model continues from
the previous stage's weights (like Avalanche's ``Cumulative`` strategy) rather
than restarting from random weights: same cost per stage, and the previous
stages' training is not thrown away. The learning-rate schedule restarts per
stage as for every method.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from continual.base import ContinualMethod, MethodSpec

if TYPE_CHECKING:
    from continual.hooks import TrainContext


class Joint(ContinualMethod):
    spec = MethodSpec("joint", "Joint NoMaD (upper bound)", "Joint NoMaD", reference=True)

    def training_scenes(self, ctx: TrainContext) -> list[int]:
        return list(range(ctx.stage + 1))
