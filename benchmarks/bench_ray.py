"""Local executor vs Ray executor: frames/s of caption + triples (+ graph) + embed. Prints figures; asserts nothing.

Simulates scene(s) (default: scene B of the demo data set, two recordings,
~1,000 frames), decodes them once (untimed), then rebuilds caption, triples,
graph and embed (``force``: the same entries every time) with

* the local executor, in this process;
* the Ray executor on a local Ray instance of ``--cpus`` CPUs (default 2),
  once with ``compute = "actors"`` (an actor pool per entry and stage, the
  model loaded once per actor) and once with ``compute = "tasks"`` (Ray's
  long-lived worker processes, setup once per process);

each ``--reps`` times (the first Ray repetition pays the workers' imports).
Ray's start-up (``ray.init``) is timed on its own and printed separately;
each line also shows how much of the wall time the workers spent in the
stages' ``process()``. Every Ray entry is checked equal to the local one.

    .venv/bin/python benchmarks/bench_ray.py [--scenes B] [--cpus 2] [--reps 2] [--batch 64] [--small] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

STAGES = ["caption", "triples", "graph", "embed"]
TIMED = ("caption", "triples", "embed")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="B")
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray instance")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64, help="Ray batch (distinct items) of caption and triples")
    ap.add_argument("--small", action="store_true", help="one short recording per scene (~100 frames)")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--compute", default="actors,tasks", help="Ray compute modes to run, in order")
    args = ap.parse_args()

    import torch  # noqa: F401 - the driver's own imports are not what is measured

    import stages.embed.model  # noqa: F401
    from pipeline.config import load_config
    from pipeline.executors import make_executor
    from pipeline.runner import make_runner
    from pipeline.store import open_store
    from sim.config import SimConfig
    from sim.generate import generate_dataset
    from stages import default_registry

    with tempfile.TemporaryDirectory() as tmp:
        work = args.workdir or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        sim = SimConfig(recordings_per_scene=1, trajectories_per_scene=2, leg_min_s=10.0, leg_max_s=12.0) if args.small else SimConfig()
        recordings = generate_dataset(work / "data", args.scenes, seed=0, config=sim)
        toml = "[project]\nname = 'bench-ray'\n" + "".join(
            f"[scenes.{s}]\nrecordings = [{', '.join(repr(str(p)) for p in paths)}]\n" for s, paths in recordings.items()
        )
        (work / "hyperdcm.toml").write_text(toml)
        registry = default_registry()

        def runner(overrides: list[str] = []):  # type: ignore[no-untyped-def]  # noqa: B006
            cfg = load_config(work / "hyperdcm.toml", overrides, registry.names)
            return make_runner(cfg, registry, open_store(cfg.config.store, cfg.base_dir, work / "artifacts"))

        r = runner()
        r.run(r.plan("decode"))  # untimed, shared by every run
        frames = sum(n.entry.read(["frame"]).num_rows for n in r.plan("decode").nodes)
        print(f"{frames} frames in {sum(len(v) for v in recordings.values())} recordings of scene(s) {args.scenes}; "
              f"{args.cpus} CPUs for Ray; machine: {os.cpu_count()} cores")

        reference: dict[str, object] = {}

        def timed(label: str, overrides: list[str], executor=None) -> float:  # type: ignore[no-untyped-def]
            rr = runner(overrides)
            plan = rr.plan(STAGES, force=True)
            t0 = time.perf_counter()
            rr.run(plan, executor=executor)
            wall = time.perf_counter() - t0
            per: dict[str, float] = {}
            busy: dict[str, float] = {}
            for n in plan.nodes:
                if n.stage in STAGES:
                    m = n.entry.manifest
                    per[n.stage] = per.get(n.stage, 0.0) + m["seconds"]
                    ex = m["report"]["info"].get("executor")
                    if ex:
                        busy[n.stage] = busy.get(n.stage, 0.0) + ex.get("process_s", 0.0)
                    table = n.entry.read()
                    ref = reference.setdefault(n.key, table)
                    if not ref.equals(table):  # type: ignore[attr-defined]
                        print(f"  !! {n.stage} {n.unit.recording}: rows differ from the local run")
            chain = sum(per[s] for s in TIMED)
            stages_txt = ", ".join(
                f"{s} {per[s]:.2f} s" + (f" (process {busy[s]:.2f} s)" if s in busy else "") for s in STAGES
            )
            print(f"  {label:<22} caption+triples+embed {chain:6.2f} s = {frames / chain:7.1f} frames/s | wall {wall:6.2f} s | {stages_txt}")
            return chain

        print("local executor")
        local = [timed(f"local #{i + 1}", []) for i in range(args.reps)]

        ex = make_executor("ray", runner().config.config.executor, registry.names)
        ex.settings = ex.settings.model_copy(update={"num_cpus": args.cpus})
        t0 = time.perf_counter()
        ex.start()
        startup = time.perf_counter() - t0
        print(f"Ray start-up (ray.init, {args.cpus} CPUs, once per run): {startup:.2f} s")
        results: dict[str, list[float]] = {}
        try:
            for compute in args.compute.split(","):
                print(f"ray executor, compute = {compute}")
                over = [f"executor.ray.stages.{s}.compute={compute}" for s in TIMED]
                over += [f"executor.ray.stages.{s}.batch_size={args.batch}" for s in ("caption", "triples")]
                # the executor's settings are its own ([executor.ray] of this config), the instance stays up
                ex.settings = runner(over).config.config.executor.ray.model_copy(update={"num_cpus": args.cpus})
                results[compute] = [timed(f"ray {compute} #{i + 1}", over, ex) for i in range(args.reps)]
        finally:
            ex.close()
        print("summary (caption+triples+embed seconds; best of the repetitions)")
        best_local = min(local)
        print(f"  local           {best_local:6.2f} s  {frames / best_local:7.1f} frames/s")
        for compute, secs in results.items():
            b = min(secs)
            print(f"  ray {compute:<11} {b:6.2f} s  {frames / b:7.1f} frames/s  (first run {secs[0]:.2f} s; "
                  f"slower than local by {b - best_local:+.2f} s; Ray start-up {startup:.2f} s)")


if __name__ == "__main__":
    main()
