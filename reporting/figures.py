"""The report's figures as PNG files (matplotlib, Agg backend), each computed from result files only.

Every function draws one figure to ``path`` (written to a temporary file and
renamed, so a half-written PNG never replaces a good one) and returns its
caption, which says what is plotted and how it was computed. Curves are the
mean over a variant's seeds; the band is ± one sample std when there are two
or more seeds. Colours follow the paper's method order, the same in every
figure.
"""

from __future__ import annotations

import math
import os
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from reporting.collect import MethodGroup, RunRecord, Study
from hyperbolic.maps import pairwise_euclidean, pairwise_poincare, pca2, separation, tangent_pca_disk
from reporting.embeddings import EmbeddingSet
from reporting.paper import method_rank

DPI = 100


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colour(group: MethodGroup, study: Study) -> Any:
    plt = _pyplot()
    cmap = plt.get_cmap("tab10")
    k = study.groups.index(group) if group in study.groups else method_rank(group.method)
    return cmap(k % 10)


def _save(fig: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.png")
    try:
        fig.savefig(tmp, format="png", dpi=DPI)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        _pyplot().close(fig)


def _per_stage(group: MethodGroup, n_stages: int, value: Callable[[RunRecord, int], float | None]) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) over the group's seeds of value(run, stage) for stages 1..n (nan where undefined)."""
    means, stds = np.full(n_stages, np.nan), np.full(n_stages, np.nan)
    for s in range(1, n_stages + 1):
        vals = [v for v in (value(r, s) for r in group.runs) if v is not None and not math.isnan(v)]
        if vals:
            means[s - 1] = float(np.mean(vals))
            stds[s - 1] = float(np.std(vals, ddof=1)) if len(vals) >= 2 else np.nan
    return means, stds


def _band(ax: Any, x: np.ndarray, mean: np.ndarray, std: np.ndarray, colour: Any, label: str, **kw: Any) -> None:
    ax.plot(x, mean, marker="o", ms=4, color=colour, label=label, **kw)
    if np.isfinite(std).any():
        ax.fill_between(x, mean - np.nan_to_num(std), mean + np.nan_to_num(std), color=colour, alpha=0.15, lw=0)


def _scene_value(metric: str, scene: str) -> Callable[[RunRecord, int], float | None]:
    def f(run: RunRecord, stage: int) -> float | None:
        for r in run.stage_rows(stage):
            if r["eval_scene"] == scene:
                return None if r[metric] is None else float(r[metric])
        return None

    return f


def _seen_value(metric: str) -> Callable[[RunRecord, int], float | None]:
    def f(run: RunRecord, stage: int) -> float | None:
        vals = [float(r[metric]) for r in run.stage_rows(stage) if r[metric] is not None]  # null: no test cases
        return float(np.mean(vals)) if vals else None

    return f


def _latest_value(metric: str) -> Callable[[RunRecord, int], float | None]:
    def f(run: RunRecord, stage: int) -> float | None:
        for r in run.stage_rows(stage):
            if r["eval_scene"] == r["stage_scene"]:
                return None if r[metric] is None else float(r[metric])
        return None

    return f


def _grid(n: int, ncols: int = 3, size: tuple[float, float] = (4.2, 3.2)) -> tuple[Any, list[Any]]:
    plt = _pyplot()
    ncols = min(ncols, max(n, 1))
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(size[0] * ncols, size[1] * nrows), squeeze=False)
    flat = list(axes.reshape(-1))
    for ax in flat[n:]:
        ax.axis("off")
    return fig, flat[:n]


