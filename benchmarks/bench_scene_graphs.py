"""Scene-graph targets on the hierarchical scenes and their flat control. Prints figures and
whether each target is met; asserts nothing.

For each scene structure ("hierarchical", "flat") it simulates scenes A..E with the same seed
(the same worlds and images; only the containment relations differ), runs the real pipeline
decode -> caption (heuristic) -> triples (rules) -> graph -> embed (R-GCN) -> project
(Poincare ball) and measures, from the stored entries:

* separation: mean distance between frames of different scenes / mean distance between
  frames of the same scene (off-diagonal pairs, up to ``--sample`` frames per scene), with
  d_H in the ball, Euclidean in the ball and Euclidean on the raw z. Target: >= 1.5 in
  the ball (d_H and Euclidean).
* distinct graphs: per scene, distinct graphs (same nodes and typed edges) among its
  non-empty frames. Target: >= 50% in every scene.
* empty graphs: per scene, the share of frames whose graph has no node (all map to z = 0).
* ground-truth ceiling (diagnostic, no target): per scene, distinct graphs among the same
  frames' simulator ground truth (what an ideal captioner + extractor would state, named at
  the pipeline's level: category and room type, not instance), among frames that see an
  object. When it is low too, the world, not the captioner, limits the distinct figure.
* depth: per frame, the longest chain of containment edges (on / in / part of), e.g.
  plant -on-> table -in-> kitchen -part of-> house is depth 3; its distribution.

The separation is measured twice: with the embed stage's default R-GCN (fixed, seeded random
weights) and with the same R-GCN trained by DistMult link prediction (``hyperdcm-pipe embed
pretrain``) on the graphs of the ``--pretrain`` scenes only (default A,B,C: the first scenes of
the continual order, so D and E are embedded by an encoder that never saw them). The graphs,
and so the distinct / empty / depth figures, are the same in both. ``--pretrain ''`` skips it.

    .venv/bin/python benchmarks/bench_scene_graphs.py [--size quick|demo] [--seed 0] [--pretrain ABC] [--workdir DIR] [--json OUT]

``--size quick`` (default) is one recording of 4 legs per scene, ``demo`` the demo data set.
Everything is cached in the work folder's store, so a second run only measures.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

STRUCTURES = ("hierarchical", "flat")
CONTAINMENT = ("on", "in", "part of")
RATIO_TARGET = 1.5
DISTINCT_TARGET = 0.5


def sim_config(size: str, structure: str) -> Any:
    from sim.config import SimConfig

    if size == "demo":
        return SimConfig(scene_structure=structure)
    return SimConfig(recordings_per_scene=1, trajectories_per_scene=4, leg_min_s=10.0, leg_max_s=16.0, scene_structure=structure)


def run_pipeline(
    workdir: Path, structure: str, size: str, seed: int, overrides: tuple[str, ...] = ()
) -> tuple[dict[str, dict[str, list]], list[str], float]:
    """Per scene, the graph rows and ball rows of every frame; the edge-type names; seconds taken.
    ``overrides`` are ``--set``-style config overrides (e.g. the pretrained R-GCN's weights)."""
    from pipeline.config import load_config
    from pipeline.registry import StageRegistry
    from pipeline.runner import make_runner
    from pipeline.store import open_store
    from sim.generate import generate_dataset
    from stages import default_registry

    t0 = time.perf_counter()
    root = workdir / structure
    recordings = generate_dataset(root / "data", "ABCDE", seed=seed, config=sim_config(size, structure))
    toml = "[project]\nname = 'bench-scene-graphs'\n" + "".join(
        f"[scenes.{s}]\nrecordings = [{', '.join(repr(str(p)) for p in paths)}]\n" for s, paths in recordings.items()
    )
    (root / "hyperdcm.toml").write_text(toml)
    base = default_registry()
    registry = StageRegistry(specs=dict(base.specs))
    cfg = load_config(root / "hyperdcm.toml", overrides, registry.names)
    runner = make_runner(cfg, registry, open_store(cfg.config.store, cfg.base_dir, workdir / "artifacts"))
    plan = runner.plan(["graph", "project"])
    runner.run(plan)
    out: dict[str, dict[str, list]] = {}
    for n in plan.nodes:
        rows = out.setdefault(n.unit.scene, {"graph": [], "project": [], "truth": []})
        if n.stage in ("graph", "project"):
            rows[n.stage].extend(n.entry.read().to_pylist())
        elif n.stage == "decode":
            rows["truth"].extend(ground_truth_rows(Path(n.unit.recording), n.entry.read(columns=["timestamp_ns"])))
    relations = runner.stage_config("graph", "A", plan.nodes[0].unit.recording)[0].vocabulary().names
    return out, relations, time.perf_counter() - t0


def ground_truth_rows(recording: Path, frames: Any) -> list[dict[str, Any]]:
    """The simulator's ground-truth record of each decoded frame (matched by capture time)."""
    from mcap_ros2.reader import read_ros2_messages

    from sim.recorder import TOPIC_GROUND_TRUTH

    by_stamp: dict[int, dict[str, Any]] = {}
    for m in read_ros2_messages(str(recording), topics=[TOPIC_GROUND_TRUTH]):
        rec = json.loads(m.ros_msg.data)
        by_stamp[int(rec["stamp_ns"])] = rec
    return [by_stamp[t] for t in frames.column("timestamp_ns").to_pylist() if t in by_stamp]


def truth_signature(rec: dict[str, Any]) -> tuple:
    """A ground-truth frame's relations at the graphs' level of naming: object ids become their
    category, room names ("office 2") their room type, as the captioner reads them off the floor."""
    names = {o["id"]: o["category"] for o in rec["objects"]}
    room = lambda n: re.sub(r" \d+$", "", n)  # noqa: E731 - rooms are named "<type>" or "<type> <k>"
    return tuple(sorted({(names.get(r["subject"]) or room(r["subject"]), r["predicate"], names.get(r["object"]) or room(r["object"]))
                         for r in rec["relations"]}))


def pretrain_overrides(
    workdir: Path, structure: str, scenes: dict[str, dict[str, list]], relations: list[str], train_scenes: str
) -> tuple[str, ...]:
    """Train the R-GCN by DistMult on the graphs of ``train_scenes`` (as ``embed pretrain`` does,
    with its defaults) and return the overrides that make the embed stage use it.

    Why: the default R-GCN is untrained: every relation type (and its inverse) has its own
    independent random matrix, so a frame whose viewpoint-dependent relations flip (left of /
    right of, in front of / behind) moves as far as one showing another place. Training on the
    graphs is what ties the embedding's geometry to what the graphs hold."""
    import pyarrow as pa

    from pipeline.filehash import sha256_file
    from stages.embed.config import EmbedConfig
    from stages.embed.distmult import pretrain, save_weights

    cols = ("nodes", "edge_src", "edge_dst", "edge_type")
    rows = [{c: r[c] for c in cols} for s in train_scenes for r in scenes.get(s, {}).get("graph", [])]
    cfg = EmbedConfig()
    # training is deterministic, so the same graphs and settings name the same file: a rerun reuses it
    # (on the demo size training takes minutes)
    digest = hashlib.sha256(json.dumps([rows, relations, cfg.model_shape(), cfg.seed], sort_keys=True).encode()).hexdigest()
    path = workdir / structure / "weights" / f"rgcn-distmult-{train_scenes}-{digest[:16]}.pt"
    if path.is_file():
        sha = sha256_file(path)
    else:
        payload = pretrain([pa.table({c: [r[c] for r in rows] for c in cols})], relations, cfg)
        sha = save_weights(payload, path)
    return (f'embed.weights_path="{path}"', f'embed.weights_sha256="{sha}"')


def graph_signature(row: dict[str, Any]) -> tuple:
    nodes = row["nodes"]
    return tuple(sorted((nodes[s], t, nodes[d]) for s, d, t in zip(row["edge_src"], row["edge_dst"], row["edge_type"])))


def containment_depth(row: dict[str, Any], types: set[int]) -> int:
    """Edges on the longest chain of containment edges (cycles are cut)."""
    children: dict[int, list[int]] = {}
    for s, d, t in zip(row["edge_src"], row["edge_dst"], row["edge_type"]):
        if t in types and s != d:
            children.setdefault(s, []).append(d)
    memo: dict[int, int] = {}

    def longest(v: int, path: frozenset[int]) -> int:
        if v in memo:
            return memo[v]
        best = 0
        for w in children.get(v, []):
            if w not in path:
                best = max(best, 1 + longest(w, path | {w}))
        memo[v] = best
        return best

    return max((longest(v, frozenset({v})) for v in children), default=0)


def measure(scenes: dict[str, dict[str, list]], relations: list[str], sample: int, seed: int) -> dict[str, Any]:
    from hyperbolic.maps import pairwise_euclidean, pairwise_poincare, separation
    from stages.project.core import ProjectionConfig

    types = {relations.index(r) for r in CONTAINMENT if r in relations}
    rng = np.random.default_rng(seed)
    per_scene: dict[str, Any] = {}
    ball, raw, labels = [], [], []
    depths_all: Counter[int] = Counter()
    for scene, rows in sorted(scenes.items()):
        graphs = rows["graph"]
        nonempty = [g for g in graphs if g["num_nodes"] > 0]
        distinct = len({graph_signature(g) for g in nonempty})
        depths = Counter(containment_depth(g, types) for g in graphs)
        depths_all.update(depths)
        seeing = [t for t in rows.get("truth", []) if t["objects"]]
        per_scene[scene] = {
            "frames": len(graphs),
            "nonempty": len(nonempty),
            "distinct": distinct,
            "distinct_fraction": distinct / len(nonempty) if nonempty else 0.0,
            "empty_fraction": 1.0 - len(nonempty) / len(graphs) if graphs else 1.0,
            "depth": dict(sorted(depths.items())),
            "truth_frames": len(seeing),
            "truth_distinct_fraction": len({truth_signature(t) for t in seeing}) / len(seeing) if seeing else 0.0,
        }
        proj = rows["project"]
        pick = rng.choice(len(proj), size=min(sample, len(proj)), replace=False)
        ball += [proj[i]["ball"] for i in pick]
        raw += [proj[i]["z"] for i in pick]
        labels += [scene] * len(pick)
    lab = np.array(labels)
    b, z = np.asarray(ball, dtype=np.float64), np.asarray(raw, dtype=np.float64)
    c = ProjectionConfig().curvature
    total = sum(depths_all.values())
    return {
        "ratio_dH": separation(pairwise_poincare(b, c), lab),
        "ratio_euclid_ball": separation(pairwise_euclidean(b), lab),
        "ratio_raw_z": separation(pairwise_euclidean(z), lab),
        "scenes": per_scene,
        "depth": {d: n / total for d, n in sorted(depths_all.items())},
    }


def ok(good: bool) -> str:
    return "met" if good else "MISSED"


def print_ratios(m: dict[str, Any], label: str = "") -> None:
    for key, name in (("ratio_dH", "d_H in the ball"), ("ratio_euclid_ball", "Euclidean in the ball")):
        print(f"across/within distance ratio{label}, {name}: {m[key]:.2f}  (target >= {RATIO_TARGET}: {ok(m[key] >= RATIO_TARGET)})")
    print(f"across/within distance ratio{label}, Euclidean on raw z: {m['ratio_raw_z']:.2f}")


def print_report(structure: str, m: dict[str, Any], seconds: float) -> None:
    print(f"\n== {structure} scenes  (pipeline {seconds:.0f} s)")
    print_ratios(m, " (random R-GCN)")
    print(f"{'scene':<6}{'frames':>7}{'non-empty':>10}{'distinct':>9}{'distinct %':>11}{'empty %':>9}{'truth distinct %':>17}  containment depth 0/1/2/3")
    for scene, s in m["scenes"].items():
        d = s["depth"]
        depth = "/".join(str(d.get(k, 0)) for k in range(4))
        print(
            f"{scene:<6}{s['frames']:>7}{s['nonempty']:>10}{s['distinct']:>9}{100 * s['distinct_fraction']:>10.1f}%"
            f"{100 * s['empty_fraction']:>8.1f}%{100 * s['truth_distinct_fraction']:>16.1f}%  {depth}"
        )
    worst = min(s["distinct_fraction"] for s in m["scenes"].values())
    print(f"distinct graphs, worst scene: {100 * worst:.1f}%  (target >= {100 * DISTINCT_TARGET:.0f}%: {ok(worst >= DISTINCT_TARGET)})")
    print("depth distribution (all frames): " + ", ".join(f"{d}: {100 * f:.1f}%" for d, f in m["depth"].items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", choices=("quick", "demo"), default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sample", type=int, default=400, help="frames per scene in the distance ratios")
    ap.add_argument("--workdir", type=Path, default=None, help="keep data and store here (default: a temporary folder)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    ap.add_argument(
        "--pretrain", default="ABC", help="scenes whose graphs train the R-GCN for the second separation figure ('' = skip)"
    )
    args = ap.parse_args()
    args.pretrain = "".join(c for c in args.pretrain.upper() if c.isalnum())  # "A,B,C" or "abc" -> "ABC"
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-scene-graphs-") as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        for structure in STRUCTURES:
            scenes, relations, seconds = run_pipeline(workdir, structure, args.size, args.seed)
            m = measure(scenes, relations, args.sample, args.seed)
            print_report(structure, m, seconds)
            if args.pretrain:
                overrides = pretrain_overrides(workdir, structure, scenes, relations, args.pretrain)
                trained, _, _ = run_pipeline(workdir, structure, args.size, args.seed, overrides)
                mt = measure(trained, relations, args.sample, args.seed)
                print_ratios(mt, f" (R-GCN pretrained on {','.join(args.pretrain)})")
                m["pretrained"] = {k: mt[k] for k in ("ratio_dH", "ratio_euclid_ball", "ratio_raw_z")}
                m["pretrained"]["scenes"] = args.pretrain
            results[structure] = m
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
