"""Grid search of the regularisers' strengths (EWC, SI, LwF) on the demo's protocol.

Run it inside a demo project (``hyperdcm-pipe demo`` made one): every grid
point is an ordinary training run of the study (the ``cpu`` preset, 12 epochs
per scene, scenes A..E, the given seeds) that lands in the store's ``runs/``,
so the default values reuse the demo's runs and a rerun trains nothing. No
closed-loop evaluation: the grid ranks by the offline Drop = SR(1~A) - SR(1~E),
the column Table I is read by.

    python benchmarks/grid_regularisers.py --seeds 3 --workers 2

prints, per method and value, Drop and SR(1~E) as mean +- std over seeds and
the value with the lowest mean Drop, with the seed spread to judge it by.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

GRID = {
    "ewc": ("ewc_lambda", "1e5,1e6,1e7,1e8,1e9"),
    "si": ("si_lambda", "0.1,1,10,100"),
    "lwf": ("lwf_lambda", "0.3,1,3,10"),
}


def _mean_std(xs: list[float]) -> str:
    if len(xs) < 2:  # no spread is known from one seed; "± 0.0" would read as perfectly reproducible
        return f"{statistics.mean(xs):6.1f} (1 seed)"
    return f"{statistics.mean(xs):6.1f} ± {statistics.stdev(xs):4.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenes", default="A,B,C,D,E")
    ap.add_argument("--config", type=Path, default=Path("hyperdcm.toml"))
    for method, (field, values) in GRID.items():
        ap.add_argument(f"--{method}", default=values, help=f"{field} values (default {values})")
    a = ap.parse_args()

    from cli.session import Session
    from study.jobs import SessionArgs
    from study.plan import OnlineProtocol, TrainJob
    from study.runner import train_all
    from training.results import ResultsTable, summarise
    from training.run_dir import RunDir

    if not a.config.exists():
        sys.exit(f"{a.config}: not found; run this inside a demo project (`hyperdcm-pipe demo` creates one)")
    scenes = tuple(a.scenes.split(","))
    no_online = OnlineProtocol(episodes_per_scene=0)
    grid: list[tuple[str, str, tuple[str, ...]]] = []  # (method, value as typed, --set strings)
    for method, (field, _) in GRID.items():
        grid += [(method, v, (f"method.{field}={v}",)) for v in getattr(a, method).split(",") if v]
    grid += [(m, "-", ()) for m in ("none", "joint")]  # they frame the grid: how much is there to recover
    jobs = {(m, v, s): TrainJob(m, s, scenes, "cpu", None, sets, no_online) for m, v, sets in grid for s in range(a.seeds)}
    t0 = time.perf_counter()
    args = SessionArgs(a.config.resolve(), None, (), Session)
    outcomes, failed = train_all(list(jobs.values()), args, a.workers, print)
    if failed:
        sys.exit("failed runs: " + "; ".join(f"{k}: {v}" for k, v in failed.items()))
    run_of = {o.job: RunDir(o.run_dir) for o in outcomes}
    print(f"\n{len(outcomes)} runs ({sum(o.trained for o in outcomes)} trained now) in {time.perf_counter() - t0:.0f} s; "
          f"seeds 0..{a.seeds - 1}, scenes {','.join(scenes)}, cpu preset\n")
    print(f"{'method':<8}{'value':>8}   {'Drop':>13}   {'SR(1~' + scenes[-1] + ')':>13}   runs")
    best: dict[str, tuple[float, str]] = {}
    for m, v, _ in grid:
        runs = [run_of[jobs[(m, v, s)]] for s in range(a.seeds)]
        sums = [summarise(ResultsTable(r.results_parquet, r.results_json).rows) for r in runs]
        drops = [float(x["drop"]) for x in sums]
        final = [float(x["stages"][-1]["sr_seen"]) for x in sums]
        print(f"{m:<8}{v:>8}   {_mean_std(drops)}   {_mean_std(final)}   {' '.join(r.run_id for r in runs)}")
        if v != "-" and (m not in best or statistics.mean(drops) < best[m][0]):
            best[m] = (statistics.mean(drops), v)
    print()
    for m, (drop, v) in best.items():
        print(f"lowest mean Drop for {m}: {GRID[m][0]} = {v} ({drop:.1f})")


if __name__ == "__main__":
    main()
