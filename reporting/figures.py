"""The report's figures, each computed from result files only (matplotlib, Agg backend).

Every ``draw`` function returns a :class:`Drawn` (the figure and its caption,
which says what is plotted and how it was computed) or None when its inputs
are missing; :func:`save` writes it as PNG plus the vector formats asked for
(SVG, PDF), each to a temporary file renamed into place, so a half-written
file never replaces a good one. Curves are the mean over a variant's seeds;
the band is ± one sample std when there are two or more seeds. Sizes, fonts,
the colour-blind-safe palette and the formats come from
:mod:`reporting.style`; method colours follow the study's method order, the
same in every figure, and scene colours the scene order.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from reporting.collect import MethodGroup, RunRecord, Study
from hyperbolic.maps import pairwise_euclidean, pairwise_poincare, pca2, separation, tangent_pca_disk
from pipeline.temporaries import write_atomic
from reporting import style
from reporting.capacity import SweepPoint
from reporting.embeddings import EmbeddingSet
from reporting.paper import method_rank

#: the x axis of every per-stage figure
STAGE_AXIS = "stage (scenes trained, 1~X)"


@dataclass
class Drawn:
    fig: Any  #: a matplotlib Figure
    caption: str


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@contextmanager
def _styled() -> Iterator[Any]:
    """pyplot under the report's style: figures made and saved inside it get its fonts and layout."""
    plt = _pyplot()
    with plt.rc_context(style.rc_params()):
        yield plt


def _method_style(group: MethodGroup, study: Study) -> dict[str, Any]:
    k = study.groups.index(group) if group in study.groups else method_rank(group.method)
    return {"color": style.colour(k), "marker": style.marker(k), "ls": "--" if group.reference else "-"}


def save(drawn: Drawn, stem: Path, formats: Sequence[str] = style.DEFAULT_FIGURE_FORMATS) -> list[Path]:
    """Write ``stem.<fmt>`` for every format; returns the paths written. Closes the figure."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    written = []
    try:
        with _styled():
            for fmt in formats:
                path = stem.with_name(f"{stem.name}.{fmt}")
                # no creation date in the SVG/PDF: a rerun with the same results changes no bytes there
                meta = {"svg": {"Date": None}, "pdf": {"CreationDate": None}}.get(fmt, {})
                write_atomic(path, lambda f, fmt=fmt, meta=meta: drawn.fig.savefig(f, format=fmt, dpi=style.PNG_DPI, metadata=meta))
                written.append(path)
    finally:
        _pyplot().close(drawn.fig)
    return written


def _per_stage(group: MethodGroup, n_stages: int, value: Callable[[RunRecord, int], float | None]) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) over the group's seeds of value(run, stage) for stages 1..n (nan where undefined)."""
    means, stds = np.full(n_stages, np.nan), np.full(n_stages, np.nan)
    for s in range(1, n_stages + 1):
        vals = [v for v in (value(r, s) for r in group.runs) if v is not None and not math.isnan(v)]
        if vals:
            means[s - 1] = float(np.mean(vals))
            stds[s - 1] = float(np.std(vals, ddof=1)) if len(vals) >= 2 else np.nan
    return means, stds


def _band(ax: Any, x: np.ndarray, mean: np.ndarray, std: np.ndarray, label: str, color: Any, **kw: Any) -> None:
    kw.setdefault("marker", "o")
    ax.plot(x, mean, color=color, label=label, **kw)
    if np.isfinite(std).any():
        ax.fill_between(x, mean - np.nan_to_num(std), mean + np.nan_to_num(std), color=color, alpha=0.15, lw=0)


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


def _grid(plt: Any, n: int, ncols: int = 3, row_height: float = 2.0) -> tuple[Any, list[Any]]:
    """n panels in rows of ``ncols`` at the paper's text width."""
    ncols = min(ncols, max(n, 1))
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(style.TEXT_WIDTH_IN, row_height * nrows + 0.4), squeeze=False)
    flat = list(axes.reshape(-1))
    for ax in flat[n:]:
        ax.axis("off")
    return fig, flat[:n]


def _stage_axis(ax: Any, x: np.ndarray, study: Study, label: bool = True) -> None:
    ax.set_xticks(x, study.stage_labels)
    if label:
        ax.set_xlabel(STAGE_AXIS)
    ax.grid(True)


