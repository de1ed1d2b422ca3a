"""Simulator benchmark: default demo data set generation time and renderer speed.

    .venv/bin/python benchmarks/bench_sim.py            # both
    .venv/bin/python benchmarks/bench_sim.py --skip-dataset

Generation writes into a fresh temporary directory (so nothing is skipped as
up to date) unless ``--out`` is given.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from sim.config import SimConfig  # noqa: E402
from sim.generate import generate_dataset  # noqa: E402
from sim.layout import build_world  # noqa: E402
from sim.themes import SCENE_IDS  # noqa: E402


def bench_renderer(frames: int, width: int, height: int) -> None:
    print(f"renderer, {width}x{height}, {frames} frames per scene along a circle of poses")
    total_t, total_n = 0.0, 0
    for scene in SCENE_IDS:
        world = build_world(scene, 0, width, height)
        rng = np.random.default_rng(0)
        poses = []
        while len(poses) < frames:
            x = rng.uniform(world.bounds[0], world.bounds[2])
            y = rng.uniform(world.bounds[1], world.bounds[3])
            if world.is_free(x, y):
                poses.append((x, y, float(rng.uniform(-math.pi, math.pi))))
        world.render(*poses[0])  # build the renderer's static tables
        t0 = time.perf_counter()
        for p in poses:
            world.renderer.observe(*p, with_visible=False)
        t_img = time.perf_counter() - t0
        t0 = time.perf_counter()
        for p in poses:
            world.observe(*p)
        t_gt = time.perf_counter() - t0
        total_t += t_gt
        total_n += frames
        print(
            f"  {scene} {world.theme.name:10s} {len(world.objects):3d} objects  "
            f"image {frames / t_img:7.0f} fps   image+ground truth {frames / t_gt:7.0f} fps"
        )
    print(f"  all scenes: {total_n / total_t:.0f} fps (image + ground truth)")


def bench_dataset(out: Path | None, workers: int) -> None:
    cfg = SimConfig(workers=workers)
    with tempfile.TemporaryDirectory(prefix="bench_sim_") as tmp:
        target = out or Path(tmp)
        frames = 0
        t0 = time.perf_counter()

        def count(ev: object) -> None:
            nonlocal frames
            frames += getattr(ev, "frames", 0)

        result = generate_dataset(target, "".join(SCENE_IDS), seed=0, config=cfg, progress=count)
        dt = time.perf_counter() - t0
        size = sum(p.stat().st_size for paths in result.values() for p in paths)
    n = sum(len(v) for v in result.values())
    print(
        f"default demo data set: {len(result)} scenes, {n} recordings, "
        f"{cfg.trajectories_per_scene} trajectories per scene, {frames} camera frames, "
        f"{size / 2**20:.1f} MiB in {dt:.1f} s (workers={workers or 'auto'})"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300, help="frames per scene for the renderer benchmark")
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--workers", type=int, default=0, help="generation processes (0: one per core)")
    ap.add_argument("--out", type=Path, default=None, help="keep the generated data set here")
    ap.add_argument("--skip-dataset", action="store_true")
    ap.add_argument("--skip-renderer", action="store_true")
    args = ap.parse_args()
    if not args.skip_renderer:
        bench_renderer(args.frames, args.width, args.height)
    if not args.skip_dataset:
        bench_dataset(args.out, args.workers)


if __name__ == "__main__":
    main()
