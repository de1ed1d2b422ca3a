"""Where should the cluster memory's Karcher refresh start? Accuracy per start and iteration count, on a real stream.

    .venv/bin/python benchmarks/bench_karcher_starts.py [--scene A] [--passes 4]

Run from a project directory whose scene has its ``project`` embeddings (the
demo's). It replays what ``benchmarks/bench_train.py`` times: the scene's
training batches, in the trainer's draw, inserted into the hyp memory
(``ContinualConfig`` defaults) ``--passes`` times, the centres refreshed after
every batch. At every refresh of a cluster with two or more members it
computes the converged Karcher mean (200 Lou iterations, tolerance 1e-14) and
prints, over all those refreshes, the median / 99th percentile / largest
distance to it and to today's centre (the Euclidean mean plus
``karcher_iters`` iterations) of three starts after k iterations:

* ``euclidean``: the members' Euclidean mean (today's start),
* ``previous``: the cluster's centre before the batch (a warm start),
* ``einstein``: the Einstein midpoint of the members (the gamma-weighted mean
  in the Klein model, mapped back to the ball), a closed-form approximation
  of the hyperbolic centroid.

Cost per iteration is the same for every start (two matrix-vector products
over the members), so iterations are the cost.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def einstein_midpoint(points: np.ndarray) -> np.ndarray:
    """Gamma-weighted mean in the Klein model, k = 2p / (1 + |p|^2), mapped back to the Poincare ball (c = 1)."""
    sq = np.einsum("nd,nd->n", points, points)
    klein = 2.0 * points / (1.0 + sq)[:, None]
    gamma = 1.0 / np.sqrt(1.0 - np.einsum("nd,nd->n", klein, klein))
    mid = gamma @ klein / gamma.sum()
    return mid / (1.0 + np.sqrt(1.0 - mid @ mid))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="A")
    ap.add_argument("--passes", type=int, default=4, help="times the scene's batches are inserted (later passes: a full memory)")
    ap.add_argument("--max-k", type=int, default=7, help="largest iteration count shown")
    args = ap.parse_args()

    from cli.session import Session
    from continual.base import ContinualConfig
    from continual.cluster_memory import ClusterMemory
    from hyperbolic import PoincareBall
    from policies.nomad.config import preset
    from training.data import load_scene, resolve_inputs
    from training.samples import draw_train_samples

    cfg, mcfg = preset("cpu"), ContinualConfig()
    inputs = resolve_inputs(Session().runner(), [args.scene], "project")
    frames, emb = load_scene(inputs[args.scene], 0, cfg, {}, "ball")
    assert emb is not None and frames.anchors is not None
    curvature = float(inputs[args.scene].embeddings[0].manifest.get("config", {}).get("curvature", 1.0))
    if curvature != 1.0:
        raise SystemExit(f"the Einstein midpoint here is written for curvature 1, the embeddings have {curvature}")
    samples = draw_train_samples(frames, cfg, np.random.default_rng(0))
    x = emb[frames.anchors["train"].rows[samples["anchor"]]]
    ball = PoincareBall(1.0)
    mem = ClusterMemory(mcfg.clusters, mcfg.memory_size // mcfg.clusters, mcfg.tau_hyp, "poincare", curvature, mcfg.karcher_iters)

    ks = range(0, args.max_k + 1)
    to_conv: dict[tuple[str, int], list[float]] = {}
    to_today: dict[tuple[str, int], list[float]] = {}
    today_err: list[float] = []
    refresh = mem._refresh

    def measured_refresh(clusters: list[int]) -> None:
        previous = {k: mem.centres[k].copy() for k in clusters}
        refresh(clusters)
        for k in clusters:
            n = int(mem.sizes[k])
            if n < 2:
                continue
            pts = mem.emb[k, :n]
            conv = ball.karcher_means_array(pts, [n], max_iter=200, tol=1e-14)[0][0]
            today = mem.centres[k]
            today_err.append(float(np.linalg.norm(today - conv)))
            starts = {"euclidean": None, "previous": previous[k][None, :], "einstein": einstein_midpoint(pts)[None, :]}
            for name, start in starts.items():
                for it in ks:
                    if it == 0:
                        mu = pts.mean(0) if start is None else start[0]
                    else:
                        mu = ball.karcher_means_array(pts, [n], max_iter=it, tol=0.0, start=start)[0][0]
                    to_conv.setdefault((name, it), []).append(float(np.linalg.norm(mu - conv)))
                    to_today.setdefault((name, it), []).append(float(np.linalg.norm(mu - today)))

    mem._refresh = measured_refresh  # type: ignore[method-assign]
    b = cfg.batch_size
    for _ in range(args.passes):
        for k in range(len(samples) // b):
            mem.insert_many(x[k * b : (k + 1) * b], samples[k * b : (k + 1) * b])

    def q(v: list[float]) -> str:
        a = np.asarray(v)
        return f"{np.median(a):.1e} / {np.quantile(a, 0.99):.1e} / {a.max():.1e}"

    print(f"scene {args.scene}: {len(today_err)} cluster refreshes, {mem.num_clusters} clusters, {int(mem.sizes.sum())} items at the end")
    print(f"today's centre ({mcfg.karcher_iters} iterations from the Euclidean mean) to the converged mean: {q(today_err)} (median / p99 / max)")
    print(f"{'start':<10} {'k':>2}  {'to the converged mean':>28}  {'to today centre':>28}")
    for (name, it), v in to_conv.items():
        print(f"{name:<10} {it:>2}  {q(v):>28}  {q(to_today[(name, it)]):>28}")


if __name__ == "__main__":
    main()