def forgetting_curves(study: Study) -> Drawn:
    """One panel per method: SR on each seen scene after each stage."""
    n = len(study.scenes)
    x = np.arange(1, n + 1)
    with _styled() as plt:
        fig, axes = _grid(plt, len(study.groups))
        ncols = min(3, max(len(study.groups), 1))
        for i, (ax, g) in enumerate(zip(axes, study.groups)):
            for k, scene in enumerate(study.scenes):
                m, s = _per_stage(g, n, _scene_value("sr", scene))
                _band(ax, x[k:], m[k:], s[k:], f"scene {scene}", style.colour(k), marker=style.MARKERS[k % len(style.MARKERS)])
            ax.set_title(f"{g.short} (n={len(g.runs)})")
            ax.set_ylim(-2, 102)
            ax.set_ylabel("SR (%)")
            # the x label once per column, under its bottom panel
            _stage_axis(ax, x, study, label=i + ncols >= len(axes))
        if axes:
            fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=min(n, 6), title="SR on")
        fig.suptitle("Forgetting: SR on every seen scene after each stage")
    return Drawn(
        fig,
        "Forgetting curves: for each method, the SR on every scene seen so far, evaluated with the checkpoint after "
        "each stage (x axis, 1~X). A line that falls after its own stage is forgetting. Mean over seeds, ± std band.",
    )


def sr_seen_curves(study: Study) -> Drawn:
    """SR(1~X) per stage, all methods in one panel: Table I as curves."""
    n = len(study.scenes)
    x = np.arange(1, n + 1)
    with _styled() as plt:
        fig, ax = plt.subplots(figsize=(style.TEXT_WIDTH_IN, 3.0))
        for g in study.groups:
            m, s = _per_stage(g, n, _seen_value("sr"))
            _band(ax, x, m, s, g.short, **_method_style(g, study))
        _stage_axis(ax, x, study)
        ax.set_ylabel("SR(1~X) (%), mean over scenes seen")
        ax.set_ylim(-2, 102)
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5))
    return Drawn(fig, "SR(1~X) per stage and method (the rows of Table I as curves); dashed: the upper bound. Mean over seeds, ± std band.")


def gc_cosine(study: Study) -> Drawn:
    """Fig. 5 analog: goal-conditioned waypoint cosine similarity per stage."""
    n = len(study.scenes)
    x = np.arange(1, n + 1)
    first = study.scenes[0]
    with _styled() as plt:
        fig, axes = plt.subplots(1, 2, figsize=(style.TEXT_WIDTH_IN, 2.9), sharey=True)
        for g in study.groups:
            st = _method_style(g, study)
            m, s = _per_stage(g, n, _seen_value("gc_waypoint_cos"))
            _band(axes[0], x, m, s, g.short, **st)
            m, s = _per_stage(g, n, _scene_value("gc_waypoint_cos", first))
            _band(axes[1], x, m, s, g.short, **st)
        axes[0].set_title("mean over the scenes seen so far")
        axes[1].set_title(f"on the first scene, {first} (its forgetting)")
        for ax in axes:
            _stage_axis(ax, x, study)
        axes[0].set_ylabel("GC waypoint cosine similarity (-1 to 1)")
        fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right center")
    return Drawn(
        fig,
        "Goal-conditioned cosine similarity of predicted and true waypoints (paper Fig. 5 analog; `gc_waypoint_cos` of "
        "results.parquet: per waypoint, averaged over waypoints and test cases) after each stage. Left: mean over "
        f"seen scenes; right: on scene {first}. Mean over seeds, ± std band.",
    )


def training_cost(study: Study, methods: Sequence[str] = ("joint", "hyp")) -> Drawn | None:
    """Fig. 6 analog: per-stage training seconds and steps, and SR on the latest scene, joint vs hyp."""
    groups = [g for m in methods for g in study.groups_of(m)]
    if not groups:
        return None
    n = len(study.scenes)
    x = np.arange(1, n + 1)
    with _styled() as plt:
        fig, axes = plt.subplots(1, 3, figsize=(style.TEXT_WIDTH_IN, 2.6))
        for g in groups:
            st = _method_style(g, study)
            for ax, fn in zip(axes, (_latest_value("stage_seconds"), _latest_value("stage_steps"), _latest_value("sr"))):
                m, s = _per_stage(g, n, fn)
                _band(ax, x, m, s, g.short, **st)
        axes[0].set_ylabel("training time in the stage (s)")
        axes[1].set_ylabel("optimizer steps in the stage (count)")
        axes[2].set_ylabel("SR on the stage's own scene (%)")
        for ax in axes:
            _stage_axis(ax, x, study, label=ax is axes[1])
            ax.set_ylim(bottom=0)
        axes[2].set_ylim(0, 102)
        axes[0].legend()
        fig.suptitle("Per-stage training cost and adaptation")
    shown = ", ".join(g.short for g in groups)
    return Drawn(
        fig,
        f"Per-stage training cost (paper Fig. 6 analog) for {shown}: wall seconds of the stage's training loop "
        "(`stage_seconds`: hooks included, evaluation and checkpoint writes excluded), optimizer steps "
        "(`stage_steps`), and SR on the scene just trained (adaptation). Joint retrains on every scene so far, "
        "so its cost grows with the stage; a replay method's stays flat. Mean over seeds.",
    )


