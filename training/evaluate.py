"""Evaluation after each stage: success rate, cosine similarities, action and distance MSE.

Success rate (the HyperDCM paper's evaluation protocol): for each test case (current frame of a
test trajectory, goal = a later frame of the same trajectory; see
:func:`training.samples.draw_test_cases`) the EMA policy samples one
trajectory by 10 DDPM steps; the case succeeds when **more than**
``success_fraction`` (90%) of the predicted waypoints lie within
``success_delta`` of the ground-truth waypoint at the same index. With 8
waypoints, more than 90% means all 8. Distances are measured in the scene's
waypoint-spacing units (the space the policy predicts in), so one delta means
the same relative accuracy for a slow indoor robot and a fast outdoor one;
delta = 1.0 is one nominal 4 Hz step. The default, 2.0, was chosen so the
``joint`` model's SR on the demo scenes is neither near 0 nor near 100: with
the ``cpu`` preset its SR(1~X) runs 47-75% over A..E (demo, seed 0). (An earlier joint run
with lr 1e-3 gave per-scene SRs of 7-48% at delta 1.0 and 47-98% at 3.0.)

Also computed, as NoMaD's evaluation logs them, for goal-conditioned (gc)
and goal-masked / unconditional (uc) sampling:

* ``*_action_mse``: mean squared error between sampled and true waypoints;
* ``*_waypoint_cos``: cosine similarity of each predicted waypoint with the
  true one (as 2-d vectors from the robot), averaged over waypoints and cases;
* ``gc_trajectory_cos``: cosine similarity of the flattened 16-d trajectories;
* ``dist_mse``: squared error of the temporal-distance head on the true offset.

The first ``preview`` cases' sampled and true waypoints are also returned
(:class:`CasePreview`); the trainer keeps them in ``predictions.parquet`` of
the run for the report's predicted-vs-true figure (paper, Fig. 4).

Sampling noise comes from a generator seeded by (eval seed, stage, scene), so
every evaluation is reproducible and all methods draw the same noise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from policies.nomad.diffusion import NomadDiffusion
from policies.nomad.model import NomadPolicy
from training.data import BatchAssembler


@dataclass(frozen=True)
class SceneMetrics:
    """Means over a scene's test cases; None (null in the results table) when it has none."""

    sr: float | None
    gc_waypoint_cos: float | None
    gc_trajectory_cos: float | None
    gc_action_mse: float | None
    uc_waypoint_cos: float | None
    uc_action_mse: float | None
    dist_mse: float | None
    n_cases: int

    def to_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def successes(pred: Tensor, truth: Tensor, delta: float, fraction: float) -> Tensor:
    """(B,) bool: more than ``fraction`` of the waypoints of each case within ``delta`` (Euclidean)."""
    within = (pred - truth).norm(dim=-1) <= delta
    return within.float().mean(dim=1) > fraction


def constant_path_scores(path: Tensor, truth: Tensor, delta: float, fraction: float) -> tuple[float | None, float | None]:
    """SR (%) and action MSE of predicting the one ``path`` (T, 2) for every case of ``truth`` (B, T, 2).

    Why: an input-free predictor (a scene's mean training path, one path for
    all scenes) sets the floor a learned policy's offline SR has to be read
    against; at delta 2.0 the scene's mean path already scores most of what
    the trained policies do. The criterion is :func:`successes` and the error
    is ``gc_action_mse``'s, so the numbers compare one for one with
    :func:`evaluate_cases` on the same cases (``benchmarks/offline_references.py``).
    None for both when there is no case, as :class:`SceneMetrics` has it.
    """
    if len(truth) == 0:
        return None, None
    pred = path.to(truth.dtype).expand_as(truth)
    sr = 100.0 * float(successes(pred, truth, delta, fraction).float().mean())
    mse = float(((pred - truth) ** 2).mean(dim=(1, 2)).mean())
    return sr, mse


