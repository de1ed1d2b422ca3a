"""Store and key benchmarks. Prints figures; asserts nothing.

1. Hashing a 1 GB recording: first time vs `sha256sum` on the same file,
   second time (a state-table lookup).
2. A whole scene: cold `run extract --scene B` vs the fully cached rerun
   (process wall time), and the store lookups alone (planning in-process).

    .venv/bin/python benchmarks/bench_store.py [--size-mb 1024] [--scene B]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def bench_hashing(size_mb: int, workdir: Path) -> None:
    from pipeline.filehash import FileDigests, sha256_file

    path = workdir / "recording.bin"
    block = os.urandom(1 << 20)
    with open(path, "wb") as f:
        for _ in range(size_mb):
            f.write(block)
    subprocess.run(["sha256sum", str(path)], check=True, capture_output=True)  # warm the page cache
    t0 = time.perf_counter()
    ref = subprocess.run(["sha256sum", str(path)], check=True, capture_output=True, text=True).stdout.split()[0]
    t_ref = time.perf_counter() - t0
    digests = FileDigests(workdir / "state")
    t0 = time.perf_counter()
    first, _ = digests.digest(path)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    second, _ = digests.digest(path)
    t_second = time.perf_counter() - t0
    assert first == second == ref == sha256_file(path)
    print(f"hash {size_mb} MB: sha256sum {t_ref:.2f}s | first digest {t_first:.2f}s ({t_first / t_ref:.2f}x) "
          f"| second digest (state table) {t_second * 1000:.2f} ms")


def bench_scene(scene: str, workdir: Path) -> None:
    from pipeline.config import load_config
    from pipeline.registry import load_registry
    from pipeline.runner import make_runner
    from pipeline.template import project_template
    from sim.generate import generate_dataset
    from stages import default_registry

    os.environ["HYPERDCM_STATE_DIR"] = str(workdir / "state")
    generate_dataset(workdir / "data/sim", [scene], seed=0)
    registry = default_registry()
    (workdir / "hyperdcm.toml").write_text(project_template(demo=True, registry=registry))
    cli = [sys.executable, "-m", "cli.app", "run", "extract", "--scene", scene]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    t0 = time.perf_counter()
    subprocess.run(cli, cwd=workdir, env=env, check=True, capture_output=True)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run(cli, cwd=workdir, env=env, check=True, capture_output=True)
    warm = time.perf_counter() - t0
    cfg = load_config(workdir / "hyperdcm.toml", (), registry.names)
    runner = make_runner(load_config(workdir / "hyperdcm.toml", (), registry.names), load_registry(registry, []))
    t0 = time.perf_counter()
    plan = runner.plan("extract", [scene])
    t_plan = time.perf_counter() - t0
    assert all(n.status == "HIT" for n in plan.nodes) and cfg
    print(f"scene {scene}: cold run {cold:.2f}s | cached rerun {warm:.2f}s ({100 * warm / cold:.1f}% of cold) "
          f"| store lookups (plan of {len(plan.nodes)} nodes) {t_plan * 1000:.1f} ms")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size-mb", type=int, default=1024)
    ap.add_argument("--scene", default="B")
    ap.add_argument("--skip-hash", action="store_true")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-store-"))
    try:
        if not args.skip_hash:
            bench_hashing(args.size_mb, work)
        bench_scene(args.scene, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
