"""Embedding benchmarks (graph, embed, project, visfeat). Prints figures; asserts nothing.

1. Stage throughput on synthetic data (no simulator needed): frames/s of
   graph, embed and project on SCENES x FRAMES frames of random triples over
   the simulator's object names, R-GCN graphs/s alone (warm, batch 512), and
   visfeat frames/s at 96x96 and 64x64 input on 160x120 JPEG frames.
2. ``--demo``: the real extraction on the simulator's five scenes, decode ->
   caption -> triples -> graph -> embed -> project, plus visfeat, in one
   process through the runner (a fresh store): wall time, and per stage its
   seconds and frames/s from the manifests; then the norm distribution and
   the Fig.-2-style plot (`hyperdcm-pipe embed plot`) of the demo scenes.

    .venv/bin/python benchmarks/bench_embed.py [--scenes 5 --frames 400] [--demo [--data DIR] [--out DIR]]
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

from pipeline.stage import StageContext, Unit  # noqa: E402

OBJECTS = ["chair", "table", "lamp", "plant", "tree", "bench", "bin", "shelf", "car", "sofa", "door", "crate"]
COLOURS = ["red", "orange", "yellow", "lime", "green", "spring green", "cyan", "azure", "blue", "violet", "magenta", "rose"]
PREDICATES = ["left of", "right of", "in front of", "behind", "next to", "on", "near"]


class Mem:
    def __init__(self, table: pa.Table, stats: dict | None = None) -> None:
        self.table, self.stats, self.key = table, stats or {}, "bench"

    @property
    def num_rows(self) -> int:
        return self.table.num_rows

    def read(self, columns=None):  # type: ignore[no-untyped-def]
        return self.table.select(columns) if columns else self.table

    def iter_batches(self, columns=None, batch_size=1024):  # type: ignore[no-untyped-def]
        yield from self.read(columns).to_batches(max_chunksize=batch_size)


def run(stage, cfg, **inputs):  # type: ignore[no-untyped-def]
    ctx = StageContext(config=cfg, unit=Unit("bench", "bench"), inputs=inputs)
    t0 = time.perf_counter()
    batches = list(stage.run(ctx))
    dt = time.perf_counter() - t0
    return pa.Table.from_batches(batches, schema=stage.output.arrow), ctx.report, dt


def synthetic_triples(scenes: int, frames: int, seed: int = 0) -> pa.Table:
    from schemas.triples import TRIPLES

    rng = random.Random(seed)
    rows = []
    for s in range(scenes):
        pool = rng.sample(range(12), 6)  # each scene has its own mix of object kinds
        for i in range(frames):
            objs = [f"{COLOURS[k]} {OBJECTS[k]}" for k in rng.sample(pool, rng.randint(2, 5))]
            tr = [{"subject": f"the {a}", "predicate": rng.choice(PREDICATES), "object": f"a {b}"}
                  for a, b in (rng.sample(objs, 2) for _ in range(rng.randint(0, 6)))]
            rows.append({"recording": f"s{s}", "trajectory": 0, "frame": i, "triples": tr, "parsed": True})
    return pa.Table.from_pylist(rows, schema=TRIPLES.arrow)


def synthetic_frames(n: int, seed: int = 0) -> pa.Table:
    import cv2

    from schemas.frames import FRAMES

    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        img = np.empty((120, 160, 3), np.uint8)
        img[:] = rng.integers(0, 255, 3)
        for _ in range(3):
            x0, y0 = int(rng.integers(0, 120)), int(rng.integers(0, 90))
            cv2.rectangle(img, (x0, y0), (x0 + 40, y0 + 30), tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
        jpg = cv2.imencode(".jpg", img)[1].tobytes()
        rows.append(dict(recording="r", trajectory=0, frame=i, timestamp_ns=i, image=jpg, width=160, height=120,
                         orig_width=160, orig_height=120, x=0.0, y=0.0, yaw=0.0, split="train"))
    return pa.Table.from_pylist(rows, schema=FRAMES.arrow)


def bench_synthetic(scenes: int, frames: int, vis_frames: int) -> None:
    import torch

    from stages.embed.config import EmbedConfig
    from stages.embed.model import collate
    from stages.embed.stage import GraphEmbedder, EmbedStage
    from stages.graph.config import GraphConfig
    from stages.graph.stage import GraphStage
    from stages.project.stage import ProjectStageConfig, ProjectStage
    from stages.visfeat.stage import VisfeatConfig, VisfeatStage

    n = scenes * frames
    print(f"== synthetic: {scenes} scenes x {frames} frames = {n} frames, torch threads {torch.get_num_threads()}")
    triples = synthetic_triples(scenes, frames)
    g, grep, dt = run(GraphStage(), GraphConfig(), triples=Mem(triples))
    print(f"graph    {n / dt:10.0f} frames/s  ({dt:.2f} s; {grep.counters['edges']} edges, {grep.counters['empty_graphs']} empty)")
    e, erep, dt = run(EmbedStage(), EmbedConfig(), graph=Mem(g, grep.as_dict()))
    print(f"embed    {n / dt:10.0f} frames/s  ({dt:.2f} s incl. model build; R-GCN forward alone {erep.info['graphs_per_s']:.0f} graphs/s)")
    p, prep, dt = run(ProjectStage(), ProjectStageConfig(), embed=Mem(e))
    print(f"project  {n / dt:10.0f} frames/s  ({dt:.2f} s)")
    print("   |z|      ", json.dumps(prep.info["z_norm"]))
    print("   |ball|   ", json.dumps(prep.info["ball_norm"]))
    print("   radius   ", json.dumps(prep.info["radius"]), f"clipped {prep.info['clipped']}, suggested scale {prep.info.get('suggested_scale')}")
    print("   |ball| histogram", prep.info["ball_norm_histogram"]["counts"])

    # the R-GCN alone, warm, on batches of 512 graphs of the synthetic set
    emb = GraphEmbedder(EmbedConfig(), grep.info["relations"])
    part = g.slice(0, 512)
    emb.embed(part)
    reps = 5
    t0 = time.perf_counter()
    for _ in range(reps):
        emb.embed(part)
    dt = time.perf_counter() - t0
    print(f"R-GCN    {reps * 512 / dt:10.0f} graphs/s (embed(): text features + collate + forward, batch 512)")
    keep = [i for i, v in enumerate(part.column("nodes").to_pylist()) if v]
    nodes = part.column("nodes").to_pylist()
    cols = [part.column(c).to_pylist() for c in ("edge_src", "edge_dst", "edge_type")]
    batch = collate([emb.encoder.encode(nodes[i]) for i in keep], [(cols[0][i], cols[1][i], cols[2][i]) for i in keep],
                    emb.num_base, True)
    with torch.inference_mode():
        t0 = time.perf_counter()
        for _ in range(reps):
            emb.model(batch.x, batch.edge_index, batch.edge_type, batch.batch, batch.num_graphs)
        dt = time.perf_counter() - t0
    print(f"R-GCN    {reps * len(keep) / dt:10.0f} graphs/s (forward only, {len(keep)} graphs, {batch.x.shape[0]} nodes)")

    imgs = synthetic_frames(vis_frames)
    for size in (96, 64):
        _, vrep, dt = run(VisfeatStage(), VisfeatConfig(input_size=size), decode=Mem(imgs))
        print(f"visfeat  {vis_frames / dt:10.0f} frames/s  at {size}x{size} ({dt:.2f} s incl. model build; "
              f"encoder alone {vrep.info['frames_per_s']:.0f} frames/s)")
        if size == 96:
            print("   radius   ", json.dumps(vrep.info["radius"]), f"suggested scale {vrep.info.get('suggested_scale')}")


def bench_demo(data: Path, out: Path) -> None:
    from pipeline.config import load_config
    from pipeline.registry import StageRegistry
    from pipeline.runner import make_runner
    from sim.generate import generate_dataset

    specs = {
        "decode": "stages.decode.stage:DecodeStage",
        "caption": "stages.caption.stage:CaptionStage",
        "triples": "stages.triples.stage:TriplesStage",
        "graph": "stages.graph.stage:GraphStage",
        "embed": "stages.embed.stage:EmbedStage",
        "project": "stages.project.stage:ProjectStage",
        "visfeat": "stages.visfeat.stage:VisfeatStage",
    }
    registry = StageRegistry(specs=specs, targets={"extract": ("project", "visfeat")})
    t0 = time.perf_counter()
    generate_dataset(data, "ABCDE", seed=0)
    print(f"== demo: simulated scenes A..E into {data} in {time.perf_counter() - t0:.1f} s (skipped when current)")
    out.mkdir(parents=True, exist_ok=True)
    toml = out / "hyperdcm.toml"
    toml.write_text('[project]\nname = "bench"\n[store]\npath = "artifacts"\n'
                    + "".join(f'[scenes.{s}]\nrecordings = ["{data.resolve()}/{s}/*.mcap"]\n' for s in "ABCDE"))
    runner = make_runner(load_config(toml, (), registry.names), registry)
    plan = runner.plan("extract")
    t0 = time.perf_counter()
    runner.run(plan)
    wall = time.perf_counter() - t0
    print(f"extraction of 5 scenes (decode, caption, triples, graph, embed, project, visfeat): {wall:.1f} s wall, one process")
    per: dict[str, list[float]] = {}
    for n in runner.plan("extract").nodes:
        assert n.entry is not None
        d = per.setdefault(n.stage, [0.0, 0])
        d[0] += float(n.entry.manifest.get("seconds", 0.0))
        d[1] += n.entry.num_rows
    for stage, (secs, rows) in per.items():
        print(f"  {stage:8s} {secs:7.1f} s  {rows:6d} rows  {rows / secs if secs else float('inf'):8.0f} frames/s")
    for n in runner.plan("project").nodes:
        if n.stage == "project" and n.entry is not None:
            info = n.entry.manifest["report"]["info"]
            print(f"  project[{n.unit.scene}] radius {json.dumps(info['radius'])} |ball| p50 {info['ball_norm'].get('p50')} "
                  f"clipped {info['clipped']} empty {n.entry.manifest['report']['counters'].get('empty')}")
    # the Fig. 2 style plot of the demo scenes, through the CLI command
    from typer.testing import CliRunner

    from cli.embed import embed_app
    from cli.session import Session

    class _Session(Session):
        @property
        def registry(self) -> StageRegistry:  # type: ignore[override]
            return registry

    for source in ("project", "visfeat"):
        png = out / f"embeddings-{source}.png"
        res = CliRunner().invoke(embed_app, ["plot", "--scenes", "A..E", "--source", source, "--out", str(png)], obj=_Session(config_path=toml))
        print(" ", res.output.strip() or repr(res.exception))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--frames", type=int, default=400, help="synthetic frames per scene")
    ap.add_argument("--vis-frames", type=int, default=256)
    ap.add_argument("--demo", action="store_true", help="also run the real extraction on the simulator's scenes")
    ap.add_argument("--data", type=Path, default=None, help="where the simulator writes (default: a temp dir)")
    ap.add_argument("--out", type=Path, default=None, help="store, config and plots of --demo (default: a temp dir)")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    a = ap.parse_args()
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    bench_synthetic(a.scenes, a.frames, a.vis_frames)
    if a.demo:
        with tempfile.TemporaryDirectory() as tmp:
            bench_demo(a.data or Path(tmp) / "sim", a.out or Path(tmp) / "run")


if __name__ == "__main__":
    main()