def forgetting_curves(study: Study, path: Path) -> str:
    """One panel per method: SR on each seen scene after each stage."""
    plt = _pyplot()
    n = len(study.scenes)
    x = np.arange(1, n + 1)
    fig, axes = _grid(len(study.groups))
    cmap = plt.get_cmap("viridis")
    for ax, g in zip(axes, study.groups):
        for k, scene in enumerate(study.scenes):
            m, s = _per_stage(g, n, _scene_value("sr", scene))
            colour = cmap(k / max(n - 1, 1))
            _band(ax, x[k:], m[k:], s[k:], colour, f"scene {scene}")
        ax.set_title(f"{g.short} (n={len(g.runs)})", fontsize=10)
        ax.set_xticks(x, study.stage_labels)
        ax.set_ylim(-2, 102)
        ax.set_ylabel("SR %")
        ax.grid(alpha=0.3)
    if axes:
        axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("Forgetting: SR on every seen scene after each stage")
    fig.tight_layout()
    _save(fig, path)
    return (
        "Forgetting curves: for each method, the SR on every scene seen so far, evaluated with the checkpoint after "
        "each stage (x axis, 1~X). A line that falls after its own stage is forgetting. Mean over seeds, ± std band."
    )


def sr_seen_curves(study: Study, path: Path) -> str:
    """SR(1~X) per stage, all methods in one panel: Table I as curves."""
    plt = _pyplot()
    n = len(study.scenes)
    x = np.arange(1, n + 1)
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for g in study.groups:
        m, s = _per_stage(g, n, _seen_value("sr"))
        _band(ax, x, m, s, _colour(g, study), g.short, ls="--" if g.reference else "-")
    ax.set_xticks(x, study.stage_labels)
    ax.set_ylabel("SR(1~X) %: mean over scenes seen")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    _save(fig, path)
    return "SR(1~X) per stage and method (the rows of Table I as curves); dashed: the upper bound. Mean over seeds, ± std band."


def gc_cosine(study: Study, path: Path) -> str:
    """Fig. 5 analog: goal-conditioned waypoint cosine similarity per stage."""
    plt = _pyplot()
    n = len(study.scenes)
    x = np.arange(1, n + 1)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    first = study.scenes[0]
    for g in study.groups:
        c = _colour(g, study)
        ls = "--" if g.reference else "-"
        m, s = _per_stage(g, n, _seen_value("gc_waypoint_cos"))
        _band(axes[0], x, m, s, c, g.short, ls=ls)
        m, s = _per_stage(g, n, _scene_value("gc_waypoint_cos", first))
        _band(axes[1], x, m, s, c, g.short, ls=ls)
    axes[0].set_title("mean over the scenes seen so far")
    axes[1].set_title(f"on the first scene, {first} (its forgetting)")
    for ax in axes:
        ax.set_xticks(x, study.stage_labels)
        ax.set_ylabel("GC waypoint cosine similarity")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    fig.tight_layout()
    _save(fig, path)
    return (
        "Goal-conditioned cosine similarity of predicted and true waypoints (paper Fig. 5 analog; `gc_waypoint_cos` of "
        "results.parquet: per waypoint, averaged over waypoints and test cases) after each stage. Left: mean over "
        f"seen scenes; right: on scene {first}. Mean over seeds, ± std band."
    )


def training_cost(study: Study, path: Path, methods: Sequence[str] = ("joint", "hyp")) -> str | None:
    """Fig. 6 analog: per-stage training seconds and steps, and SR on the latest scene, joint vs hyp."""
    groups = [g for m in methods for g in study.groups_of(m)]
    if not groups:
        return None
    plt = _pyplot()
    n = len(study.scenes)
    x = np.arange(1, n + 1)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for g in groups:
        c = _colour(g, study)
        for ax, fn in zip(axes, (_latest_value("stage_seconds"), _latest_value("stage_steps"), _latest_value("sr"))):
            m, s = _per_stage(g, n, fn)
            _band(ax, x, m, s, c, g.short)
    axes[0].set_ylabel("training seconds in the stage")
    axes[1].set_ylabel("optimizer steps in the stage")
    axes[2].set_ylabel("SR % on the stage's own scene")
    axes[2].set_ylim(-2, 102)
    for ax in axes:
        ax.set_xticks(x, study.stage_labels)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Per-stage training cost and adaptation")
    fig.tight_layout()
    _save(fig, path)
    shown = ", ".join(g.short for g in groups)
    return (
        f"Per-stage training cost (paper Fig. 6 analog) for {shown}: wall seconds of the stage's training loop "
        "(`stage_seconds`: hooks included, evaluation and checkpoint writes excluded), optimizer steps "
        "(`stage_steps`), and SR on the scene just trained (adaptation). Joint retrains on every scene so far, "
        "so its cost grows with the stage; a replay method's stays flat. Mean over seeds."
    )