@dataclass(frozen=True)
class EmbeddingLayout:
    """Where the Fig. 2 analog puts each frame, and how far apart its scenes lie in each geometry."""

    labels: np.ndarray  #: (N,) index of each frame's scene in ``emb.scenes``
    euclidean_xy: np.ndarray  #: (N, 2) PCA of z
    disk_xy: np.ndarray  #: (N, 2) tangent PCA of the ball points, in the 2-D disk
    separation_euclidean: float  #: mean distance across scenes / within a scene, Euclidean on z
    separation_poincare: float  #: the same with d_H on the ball points


def embedding_layout(emb: EmbeddingSet) -> EmbeddingLayout:
    """The 2-D maps and separations of :func:`embedding_map` (computed once; callers may print the separations)."""
    names = list(emb.scenes)
    z = np.concatenate([emb.scenes[s].z for s in names])
    ball = np.concatenate([emb.scenes[s].ball for s in names])
    lab = np.concatenate([np.full(len(emb.scenes[s].z), k) for k, s in enumerate(names)])
    c = emb.curvature
    sep_e = separation(pairwise_euclidean(z), lab)
    sep_h = separation(pairwise_poincare(ball, c), lab)
    return EmbeddingLayout(lab, pca2(z), tangent_pca_disk(ball, c)[0], sep_e, sep_h)


def _ratio(value: float) -> str:
    """A separation as the title prints it: one scene (nothing across) or one point (nothing within) has none."""
    return f"{value:.3f}" if math.isfinite(value) else "undefined (one scene or one point)"


def embedding_map(emb: EmbeddingSet, layout: EmbeddingLayout | None = None, *, z_units: str = "R-GCN embedding units", norms: bool = False) -> Drawn:
    """Fig. 2 analog: Euclidean z by PCA beside the Poincaré points by tangent PCA at the Karcher mean.

    ``norms`` adds a third panel, the histogram of |ball| per scene (how close to the boundary each scene lies).
    """
    names = list(emb.scenes)
    layout = layout or embedding_layout(emb)
    lab, xy_e, xy_h = layout.labels, layout.euclidean_xy, layout.disk_xy
    sep_e, sep_h = layout.separation_euclidean, layout.separation_poincare
    c = emb.curvature
    with _styled() as plt:
        width = style.TEXT_WIDTH_IN * (1.5 if norms else 1.0)
        fig, axes = plt.subplots(1, 3 if norms else 2, figsize=(width, 3.6))
        for k, s in enumerate(names):
            m = lab == k
            for ax, xy in zip(axes, (xy_e, xy_h)):
                ax.scatter(xy[m, 0], xy[m, 1], s=4, alpha=0.6, color=style.colour(k), marker=style.MARKERS[k % len(style.MARKERS)], label=f"scene {s} ({int(m.sum())})")
        r = 1.0 / math.sqrt(c)
        axes[1].add_patch(plt.Circle((0, 0), r, fill=False, color="black", lw=1))
        axes[1].set_xlim(-1.05 * r, 1.05 * r)
        axes[1].set_ylim(-1.05 * r, 1.05 * r)
        axes[0].set_aspect("equal", adjustable="datalim")
        axes[1].set_aspect("equal")
        axes[0].set_title(f"Euclidean z (PCA)\nseparation across/within = {_ratio(sep_e)}")
        axes[1].set_title(f"Poincaré ball (c = {c:g}), tangent PCA\nseparation across/within (d_H) = {_ratio(sep_h)}")
        axes[0].set_xlabel(f"PC 1 of z ({z_units})")
        axes[0].set_ylabel(f"PC 2 of z ({z_units})")
        axes[1].set_xlabel("disk coordinate 1 (ball units, |x| < 1/√c)")
        axes[1].set_ylabel("disk coordinate 2 (ball units)")
        if norms:
            _norm_histogram(axes[2], emb, r)
        fig.legend(*axes[1].get_legend_handles_labels(), loc="outside lower center", ncols=min(len(names), 5), markerscale=2)
    return Drawn(
        fig,
        "Scene embeddings (paper Fig. 2 analog). Left: the R-GCN vectors z of the `embed` stage, Euclidean, reduced to "
        "2-D by PCA. Right: the `project` stage's Poincaré-ball points, moved by the Möbius translation that sends "
        "their Karcher mean to the origin (an isometry), mapped to the tangent space there (log map), reduced by PCA "
        "and mapped back into the 2-D disk (exp map). Titles: mean distance between frames of different scenes over "
        f"mean distance within a scene, in each geometry (> 1: scenes separate). Up to {max(len(v.z) for v in emb.scenes.values())} "
        "frames per scene, seeded; empty scene graphs left out.",
    )


