"""``tiny-er``: tiny episodic memory with reservoir sampling (Chaudhry et al. 2019).

The buffer holds sample references (:data:`training.sample_records.SAMPLE_DTYPE`),
``memory_size`` of them. Every training sample of the stream is offered once
(:mod:`continual.base`: during a scene's first epoch), and reservoir sampling
(Vitter's algorithm R) keeps a uniform random subset of everything offered so
far: the i-th item (0-based) is written to slot i while i < M, otherwise
j = randint(0, i) inclusive and slot j is replaced when j < M, so after N
offers every item is in the buffer with probability M/N. Each step appends
``round(replay_ratio * batch_size)`` items drawn without replacement.

Randomness comes from the buffer's own generator (seeded from the run seed,
saved in checkpoints), so replay is reproducible and independent of how many
random numbers the rest of the step used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from continual.base import ContinualMethod, MethodSpec
from training.sample_records import SAMPLE_DTYPE, samples_from_state, samples_to_state

if TYPE_CHECKING:
    from continual.hooks import StepInfo, TrainContext


class ReservoirBuffer:
    """A fixed-capacity uniform sample of a stream."""

    def __init__(self, capacity: int, seed: int | np.random.SeedSequence = 0, dtype: np.dtype = SAMPLE_DTYPE) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self.items = np.zeros(capacity, dtype=dtype)
        self.seen = 0
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return min(self.seen, self.capacity)

    def add(self, items: np.ndarray) -> None:
        for item in items:
            if self.seen < self.capacity:
                self.items[self.seen] = item
            else:
                j = int(self.rng.integers(0, self.seen + 1))  # uniform on 0..seen inclusive
                if j < self.capacity:
                    self.items[j] = item
            self.seen += 1

    def sample(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """``min(n, len)`` stored items, uniformly without replacement."""
        size = len(self)
        if size == 0 or n <= 0:
            return self.items[:0].copy()
        pick = (rng or self.rng).choice(size, size=min(n, size), replace=False)
        return self.items[pick].copy()

    def stored(self) -> np.ndarray:
        return self.items[: len(self)].copy()

    def state_dict(self) -> dict[str, Any]:
        return {"items": samples_to_state(self.items), "seen": self.seen, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.items = samples_from_state(state["items"])
        self.capacity = len(self.items)
        self.seen = int(state["seen"])
        self.rng.bit_generator.state = state["rng"]


class TinyER(ContinualMethod):
    spec = MethodSpec("tiny-er", "NoMaD-CL + TinyER", "TinyER", ("memory_size", "replay_ratio"), replays=True)

    def __init__(self, config: Any, seed: int = 0) -> None:
        super().__init__(config)
        self.buffer = ReservoirBuffer(config.memory_size, np.random.SeedSequence([seed, 0x5E5]))

    def replay_draw(self, n: int, ctx: TrainContext) -> np.ndarray | None:
        return self.buffer.sample(n) if len(self.buffer) else None

    def after_optimizer_step(self, step: StepInfo, ctx: TrainContext) -> None:
        if step.first_epoch:
            self.buffer.add(step.current)

    def state_dict(self) -> dict[str, Any]:
        return {"buffer": self.buffer.state_dict()}

    def load_state_dict(self, state: dict[str, Any], ctx: TrainContext) -> None:
        self.buffer.load_state_dict(state["buffer"])

    def memory_summary(self) -> dict[str, Any] | None:
        items = self.buffer.stored()
        scenes, counts = np.unique(items["scene"], return_counts=True)
        return {
            "kind": "reservoir",
            "capacity": self.buffer.capacity,
            "size": len(self.buffer),
            "seen": self.buffer.seen,
            "clusters": [{"id": 0, "size": len(self.buffer), "scenes": {int(s): int(c) for s, c in zip(scenes, counts)}}],
        }