def embedding_map(emb: EmbeddingSet, path: Path) -> str:
    """Fig. 2 analog: Euclidean z by PCA beside the Poincaré points by tangent PCA at the Karcher mean."""
    plt = _pyplot()
    names = list(emb.scenes)
    z = np.concatenate([emb.scenes[s].z for s in names])
    ball = np.concatenate([emb.scenes[s].ball for s in names])
    lab = np.concatenate([np.full(len(emb.scenes[s].z), k) for k, s in enumerate(names)])
    c = emb.curvature
    sep_e = separation(pairwise_euclidean(z), lab)
    sep_h = separation(pairwise_poincare(ball, c), lab)
    xy_e, xy_h = pca2(z), tangent_pca_disk(ball, c)[0]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.4))
    cmap = plt.get_cmap("tab10")
    for k, s in enumerate(names):
        m = lab == k
        for ax, xy in zip(axes, (xy_e, xy_h)):
            ax.scatter(xy[m, 0], xy[m, 1], s=7, alpha=0.6, color=cmap(k % 10), label=f"scene {s} ({int(m.sum())})")
    r = 1.0 / math.sqrt(c)
    axes[1].add_patch(plt.Circle((0, 0), r, fill=False, color="black", lw=1))
    axes[1].set_xlim(-1.05 * r, 1.05 * r)
    axes[1].set_ylim(-1.05 * r, 1.05 * r)
    axes[0].set_aspect("equal", adjustable="datalim")
    axes[1].set_aspect("equal")
    axes[0].set_title(f"Euclidean z (PCA)\nseparation across/within = {sep_e:.3f}", fontsize=10)
    axes[1].set_title(f"Poincaré ball, c = {c:g} (tangent PCA at the Karcher mean)\nseparation across/within (d_H) = {sep_h:.3f}", fontsize=10)
    axes[1].legend(fontsize=8, loc="upper right", markerscale=2)
    fig.tight_layout()
    _save(fig, path)
    return (
        "Scene embeddings (paper Fig. 2 analog). Left: the R-GCN vectors z of the `embed` stage, Euclidean, reduced to "
        "2-D by PCA. Right: the `project` stage's Poincaré-ball points, moved by the Möbius translation that sends "
        "their Karcher mean to the origin (an isometry), mapped to the tangent space there (log map), reduced by PCA "
        "and mapped back into the 2-D disk (exp map). Titles: mean distance between frames of different scenes over "
        f"mean distance within a scene, in each geometry (> 1: scenes separate). Up to {max(len(v.z) for v in emb.scenes.values())} "
        "frames per scene, seeded; empty scene graphs left out."
    )


def _final_predictions(run: RunRecord) -> list[dict[str, Any]]:
    last = len(run.spec.scenes)
    return [p for p in run.predictions if int(p["stage"]) == last]


