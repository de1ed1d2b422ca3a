"""The record of one drawn sample, and its checkpoint form.

A sample is stored as frame *references* into its scene's frame table plus
its labels, never pixels: that is what replay memories keep and what
checkpoints save. This module holds only that format, so the memories
(:mod:`continual.reservoir`, :mod:`continual.cluster_memory`) depend on it
and not on how samples are cut from trajectories (:mod:`training.samples`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

#: One drawn sample: frame references into a scene's frame table plus labels.
SAMPLE_DTYPE = np.dtype(
    [
        ("scene", np.int16),  # index of the scene in the run's scene order
        ("anchor", np.int32),  # index into the scene's train anchors (test anchors for test cases)
        ("goal", np.int32),  # row of the goal frame in the scene's frame table
        ("distance", np.int16),
        ("negative", np.bool_),
        ("action_mask", np.bool_),
    ]
)


def samples_to_state(samples: np.ndarray) -> dict[str, object]:
    """A SAMPLE_DTYPE array as a dict of torch tensors (checkpoints load with ``weights_only=True``)."""
    import torch

    # a copy, not np.ascontiguousarray: NumPy calls a one-element field view contiguous and returns it
    # with the record's stride, which torch.from_numpy refuses (a memory of capacity 1)
    return {name: torch.from_numpy(samples[name].copy()) for name in SAMPLE_DTYPE.names or ()}


def samples_from_state(state: Mapping[str, object]) -> np.ndarray:
    """Inverse of :func:`samples_to_state`."""
    names = SAMPLE_DTYPE.names or ()
    n = len(state[names[0]])  # type: ignore[arg-type]
    out = np.zeros(n, dtype=SAMPLE_DTYPE)
    for name in names:
        out[name] = state[name].numpy()  # type: ignore[union-attr]
    return out
