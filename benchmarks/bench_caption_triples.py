"""Caption and triples benchmarks on simulator data (offline backends, CPU). Prints figures; asserts nothing.

1. Generates recordings with the simulator (default: the demo data set, 5 scenes,
   a few thousand frames after decode; ``--small``: one short recording per scene),
   runs decode -> caption (heuristic) -> triples (rules) through the pipeline and
   prints frames/s of each stage (stage run time from the entry manifests).
2. The backends alone, in-process: heuristic captions/s over every decoded frame
   (no dedup), rules-parser captions/s over every caption.
3. Caption quality against the ``/sim/ground_truth`` topic: precision / recall of
   the categories captions name (recall also by object size), and the share of
   caption triples between two objects that the ground truth states.

    .venv/bin/python benchmarks/bench_caption_triples.py [--small] [--scenes ABCDE] [--seed 0] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def run_pipeline(workdir: Path, scenes: str, seed: int, small: bool) -> tuple[dict, float]:
    from pipeline.config import load_config
    from pipeline.registry import StageRegistry
    from pipeline.runner import make_runner
    from pipeline.store import open_store
    from sim.config import SimConfig
    from sim.generate import generate_dataset
    from stages import default_registry
    from stages.caption.stage import CaptionStage
    from stages.triples.stage import TriplesStage

    sim = SimConfig(recordings_per_scene=1, trajectories_per_scene=2, leg_min_s=10.0, leg_max_s=14.0) if small else SimConfig()
    t0 = time.perf_counter()
    recordings = generate_dataset(workdir / "data", scenes, seed=seed, config=sim)
    t_gen = time.perf_counter() - t0
    toml = "[project]\nname = 'bench'\n" + "".join(
        f"[scenes.{s}]\nrecordings = [{', '.join(repr(str(p)) for p in paths)}]\n" for s, paths in recordings.items()
    )
    (workdir / "hyperdcm.toml").write_text(toml)
    base = default_registry()
    # registered here in case the project's registry does not list them yet
    registry = StageRegistry(specs={**base.specs, "caption": CaptionStage, "triples": TriplesStage})
    cfg = load_config(workdir / "hyperdcm.toml", (), registry.names)
    runner = make_runner(cfg, registry, open_store(cfg.config.store, cfg.base_dir, workdir / "artifacts"))
    plan = runner.plan(["decode", "caption", "triples"], force=True)  # measure every stage, even when cached
    runner.run(plan)
    return {"plan": plan, "recordings": recordings}, t_gen


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--small", action="store_true", help="one short recording per scene (~500 frames)")
    ap.add_argument("--scenes", default="ABCDE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", type=Path, default=None, help="keep recordings and store here (reused when current)")
    args = ap.parse_args()

    from stages.caption.backends.heuristic import HeuristicCaptioner
    from stages.caption.config import DEFAULT_PALETTE, HeuristicCaptionConfig
    from stages.caption.golden import CategoryScores, RelationScores, named_categories, read_ground_truth, visible_categories
    from stages.triples.rules import parse_caption

    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        out, t_gen = run_pipeline(workdir, args.scenes, args.seed, args.small)
        plan = out["plan"]
        print(f"simulator: {sum(len(v) for v in out['recordings'].values())} recordings in {t_gen:.1f} s")

        per_stage: dict[str, list[float]] = {}
        tables: dict[tuple[str, str], dict] = {}
        for n in plan.nodes:
            rows = n.entry.manifest.get("rows") or n.entry.read(["frame"]).num_rows
            per_stage.setdefault(n.stage, [0, 0.0])
            per_stage[n.stage][0] += rows
            per_stage[n.stage][1] += float(n.entry.manifest["seconds"])
            tables.setdefault((n.unit.scene, n.unit.recording), {})[n.stage] = n
        for stage, (rows, secs) in per_stage.items():
            print(f"stage {stage:8s}: {int(rows):6d} frames in {secs:6.2f} s = {rows / max(secs, 1e-9):8.0f} frames/s")

        images, captions, stamps, truths, triples = [], [], [], [], []
        for (scene, _), nodes in sorted(tables.items()):
            frames = nodes["decode"].entry.read(["timestamp_ns", "image"])
            truth = read_ground_truth(Path(nodes["decode"].source.path))
            images += frames.column("image").to_pylist()
            ts = frames.column("timestamp_ns").to_pylist()
            truths += [truth[t] for t in ts]
            captions += nodes["caption"].entry.read(["caption"]).column("caption").to_pylist()
            triples += [
                [(x["subject"], x["predicate"], x["object"]) for x in row]
                for row in nodes["triples"].entry.read(["triples"]).column("triples").to_pylist()
            ]
        cap = HeuristicCaptioner(HeuristicCaptionConfig())
        t0, c0 = time.perf_counter(), time.process_time()
        again = cap.caption_batch(images)
        t_cap, c_cap = time.perf_counter() - t0, time.process_time() - c0
        assert again == captions
        t0, c0 = time.perf_counter(), time.process_time()
        for c in captions:
            parse_caption(c)
        t_parse, c_parse = time.perf_counter() - t0, time.process_time() - c0
        # CPU time too: on a shared machine wall time also counts other people's processes
        print(
            f"backend heuristic captioner: {len(images)} frames in {t_cap:.2f} s wall = {len(images) / t_cap:.0f} "
            f"frames/s ({len(images) / c_cap:.0f} frames/s of CPU time; no dedup)"
        )
        print(
            f"backend rules parser:        {len(captions)} captions in {t_parse:.3f} s wall = {len(captions) / t_parse:.0f} "
            f"captions/s ({len(captions) / c_parse:.0f} captions/s of CPU time)"
        )

        scores, relations = CategoryScores(), RelationScores()
        for c, t, truth in zip(captions, triples, truths):
            scores.add(named_categories(c, DEFAULT_PALETTE), visible_categories(truth))
            relations.add(t, truth, DEFAULT_PALETTE)
        print("named categories vs ground truth:", json.dumps(scores.summary()))
        print("object-object triples confirmed by ground truth:", json.dumps(relations.summary()))


if __name__ == "__main__":
    main()