def _norm_histogram(ax: Any, emb: EmbeddingSet, r: float) -> None:
    bins = np.linspace(0.0, r, 41)
    for k, (s, points) in enumerate(emb.scenes.items()):
        n = np.linalg.norm(points.ball, axis=1)
        ax.hist(n, bins=bins, histtype="step", lw=1.5, color=style.colour(k), label=f"{s} (n={len(n)}, empty {points.empty})")
    ax.axvline(r, color="black", lw=0.8, ls="--")
    ax.set_xlabel("|ball| (boundary at 1/√c, dashed)")
    ax.set_ylabel("frames")
    ax.set_title("norm of the ball points per scene")
    ax.legend(fontsize="small")


def _final_predictions(run: RunRecord) -> list[dict[str, Any]]:
    last = len(run.spec.scenes)
    return [p for p in run.predictions if int(p["stage"]) == last]


#: the waypoint figure's axes: the robot's frame, in the scene's waypoint spacings
WAYPOINT_X = "left (waypoint spacings)"
WAYPOINT_Y = "forward (waypoint spacings)"


def waypoints(study: Study, methods: Sequence[str] = ("none", "hyp"), max_cases: int = 4) -> Drawn | None:
    """Fig. 4 analog: sampled vs true waypoints of a few test cases per scene, final stage, lowest seed.

    One row per method, one column per scene, so the figure stays at text width."""
    picks: list[tuple[MethodGroup, RunRecord]] = []
    for m in methods:
        g = study.first_group(m)
        if g is not None:
            picks.append((g, g.runs[0]))
    if not any(_final_predictions(r) for _, r in picks):
        return None
    scenes = list(study.scenes)
    width = max(style.TEXT_WIDTH_IN, 1.3 * len(scenes))
    with _styled() as plt:
        fig, axes = plt.subplots(len(picks), len(scenes), figsize=(width, 1.9 * len(picks) + 0.7), squeeze=False)
        for i, (g, run) in enumerate(picks):
            preds = _final_predictions(run)
            for j, scene in enumerate(scenes):
                ax = axes[i, j]
                rows = sorted((p for p in preds if p["eval_scene"] == scene), key=lambda p: int(p["case"]))[:max_cases]
                if not rows:
                    ax.text(0.5, 0.5, "no predictions", ha="center", va="center", transform=ax.transAxes)
                for k, p in enumerate(rows):
                    col = style.colour(k)
                    truth = np.asarray(p["truth"], dtype=np.float64).reshape(-1, 2)
                    pred = np.asarray(p["goal_conditioned"], dtype=np.float64).reshape(-1, 2)
                    ax.plot(np.r_[0, truth[:, 1]], np.r_[0, truth[:, 0]], "-", color=col, lw=2, alpha=0.5)
                    ax.plot(np.r_[0, pred[:, 1]], np.r_[0, pred[:, 0]], "--", marker=".", color=col, lw=1)
                ax.plot([0], [0], "k^", ms=5)
                ax.set_aspect("equal", adjustable="datalim")
                ax.invert_xaxis()  # y (left) drawn to the left
                ax.grid(True)
                if i == 0:
                    ax.set_title(f"scene {scene}")
                if j == 0:
                    ax.set_ylabel(f"{g.short}, seed {run.seed}\n{WAYPOINT_Y}")
                if i == len(picks) - 1 and j == len(scenes) // 2:
                    ax.set_xlabel(WAYPOINT_X)  # once, under the middle column: one per column would overlap
        fig.suptitle(f"Sampled (dashed) vs true (solid) waypoints after the last stage, 1~{scenes[-1]}")
    return Drawn(
        fig,
        f"Predicted vs ground-truth waypoints (paper Fig. 4 analog) of the first {max_cases} fixed test cases per scene "
        f"(the same cases for every method), from predictions.parquet at the final stage 1~{scenes[-1]}: solid the true "
        "8 waypoints, dashed the goal-conditioned sample of the EMA policy with the evaluation's seeded noise, one colour "
        "per case; robot frame (forward up, left to the left), waypoint-spacing units, the robot at the triangle.",
    )


