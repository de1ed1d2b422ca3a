"""What offline SR does a predictor that sees no image at all get on a run's own test cases?

    .venv/bin/python benchmarks/offline_references.py RUN_DIR [RUN_DIR ...] [--delta 2.0,1.0] [--scenes A,B]

Offline SR (the paper's protocol, :mod:`training.evaluate`) counts a test case
when more than ``success_fraction`` of the 8 predicted waypoints lie within
``success_delta`` spacings of the true ones. A policy that knows only a
scene's average motion already passes many cases, so a run's SR means
little without that floor beside it. This prints, per scene, on exactly the
trainer's test cases (:func:`training.samples.draw_test_cases` with the
first run's ``eval_cases`` and ``eval_seed``, labels in the scene's
waypoint-spacing units as training cuts them), the SR at each ``--delta``
and the action MSE of three constant predictors:

* ``scene``: the scene's mean training path (mean over its train-split
  anchors' labels, the labels the trainer fits);
* ``all``: one mean path over the labels of all the run's scenes pooled
  (what a model that ignores which scene it is in can do at best, roughly);
* ``straight``: straight ahead (+x in the robot frame) at the scene's mean
  label step length.

Beside them: each run's own SR and gc action MSE per scene at its last
evaluated stage, from its ``results.parquet`` (at the run's own
``success_delta`` only; the table has no SR at other deltas). Several runs
can be given when they share the cases (same scenes, policy config, eval
settings and decode entries); the first one's settings define them. The
store is the first run directory's grandparent, as in
``benchmarks/probe_conditioning.py``; nothing is written.

A last line per scene gives the heading of the scene's mean path and how far (largest waypoint distance, spacings)
the loss-weighted mean path moves from ``scene``: training supervises an
anchor's action only for goal offsets with ``min_action_distance < k <
max_action_distance``, so anchors near a trajectory's end weigh less.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.offline_references import REFERENCES, case_settings, compute_references, draw_run_cases, load_run_scenes  # noqa: E402

if TYPE_CHECKING:
    from training.run_dir import RunDir, RunSpec


@dataclass(frozen=True)
class RunSummary:
    """One run's spec and its per-scene SR and gc action MSE at its last evaluated stage."""

    label: str
    spec: RunSpec
    stage: int | None
    sr: dict[str, float | None]
    mse: dict[str, float | None]
    delta: float | None


def read_run(run: RunDir, spec: RunSpec) -> RunSummary:
    """The run's last-stage rows of ``results.parquet`` (empty when it has none yet)."""
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = pq.read_table(run.results_parquet).to_pylist() if run.results_parquet.exists() else []
    stage = max((int(r["stage"]) for r in rows), default=None)
    last = [r for r in rows if r["stage"] == stage]
    deltas = {float(r["success_delta"]) for r in last}
    return RunSummary(
        label=run.path.name,
        spec=spec,
        stage=stage,
        sr={r["eval_scene"]: r["sr"] for r in last},
        mse={r["eval_scene"]: r["gc_action_mse"] for r in last},
        delta=deltas.pop() if len(deltas) == 1 else None,
    )


def preview_matches(run: RunDir, stage: int | None, scene: str, cases: np.ndarray, truth: np.ndarray) -> tuple[int, int]:
    """(matching, stored) previewed cases of ``run``'s ``predictions.parquet``: the check that these are its cases.

    The trainer keeps its first few test cases (anchor, goal, offset, true
    waypoints) per stage and scene; each must equal the case drawn here.
    """
    import pyarrow.parquet as pq

    if stage is None or not run.predictions_parquet.exists():
        return 0, 0
    rows = [r for r in pq.read_table(run.predictions_parquet).to_pylist() if r["stage"] == stage and r["eval_scene"] == scene]
    ok = 0
    for r in rows:
        k = int(r["case"])
        ok += int(
            k < len(cases)
            and (int(cases[k]["anchor"]), int(cases[k]["goal"]), int(cases[k]["distance"])) == (r["anchor"], r["goal"], r["distance"])
            and np.allclose(np.asarray(r["truth"]), truth[k].reshape(-1), atol=1e-5)
        )
    return ok, len(rows)