def waypoint_cosine(pred: Tensor, truth: Tensor) -> Tensor:
    """(B,) mean over waypoints of cos(pred_i, truth_i)."""
    return F.cosine_similarity(pred, truth, dim=-1, eps=1e-8).mean(dim=1)


def trajectory_cosine(pred: Tensor, truth: Tensor) -> Tensor:
    """(B,) cos of the flattened trajectories."""
    return F.cosine_similarity(pred.flatten(1), truth.flatten(1), dim=-1, eps=1e-8)


@dataclass(frozen=True)
class CasePreview:
    """Waypoints of the first few test cases, in waypoint-spacing units: (k, 8, 2) each."""

    truth: np.ndarray
    goal_conditioned: np.ndarray
    unconditional: np.ndarray


@torch.no_grad()
def evaluate_cases(
    model: NomadPolicy,
    diffusion: NomadDiffusion,
    assembler: BatchAssembler,
    cases: np.ndarray,
    delta: float,
    fraction: float,
    seed: list[int],
    chunk: int = 128,
    preview: int = 0,
) -> tuple[SceneMetrics, CasePreview]:
    """Metrics of ``model`` (an EMA copy, eval mode) on the test ``cases`` of one scene."""
    model.eval()
    gen = torch.Generator().manual_seed(int(np.random.SeedSequence(seed).generate_state(1)[0]))
    sums = {k: 0.0 for k in ("sr", "gc_wc", "gc_tc", "gc_mse", "uc_wc", "uc_mse", "dist")}
    n = len(cases)
    kept: dict[str, list[np.ndarray]] = {"truth": [], "gc": [], "uc": []}
    for start in range(0, n, chunk):
        part = cases[start : start + chunk]
        b = len(part)
        batch = assembler.assemble(part, np.zeros(b, dtype=bool), split="test")
        truth = batch.actions
        cond = model.encode(batch.obs, batch.goal, torch.zeros(b, dtype=torch.bool))
        gc = diffusion.sample(model, cond, gen)
        cond_uc = model.encode(batch.obs, batch.goal, torch.ones(b, dtype=torch.bool))
        uc = diffusion.sample(model, cond_uc, gen)
        dist = model.predict_distance(cond)
        room = preview - start
        if room > 0:
            for name, t in (("truth", truth), ("gc", gc), ("uc", uc)):
                kept[name].append(t[:room].numpy().astype(np.float32))
        sums["sr"] += float(successes(gc, truth, delta, fraction).float().sum())
        sums["gc_wc"] += float(waypoint_cosine(gc, truth).sum())
        sums["gc_tc"] += float(trajectory_cosine(gc, truth).sum())
        sums["gc_mse"] += float(((gc - truth) ** 2).mean(dim=(1, 2)).sum())
        sums["uc_wc"] += float(waypoint_cosine(uc, truth).sum())
        sums["uc_mse"] += float(((uc - truth) ** 2).mean(dim=(1, 2)).sum())
        sums["dist"] += float(((dist - batch.distance) ** 2).sum())
    def stacked(name: str) -> np.ndarray:
        return np.concatenate(kept[name]) if kept[name] else np.zeros((0, 0, 2), np.float32)

    def mean(total: float) -> float | None:  # a rate over zero cases is undefined, never 0
        return total / n if n else None

    sr = mean(sums["sr"])
    metrics = SceneMetrics(
        sr=None if sr is None else 100.0 * sr,
        gc_waypoint_cos=mean(sums["gc_wc"]),
        gc_trajectory_cos=mean(sums["gc_tc"]),
        gc_action_mse=mean(sums["gc_mse"]),
        uc_waypoint_cos=mean(sums["uc_wc"]),
        uc_action_mse=mean(sums["uc_mse"]),
        dist_mse=mean(sums["dist"]),
        n_cases=n,
    )
    return metrics, CasePreview(stacked("truth"), stacked("gc"), stacked("uc"))