def memory_composition(items: Sequence[tuple[MethodGroup, RunRecord, dict[str, Any]]], scenes: Sequence[str]) -> Drawn:
    """Stacked bars: items per scene in each memory cluster after the last stage."""
    with _styled() as plt:
        fig, axes = _grid(plt, len(items), ncols=2, row_height=2.2)
        for ax, (g, run, summary) in zip(axes, items):
            clusters = summary.get("clusters", [])
            ids = [str(c["id"]) for c in clusters]
            bottom = np.zeros(len(clusters))
            for k, scene in enumerate(scenes):
                h = np.array([float(c["scenes"].get(scene, 0)) for c in clusters])
                ax.bar(ids, h, bottom=bottom, color=style.colour(k), label=f"scene {scene}")
                bottom += h
            kind = summary.get("kind")
            what = f"{summary.get('geometry', '')} clusters" if kind == "clusters" else str(kind)
            ax.set_title(f"{g.short}, seed {run.seed}: {summary.get('size', 0)} items, {what}", fontsize=style.FONT_PT)
            ax.set_xlabel("memory cluster (id)" if kind == "clusters" else "replay buffer (one)")
            ax.set_ylabel("items (count)")
            if len(ids) > 20:
                ax.set_xticks(ids[:: max(1, len(ids) // 10)])
        if axes:
            fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=min(len(scenes), 6))
    return Drawn(
        fig,
        "Replay memory after the last stage, read from the final checkpoint (`training.memory_view`): items per "
        "cluster, stacked by the scene they came from (TinyER's reservoir is one buffer). A memory that keeps every "
        "scene represented can replay them all.",
    )


def capacity_sweep(points: Sequence[SweepPoint], methods: Sequence[str]) -> Drawn | None:
    """Forgetting against memory size, one line per replay method, 95 % t intervals over seeds as error bars."""
    from reporting.paper import paper_method

    by_method = {m: [p for p in points if p.method == m] for m in methods}
    by_method = {m: ps for m, ps in by_method.items() if ps}
    if not by_method or max(len(ps) for ps in by_method.values()) < 2:
        return None
    with _styled() as plt:
        fig, ax = plt.subplots(figsize=(style.TEXT_WIDTH_IN, 3.0))
        for m, ps in by_method.items():
            k = method_rank(m)
            x = np.array([p.capacity for p in ps], dtype=float)
            y = np.array([p.forgetting.mean for p in ps])
            lo = np.array([p.forgetting.mean - p.forgetting.low if p.forgetting.low is not None else 0.0 for p in ps])
            hi = np.array([p.forgetting.high - p.forgetting.mean if p.forgetting.high is not None else 0.0 for p in ps])
            ax.errorbar(x, y, yerr=[lo, hi], label=paper_method(m).short, color=style.colour(k), marker=style.marker(k), capsize=3)
        ax.set_xscale("log")
        caps = sorted({p.capacity for p in points})
        ax.set_xticks(caps)
        ax.set_xticklabels([str(c) for c in caps])
        ax.set_xlabel("replay memory size (items)")
        ax.set_ylabel("Forgetting (SR points)")
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5))
    seeds = sorted({len(p.seeds) for p in points})
    return Drawn(
        fig,
        "Capacity sweep: Forgetting (mean over the earlier scenes of best minus final SR) against the replay "
        f"memory size, one line per replay method; mean over {'/'.join(map(str, seeds))} seeds with the 95 % "
        "Student t interval of the mean as error bars (none with one seed).",
    )
