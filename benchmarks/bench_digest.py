"""What checking every part's sha256 on read costs. Prints figures; asserts nothing.

Run it in a project whose scenes are extracted (e.g. the demo project):

    .venv/bin/python benchmarks/bench_digest.py [--project DIR] [--scene B] [--repeat 3]

1. Training's data loading: for every scene, the frames and ball-embedding entries are
   read as `training.data.load_scene` reads them (Parquet read, JPEG decode to the cpu
   preset's 32x32); the digest check is timed apart (sha256 of the same parts, from the
   page cache) and given as a fraction of the whole load.
2. `run`: a fully cached `run extract --scene S` (nothing is read, so nothing is hashed)
   and `run caption --scene S --force`, which reads the scene's decode entries: the
   hashing of those parts as a fraction of that command's wall time.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _parts_hash_s(entries: list, repeat: int) -> float:  # type: ignore[type-arg]
    from pipeline.filehash import sha256_file

    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for e in entries:
            for p in e.part_paths:
                sha256_file(p)
        best = min(best, time.perf_counter() - t0)
    return best


def _newest_per_unit(store, stage: str) -> dict[str, list]:  # type: ignore[no-untyped-def, type-arg]
    from pipeline.store import Entry

    newest: dict[tuple[str, str], Entry] = {}
    for e in store.iter_entries(stage):
        if isinstance(e, Entry):
            unit = e.manifest.get("unit") or {}
            k = (unit.get("scene", ""), unit.get("recording", ""))
            if k not in newest or e.manifest.get("created", "") > newest[k].manifest.get("created", ""):
                newest[k] = e
    by_scene: dict[str, list] = {}  # type: ignore[type-arg]
    for (scene, _rec), e in sorted(newest.items()):
        by_scene.setdefault(scene, []).append(e)
    return by_scene


def bench_training_load(project: Path, repeat: int) -> None:
    from pipeline.storage import entry as entry_module
    from pipeline.store import ArtifactStore
    from training.data import TRAINING_FRAME_COLUMNS, decode_images

    store = ArtifactStore(project / "artifacts")
    frames = _newest_per_unit(store, "decode")
    ball = _newest_per_unit(store, "project")
    total_load = total_hash = 0.0
    nbytes = 0
    for scene in sorted(frames):
        entries = frames[scene] + ball.get(scene, [])
        for e in entries:  # page cache warm, memo filled: the reads below hash nothing
            e.read()
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            for e in frames[scene]:
                decode_images(e.read(TRAINING_FRAME_COLUMNS).column("image").to_pylist(), (32, 32))
            for e in ball.get(scene, []):
                e.read(["recording", "trajectory", "frame", "ball"])
            best = min(best, time.perf_counter() - t0)
        h = _parts_hash_s(entries, repeat)
        nbytes += sum(e.size_bytes for e in entries)
        total_load += best
        total_hash += h
        print(f"scene {scene}: load {best * 1e3:.1f} ms, sha256 of its {sum(len(e.part_paths) for e in entries)} parts {h * 1e3:.2f} ms ({h / (best + h):.1%})")
    assert entry_module._VERIFIED_PARTS  # the reads above did go through the checked path
    print(
        f"training data loading, all scenes: {total_load:.3f} s + digests {total_hash * 1e3:.1f} ms over "
        f"{nbytes / 2**20:.1f} MiB = {total_hash / (total_load + total_hash):.2%} of the load"
    )


def bench_run(project: Path, scene: str) -> None:
    from pipeline.store import ArtifactStore

    env = dict(os.environ, PYTHONPATH=str(REPO))
    cli = [sys.executable, "-m", "cli.app"]
    subprocess.run([*cli, "run", "extract", "--scene", scene], cwd=project, env=env, check=True, capture_output=True)
    t0 = time.perf_counter()
    subprocess.run([*cli, "run", "extract", "--scene", scene], cwd=project, env=env, check=True, capture_output=True)
    cached = time.perf_counter() - t0
    print(f"fully cached `run extract --scene {scene}`: {cached:.2f} s; no part is read, so the digest check costs 0 % of it")
    t0 = time.perf_counter()
    subprocess.run([*cli, "run", "caption", "--scene", scene, "--force"], cwd=project, env=env, check=True, capture_output=True)
    forced = time.perf_counter() - t0
    decode = _newest_per_unit(ArtifactStore(project / "artifacts"), "decode").get(scene, [])
    h = _parts_hash_s(decode, 3)
    print(
        f"`run caption --scene {scene} --force` (reads the scene's decode entries, "
        f"{sum(e.size_bytes for e in decode) / 2**20:.1f} MiB): {forced:.2f} s, of which hashing them {h * 1e3:.1f} ms = {h / forced:.2%}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--project", type=Path, default=Path.cwd())
    ap.add_argument("--scene", default="B")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-run", action="store_true", help="only the training-load figure")
    args = ap.parse_args()
    bench_training_load(args.project, args.repeat)
    if not args.skip_run:
        bench_run(args.project, args.scene)


if __name__ == "__main__":
    main()
