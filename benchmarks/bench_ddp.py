"""Data-parallel training speed: optimizer steps/s of `train` with one process vs `--nproc N`.

Builds a small simulator project once in ``--workdir`` (scenes A and B, decoded
and projected), then runs the same command

    hyperdcm-pipe train --method hyp --scenes A,B --preset cpu --epochs-per-scene E --threads 1 [--nproc N]

for each process count, alternating over ``--rounds`` so machine load hits
all alike, deleting the run directory before each (the run id does not
depend on --nproc, so the second would otherwise find the run finished).
Reported per process count (medians over rounds): steps/s of the training
loop (the results' stage_steps / stage_seconds: rank 0's clock, hooks and
the collectives included, evaluation and checkpoint writes excluded) and the
wall time of the whole command (interpreter start, spawning the ranks,
loading scenes, evaluation). Each rank uses one torch thread, so N ranks
use N cores.

Usage::

    python benchmarks/bench_ddp.py [--nproc 1 2] [--epochs 2] [--rounds 2] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SCENES = ["A", "B"]


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def _cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "cli.app", *args], cwd=cwd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def build_project(root: Path, trajectories: int) -> None:
    from sim.config import SimConfig
    from sim.generate import generate_dataset

    root.mkdir(parents=True, exist_ok=True)
    generate_dataset(root / "data", SCENES, seed=3, config=SimConfig(trajectories_per_scene=trajectories, recordings_per_scene=1, workers=1))
    scenes = "".join(f'[scenes.{s}]\nrecordings = ["data/{s}/*.mcap"]\n\n' for s in SCENES)
    (root / "hyperdcm.toml").write_text(f'[project]\nname = "bench-ddp"\n\n[store]\npath = "artifacts"\n\n{scenes}')
    _cli(["run", "project", "--scene", ",".join(SCENES)], root)  # cached after the first time


def timed_run(root: Path, nproc: int, method: str, epochs: int) -> tuple[float, float, int]:
    """(training steps/s, command wall seconds, steps) of one fresh run."""
    import pyarrow.parquet as pq

    from pipeline.store import ArtifactStore
    from training.run_dir import runs_root

    args = ["train", "--method", method, "--scenes", ",".join(SCENES), "--preset", "cpu", "--epochs-per-scene", str(epochs), "--threads", "1", "-q"]
    if nproc > 1:
        args += ["--nproc", str(nproc)]
    runs = runs_root(ArtifactStore(root / "artifacts"))
    for d in runs.glob(f"{method}-*") if runs.exists() else []:
        shutil.rmtree(d)
    t0 = time.perf_counter()
    _cli(args, root)
    wall = time.perf_counter() - t0
    (run,) = runs.glob(f"{method}-*")
    rows = pq.read_table(run / "results.parquet").to_pylist()
    per_stage = {r["stage"]: (r["stage_steps"], r["stage_seconds"]) for r in rows}
    steps = sum(s for s, _ in per_stage.values())
    seconds = sum(t for _, t in per_stage.values())
    return steps / seconds, wall, steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nproc", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--method", default="hyp")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--trajectories", type=int, default=6, help="simulated trajectories per scene")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/hyperdcm-bench-ddp"))
    a = ap.parse_args()
    build_project(a.workdir, a.trajectories)
    import torch

    print(f"{os.cpu_count()} CPU cores, torch {torch.__version__}, load average {_load()}")
    rates: dict[int, list[float]] = {n: [] for n in a.nproc}
    walls: dict[int, list[float]] = {n: [] for n in a.nproc}
    steps = 0
    for r in range(a.rounds):
        for n in a.nproc:
            rate, wall, steps = timed_run(a.workdir, n, a.method, a.epochs)
            rates[n].append(rate)
            walls[n].append(wall)
            print(f"  round {r + 1}, {n} process(es): {rate:.2f} steps/s, command {wall:.1f}s (load {_load()})", flush=True)
    base = statistics.median(rates[a.nproc[0]])
    print(f"train --method {a.method} --preset cpu (batch 32 + 16 replay), {steps} steps over scenes {','.join(SCENES)}, "
          f"1 thread per process, medians of {a.rounds} rounds:")
    for n in a.nproc:
        m = statistics.median(rates[n])
        print(f"  --nproc {n}: {m:.2f} steps/s ({m / base:.2f}x), command {statistics.median(walls[n]):.1f}s")


if __name__ == "__main__":
    main()
