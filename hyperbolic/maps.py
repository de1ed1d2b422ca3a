"""2-D pictures of embeddings (paper Fig. 2): PCA for Euclidean z, tangent PCA for ball points.

Tangent PCA at the Karcher mean: the Möbius translation sending the points'
Karcher mean to the origin (an isometry of the ball), the log map there,
PCA to 2-D in that tangent space, and the exp map back into the 2-D disk of
the same curvature. Distances from the mean are kept along the principal
directions, whichever point the embedding happened to be centred on.
``hyperdcm-pipe embed plot`` and the study report both draw this map.

Pairwise distances for the pictures' separation scores use the Gram-matrix
form (N^2 memory rather than N^2 D): its cancellation for near-coincident
points is irrelevant to a mean over thousands of pairs, but do not use it
where exact small distances matter (``PoincareBall.dist`` does that).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hyperbolic.ball import PoincareBall


def pca2(x: Any, centre: bool = True) -> np.ndarray:
    """The first two principal coordinates of (N, D) points (zeros pad a rank below 2)."""
    x = np.asarray(x, dtype=np.float64)
    xc = x - x.mean(0) if centre else x
    _, _, vt = np.linalg.svd(xc, full_matrices=False)
    axes = vt[:2] if vt.shape[0] >= 2 else np.vstack([vt, np.zeros((2 - vt.shape[0], x.shape[1]))])
    return xc @ axes.T


def tangent_pca_disk(points: Any, curvature: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) disk coordinates of ball ``points`` (N, D) and their Karcher mean (D,)."""
    import torch

    ball = PoincareBall(curvature)
    x = torch.as_tensor(np.asarray(points, dtype=np.float64))
    mu = ball.karcher_mean(x)
    v = ball.logmap0(ball.mobius_add(-mu.expand_as(x), x)).numpy()  # isometry sending mu to 0, then log map
    # at the Karcher mean the tangent vectors sum to zero, so uncentred PCA axes are the principal ones
    return ball.expmap0(torch.as_tensor(pca2(v, centre=False))).numpy(), mu.numpy()


def _gram_sq_dist(x: np.ndarray) -> np.ndarray:
    sq = (x * x).sum(1)
    return np.maximum(sq[:, None] + sq[None, :] - 2.0 * x @ x.T, 0.0), sq


def pairwise_euclidean(x: Any) -> np.ndarray:
    d2, _ = _gram_sq_dist(np.asarray(x, dtype=np.float64))
    return np.sqrt(d2)


def pairwise_poincare(x: Any, curvature: float) -> np.ndarray:
    """All pairwise d_H of (N, D) ball points (the arcosh form of ``PoincareBall.dist``, via the Gram matrix)."""
    d2, sq = _gram_sq_dist(np.asarray(x, dtype=np.float64))
    c = curvature
    den = (1.0 - c * sq)[:, None] * (1.0 - c * sq)[None, :]
    delta = 2.0 * c * d2 / den
    return np.log1p(delta + np.sqrt(delta * (delta + 2.0))) / np.sqrt(c)


def separation(dist: np.ndarray, labels: np.ndarray) -> float:
    """Mean distance across scenes / mean distance within scenes (off-diagonal pairs): > 1 means separated."""
    same = labels[:, None] == labels[None, :]
    off = ~np.eye(len(labels), dtype=bool)
    within, across = dist[same & off], dist[~same]
    if within.size == 0 or across.size == 0 or within.mean() == 0:
        return float("nan")
    return float(across.mean() / within.mean())
