"""Read a run's replay memory back from a checkpoint (``hyperdcm-pipe memory show``).

Only the method state is needed, not the model, so this works on a machine
that could not train the run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from training.checkpoint import reading_checkpoint
from training.run_dir import RunSpec


def memory_from_checkpoint(state: dict[str, Any], spec: RunSpec, path: Path) -> dict[str, Any]:
    """The memory summary (clusters, sizes, scenes, centre norms) stored in the method state of
    ``state``, the checkpoint loaded from ``path``.

    What the checkpoint holds is read inside :func:`reading_checkpoint`, so bad contents are a
    :class:`CheckpointError` naming ``path``; summarising the restored memory is not, so a bug
    there is reported as itself rather than as a damaged checkpoint.
    """
    from continual.cluster_memory import ClusterMemory
    from continual.reservoir import ReservoirBuffer

    names = list(spec.scenes)
    memory: ClusterMemory | None = None
    buffer: ReservoirBuffer | None = None
    with reading_checkpoint(path):
        method_state = state.get("method", {}) or {}
        pos = state.get("position", {})
        stage = int(pos.get("stage", 0))
        if names and not 0 <= stage < len(names):
            raise IndexError(f"its stage {stage} is not one of the run's {len(names)} scenes")
        head = {
            "method": spec.method,
            "stage": stage + 1,
            "stage_scene": names[stage] if names else None,
            "stage_done": bool(pos.get("stage_done", False)),
            "epoch": int(pos.get("epoch", 0)),
        }
        if method_state.get("memory") is not None:
            mstate = method_state["memory"]
            memory = ClusterMemory(**mstate["config"])
            memory.load_state_dict(mstate)
        elif "buffer" in method_state:
            buffer = ReservoirBuffer(1)
            buffer.load_state_dict(method_state["buffer"])
            scenes, counts = np.unique(buffer.stored()["scene"], return_counts=True)
            held = {names[int(s)]: int(c) for s, c in zip(scenes, counts)}  # IndexError: a scene the run lacks
    if memory is not None:
        return {**head, **memory.summary(names)}
    if buffer is not None:
        return {
            **head,
            "kind": "reservoir",
            "capacity": buffer.capacity,
            "size": len(buffer),
            "seen": buffer.seen,
            "clusters": [{"id": 0, "size": len(buffer), "scenes": held}],
        }
    return {**head, "kind": "none", "size": 0, "clusters": []}


def one_cluster_warning(summary: dict[str, Any] | None, method: str) -> str | None:
    """A warning when a cluster memory holds several scenes in one cluster (None otherwise).

    Why: it then keeps whatever the fair-share rule leaves, as a reservoir would, and compares in a
    table as a method it no longer is; it happens when every embedding lies within tau of the first
    (tau set for other data, or empty scene graphs all at the origin).
    """
    if not summary or summary.get("kind") != "clusters" or int(summary.get("max_clusters", 1)) < 2:
        return None
    clusters = summary.get("clusters") or []
    if len(clusters) != 1 or len(clusters[0].get("scenes", {})) < 2:
        return None
    held = clusters[0]
    return (
        f"WARNING memory: {method} holds all {held['size']} items of {len(held['scenes'])} scenes in one cluster "
        f"(every embedding lies within tau = {summary.get('tau')} of its centre), so it selects as reservoir "
        f"sampling does, not by structure; lower tau (method.tau_{method} = ...) for these embeddings, or check "
        "that the scenes' graphs are not empty, before comparing it with other methods"
    )


def render_memory(summary: dict[str, Any], run_id: str, checkpoint: str) -> str:
    lines = [
        f"run {run_id}  method {summary['method']}  checkpoint {checkpoint}  "
        f"(stage {summary['stage']} {summary['stage_scene']}, {'finished' if summary['stage_done'] else 'epoch ' + str(summary['epoch'])})"
    ]
    kind = summary["kind"]
    if kind == "none":
        lines.append(f"method {summary['method']} keeps no replay memory")
        return "\n".join(lines)
    if kind == "reservoir":
        lines.append(f"reservoir: {summary['size']}/{summary['capacity']} items, {summary['seen']} offered")
    else:
        c = summary["counts"]
        lines.append(
            f"{summary['geometry']} memory (c={summary['curvature']}, tau={summary['tau']}): {len(summary['clusters'])}/"
            f"{summary['max_clusters']} clusters, quota {summary.get('fair_quota', summary['capacity_per_cluster'])} "
            f"(M = {summary['capacity_per_cluster']}), {summary['size']}/{summary.get('budget', '?')} items; "
            f"created {c['created']}, appended {c['appended']}, reclaimed {c.get('reclaimed', 0)}, "
            f"replaced {c['replaced']}, rejected {c['rejected']}"
        )
    header = f"{'cluster':>7} {'size':>5} {'|centre|':>9} {'d_H(0,c)':>9} {'mean d':>7}  scenes"
    lines.append(header)
    for cl in summary["clusters"]:
        scenes = ", ".join(f"{k}:{v}" for k, v in cl["scenes"].items())
        norm = f"{cl['centre_norm']:.3f}" if "centre_norm" in cl else "-"
        radius = f"{cl['centre_radius']:.3f}" if "centre_radius" in cl else "-"
        spread = f"{cl['mean_dist_to_centre']:.3f}" if "mean_dist_to_centre" in cl else "-"
        lines.append(f"{cl['id']:>7} {cl['size']:>5} {norm:>9} {radius:>9} {spread:>7}  {scenes}")
    warning = one_cluster_warning(summary, str(summary.get("method")))
    if warning:
        lines.append(warning)
    return "\n".join(lines)