def waypoints(study: Study, path: Path, methods: Sequence[str] = ("none", "hyp"), max_cases: int = 4) -> str | None:
    """Fig. 4 analog: sampled vs true waypoints of a few test cases per scene, final stage, lowest seed."""
    picks: list[tuple[MethodGroup, RunRecord]] = []
    for m in methods:
        g = study.first_group(m)
        if g is not None:
            picks.append((g, g.runs[0]))
    if not any(_final_predictions(r) for _, r in picks):
        return None
    plt = _pyplot()
    scenes = list(study.scenes)
    fig, axes = plt.subplots(len(scenes), len(picks), figsize=(4.2 * len(picks), 3.4 * len(scenes)), squeeze=False)
    cmap = plt.get_cmap("tab10")
    for j, (g, run) in enumerate(picks):
        preds = _final_predictions(run)
        for i, scene in enumerate(scenes):
            ax = axes[i, j]
            rows = sorted((p for p in preds if p["eval_scene"] == scene), key=lambda p: int(p["case"]))[:max_cases]
            if not rows:
                ax.text(0.5, 0.5, "no predictions.parquet rows", ha="center", va="center", transform=ax.transAxes, fontsize=8)
            for k, p in enumerate(rows):
                col = cmap(k % 10)
                truth = np.asarray(p["truth"], dtype=np.float64).reshape(-1, 2)
                pred = np.asarray(p["goal_conditioned"], dtype=np.float64).reshape(-1, 2)
                ax.plot(np.r_[0, truth[:, 1]], np.r_[0, truth[:, 0]], "-", color=col, lw=2, alpha=0.5)
                ax.plot(np.r_[0, pred[:, 1]], np.r_[0, pred[:, 0]], "--", marker=".", color=col, lw=1)
            ax.plot([0], [0], "k^", ms=6)
            ax.set_aspect("equal", adjustable="datalim")
            ax.invert_xaxis()  # y (left) drawn to the left
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(f"{g.short}, seed {run.seed}", fontsize=10)
            if j == 0:
                ax.set_ylabel(f"scene {scene}\nforward")
    fig.suptitle(f"Sampled (dashed) vs true (solid) waypoints after the last stage, 1~{scenes[-1]}")
    fig.tight_layout()
    _save(fig, path)
    return (
        f"Predicted vs ground-truth waypoints (paper Fig. 4 analog) of the first {max_cases} fixed test cases per scene "
        f"(the same cases for every method), from predictions.parquet at the final stage 1~{scenes[-1]}: solid the true "
        "8 waypoints, dashed the goal-conditioned sample of the EMA policy with the evaluation's seeded noise, one colour "
        "per case; robot frame (forward up, left to the left), waypoint-spacing units, the robot at the triangle."
    )


def memory_composition(items: Sequence[tuple[MethodGroup, RunRecord, dict[str, Any]]], scenes: Sequence[str], path: Path) -> str:
    """Stacked bars: items per scene in each memory cluster after the last stage."""
    plt = _pyplot()
    fig, axes = _grid(len(items), ncols=2, size=(6.0, 3.4))
    cmap = plt.get_cmap("viridis")
    for ax, (g, run, summary) in zip(axes, items):
        clusters = summary.get("clusters", [])
        ids = [str(c["id"]) for c in clusters]
        bottom = np.zeros(len(clusters))
        for k, scene in enumerate(scenes):
            h = np.array([float(c["scenes"].get(scene, 0)) for c in clusters])
            ax.bar(ids, h, bottom=bottom, color=cmap(k / max(len(scenes) - 1, 1)), label=f"scene {scene}")
            bottom += h
        kind = summary.get("kind")
        what = f"{summary.get('geometry', '')} clusters" if kind == "clusters" else str(kind)
        ax.set_title(f"{g.short}, seed {run.seed}: {summary.get('size', 0)} items, {what}", fontsize=9)
        ax.set_xlabel("cluster" if kind == "clusters" else "buffer")
        ax.set_ylabel("items")
        if len(ids) > 20:
            ax.set_xticks(ids[:: max(1, len(ids) // 10)])
    if axes:
        axes[0].legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)
    return (
        "Replay memory after the last stage, read from the final checkpoint (`training.memory_view`): items per "
        "cluster, stacked by the scene they came from (TinyER's reservoir is one buffer). A memory that keeps every "
        "scene represented can replay them all."
    )
