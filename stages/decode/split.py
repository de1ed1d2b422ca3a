"""Seeded train/test assignment by trajectory.

Scheme (exact for any prefix that ends on a block boundary):

* The ratio is realised as the nearest fraction ``k/B`` with ``B <= 20``
  (0.6 -> 3/5, 0.75 -> 3/4, 0.65 -> 13/20).
* Trajectories, in time order, are grouped in consecutive blocks of ``B``.
  In every full block a seeded permutation picks exactly ``k`` to be train.
* A last, partial block of ``m < B`` trajectories gets ``floor(m*k/B)``
  train trajectories plus one more with probability equal to the
  fractional part, so short recordings are unbiased on average instead of
  all landing in train.
* The random stream of block ``b`` is seeded by ``(split_seed, content,
  b)``, where ``content`` (:func:`frames_digest`) is a digest of what the
  recording holds: its kept frames' timestamps and positions and the
  trajectory each belongs to. Bytes that carry no content (a writer's name in the
  header, an extra metadata record, another chunk compression) leave the
  split alone; the file digest names the artifact, never the split. A
  block's assignment never depends on later trajectories, and different
  recordings get independent draws (two one-trajectory recordings do not
  both land in the same split because they share a seed).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import hashlib
from fractions import Fraction

if TYPE_CHECKING:
    import numpy as np


MAX_BLOCK = 20


def ratio_fraction(ratio: float) -> Fraction:
    return Fraction(ratio).limit_denominator(MAX_BLOCK)


def frames_digest(t_ns: np.ndarray, trajectory: np.ndarray, x: np.ndarray, y: np.ndarray) -> str:
    """16 hex digits from the kept frames' timestamps, trajectory ids and positions.

    Positions enter at 0.1 mm (formats without timestamps, such as processed
    folders, still get a key of their own) and everything is hashed as
    integers, so the key is the same on every machine and numpy build.
    """
    import numpy as np

    h = hashlib.sha256()
    for a in (t_ns, trajectory, np.round(np.asarray(x) * 1e4), np.round(np.asarray(y) * 1e4)):
        h.update(np.ascontiguousarray(a, dtype="<i8").tobytes())
    return h.hexdigest()[:16]


def recording_seed(recording: str) -> int:
    """A 64-bit integer from a recording key (hex digest prefix, or any string)."""
    try:
        return int(recording, 16) & (2**64 - 1)
    except ValueError:
        return int.from_bytes(hashlib.sha256(recording.encode()).digest()[:8], "little")


def assign_splits(n_trajectories: int, ratio: float, seed: int, recording: str) -> np.ndarray:
    """Boolean array, True = train, for trajectories ``0..n-1`` of one recording.

    ``recording`` keys the recording's random stream: its :func:`frames_digest`.
    """
    import numpy as np

    frac = ratio_fraction(ratio)
    k, block = frac.numerator, frac.denominator
    train = np.zeros(n_trajectories, dtype=bool)
    if k == 0 or n_trajectories == 0:
        return train
    if k == block:
        train[:] = True
        return train
    rec = recording_seed(recording)
    for b, start in enumerate(range(0, n_trajectories, block)):
        m = min(block, n_trajectories - start)
        rng = np.random.default_rng([int(seed), rec, b])
        if m == block:
            n_train = k
        else:
            exact = m * k / block
            n_train = int(exact)
            if rng.random() < exact - n_train:
                n_train += 1
        chosen = rng.permutation(m)[:n_train]
        train[start + chosen] = True
    return train