def fmt(v: float | None, spec: str = "5.1f") -> str:
    return "    -" if v is None else format(v, spec)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="training run directories (<store>/runs/<method>-<hash>); the first defines the cases")
    ap.add_argument("--delta", default=None, help="comma-separated success radii in spacings (default: the first run's success_delta)")
    ap.add_argument("--scenes", default=None, help="comma-separated (default: the first run's scenes)")
    args = ap.parse_args(argv)
    import torch

    from evaluation.learned_policy import open_run
    from pipeline.config import StoreSettings
    from pipeline.store import open_store
    from policies.nomad.config import NomadConfig
    from training.config import TrainConfig

    torch.set_num_threads(1)
    opened = [open_run(p) for p in args.runs]
    spec = opened[0][1]
    store = open_store(StoreSettings(), Path.cwd(), str(args.runs[0].resolve().parent.parent))
    want = case_settings(spec, store)
    for run, other in opened[1:]:
        if case_settings(other, store) != want:
            sys.exit(f"{run.path}: its scenes, policy config, eval settings or decode entries differ from {opened[0][0].path.name}'s: "
                     "it evaluates other cases; give it on its own")
    summaries = [read_run(run, s) for run, s in opened]
    cfg = NomadConfig.from_dict(spec.policy)
    tc = TrainConfig().replace(**spec.train)
    deltas = [float(d) for d in args.delta.split(",")] if args.delta else [tc.success_delta]
    shown = args.scenes.split(",") if args.scenes else list(spec.scenes)

    scenes = load_run_scenes(store, spec)
    refs_out = compute_references(store, spec, opened[0][0].path.name, deltas, scenes=scenes)
    refs = list(REFERENCES)

    print(f"cases: draw_test_cases(eval_cases={tc.eval_cases}, eval_seed={tc.eval_seed}), success when > {tc.success_fraction:.0%} "
          f"of {cfg.len_traj_pred} waypoints within delta (spacings)")
    for s in summaries:
        print(f"run {s.label}: stage {s.stage}, results at delta {s.delta}")
    head = f"{'scene':5} {'cases':>5} " + " ".join(f"{'SR@' + format(d, 'g') + ' ' + r:>14}" for d in deltas for r in refs)
    head += " " + " ".join(f"{'MSE ' + r:>13}" for r in refs)
    head += "".join(f" | {s.spec.method + ' SR@' + format(s.delta or float('nan'), 'g'):>12} {'MSE':>6}" for s in summaries)
    print(head)
    notes = []
    for name in shown:
        sr = refs_out.scene(name)
        line = f"{name:5} {sr.n_cases:5d} "
        cells = [f"{fmt(sr.scores[d][r].sr):>14}" for d in deltas for r in refs]
        line += " ".join(cells) + " " + " ".join(f"{fmt(sr.scores[deltas[-1]][r].mse, '.3f'):>13}" for r in refs)
        line += "".join(f" | {fmt(s.sr.get(name)):>12} {fmt(s.mse.get(name), '.3f'):>6}" for s in summaries)
        print(line, flush=True)
        cases, truth = draw_run_cases(scenes[name], spec)
        ok, stored = preview_matches(opened[0][0], summaries[0].stage, name, cases, truth)
        notes.append(f"{name}: loss-weighted mean path is {sr.weighted_gap:.3f} spacings "
                     f"from the scene mean at most; spacing {sr.spacing:.3f} m, mean step {sr.paths['straight'][0][0]:.3f}, "
                     f"scene mean path ends {sr.end_heading_deg:+.0f} deg from straight ahead; "
                     f"{ok} of the {stored} cases {opened[0][0].path.name} previews match these")
    print("\n".join(notes))


if __name__ == "__main__":
    main()
