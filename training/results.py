"""The results table of a run and the paper's summary numbers.

One row per (stage, evaluated scene): after stage X (model "1~X") every scene
seen so far is evaluated. Columns: identification (run_id, method, seed,
preset), ``stage`` (1-based) and ``stage_scene``, ``eval_scene``, the metrics of
:class:`training.evaluate.SceneMetrics`, and the stage's cost and losses
(repeated on each of its rows): ``stage_seconds`` (training wall time, hooks
included, evaluation and checkpoint writes excluded), ``stage_steps``
(optimizer steps), ``hook_seconds`` (the part of stage_seconds spent in the method's
per-step hooks: replay draws, memory insertion, SI bookkeeping), ``train_loss`` / ``train_diffusion_loss`` / ``train_extra_loss``
(means over the stage's last epoch), the replay memory's occupancy at the
stage's end: ``memory_size`` (items held), ``memory_capacity`` (the budget),
``memory_offered`` (samples offered to it so far) and ``memory_clusters``
(items per cluster; one entry for the reservoir; null without a memory).

The table is written as Parquet and JSON after every stage (atomically), so
a resumed run knows which stages are finished.

Summary (paper, Table I): SR(1~X) is the mean SR over the scenes seen so far
(1..X), evaluated with the checkpoint after stage X -- so SR(1~A) is SR on A
after training A, and SR(1~E) averages A..E after training E.
Drop = SR(1~first) - SR(1~last). Also per stage: SR on the latest scene
(adaptation, Fig. 6 right) and the stage cost (Fig. 6 left); and, beyond the
paper, the average forgetting (best minus final SR of each earlier scene).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import StoreError, environment_failure
from pipeline.plain import plain
from pipeline.temporaries import remove_dead_writers_temporaries, write_atomic

RESULT_FIELDS: list[tuple[str, pa.DataType]] = [
    ("run_id", pa.string()),
    ("method", pa.string()),
    ("seed", pa.int64()),
    ("preset", pa.string()),
    ("stage", pa.int64()),
    ("stage_scene", pa.string()),
    ("eval_scene", pa.string()),
    ("sr", pa.float64()),
    ("gc_waypoint_cos", pa.float64()),
    ("gc_trajectory_cos", pa.float64()),
    ("gc_action_mse", pa.float64()),
    ("uc_waypoint_cos", pa.float64()),
    ("uc_action_mse", pa.float64()),
    ("dist_mse", pa.float64()),
    ("n_cases", pa.int64()),
    ("success_delta", pa.float64()),
    ("train_loss", pa.float64()),
    ("train_diffusion_loss", pa.float64()),
    ("train_extra_loss", pa.float64()),
    ("stage_seconds", pa.float64()),
    ("stage_steps", pa.int64()),
    ("hook_seconds", pa.float64()),
    ("eval_seconds", pa.float64()),
    ("memory_size", pa.int64()),
    ("memory_capacity", pa.int64()),
    ("memory_offered", pa.int64()),
    ("memory_clusters", pa.list_(pa.int64())),
    # metres per waypoint unit the eval scene's actions were normalised by; deployment
    # multiplies the policy's output by the same number (absent in runs before it was recorded)
    ("waypoint_spacing_m", pa.float64()),
]
RESULT_SCHEMA = pa.schema([pa.field(n, t) for n, t in RESULT_FIELDS])


class ResultsFileError(StoreError):
    """A run's results.parquet or predictions.parquet cannot be read (torn, truncated, not Parquet)."""


#: how a run's result files come back: the trainer evaluates the finished stages that lack rows again
REEVALUATE = (
    "move results.parquet, results.json and predictions.parquet out of the run directory and rerun the same "
    "`hyperdcm-pipe train` command: it evaluates the finished stages again from their checkpoints"
)


def read_run_table(path: Path) -> list[dict[str, Any]]:
    """The rows of one of a run's Parquet files ([] when absent); a damaged one is a :class:`ResultsFileError`."""
    if not path.exists():
        return []
    try:
        return pq.read_table(path).to_pylist()
    except (OSError, pa.ArrowException) as exc:  # a torn file: ArrowInvalid, or a bare OSError from the footer's thrift
        if isinstance(exc, OSError) and environment_failure(exc) is not None:
            raise  # permissions, a full disk: the CLI names the fix for those
        raise ResultsFileError(f"{path}: unreadable ({type(exc).__name__}: {str(exc)[:200]}); {REEVALUATE}") from None


class ResultsTable:
    """Rows of one run, persisted next to its checkpoints."""

    def __init__(self, parquet: Path, json_path: Path) -> None:
        self.parquet = parquet
        self.json_path = json_path
        self.rows: list[dict[str, Any]] = read_run_table(parquet)

    def waypoint_spacing(self) -> dict[str, float]:
        """Eval scene -> the waypoint spacing (m) the run trained it with, where recorded."""
        return {str(r["eval_scene"]): float(r["waypoint_spacing_m"]) for r in self.rows if r.get("waypoint_spacing_m")}

    def stages_done(self) -> set[int]:
        return {int(r["stage"]) for r in self.rows}

    def add_stage(self, rows: Sequence[dict[str, Any]]) -> None:
        stages = {int(r["stage"]) for r in rows}
        self.rows = [r for r in self.rows if int(r["stage"]) not in stages] + [dict(r) for r in rows]
        self.rows.sort(key=lambda r: (int(r["stage"]), str(r["eval_scene"])))
        self._write()

    def _write(self) -> None:
        # the JSON first, the parquet last: the parquet says which stages are done, so a kill between the two
        # leaves a stage to evaluate again (and both rewritten), never a "complete" run whose JSON lacks a stage
        self._write_json()
        table = pa.Table.from_pylist([{n: r.get(n) for n, _ in RESULT_FIELDS} for r in self.rows], schema=RESULT_SCHEMA)
        write_atomic(self.parquet, lambda f: pq.write_table(table, f, compression="zstd"))

    def _write_json(self) -> None:
        body = (json.dumps(plain({"rows": self.rows, "summary": summarise(self.rows)}), indent=2) + "\n").encode()
        write_atomic(self.json_path, lambda f: f.write(body))

    def repair_json(self) -> bool:
        """Rewrite ``results.json`` from the parquet's rows when it is missing, unreadable or says other rows
        (written by a version that committed the parquet first and was killed between the two); whether it did."""
        try:
            held = json.loads(self.json_path.read_text()).get("rows")
        except (OSError, ValueError, AttributeError):
            held = None
        if not self.rows or held == json.loads(json.dumps(plain(self.rows))):
            return False
        remove_dead_writers_temporaries(self.json_path.parent)
        self._write_json()
        return True


NO_CASES = "n/a (0 test cases)"


def defined_mean(values: Sequence[float | None]) -> float | None:
    """Mean of the values that exist; None when none does (a metric over zero test cases is undefined)."""
    vals = [float(v) for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """SR(1~X) per stage, Drop, SR on the latest scene, and per-stage cost.

    Scenes without test cases (sr null) are left out of SR(1~X) and named in
    ``scenes_without_test_cases``; a stage none of whose scenes has one has
    SR(1~X) None, and so does Drop if it starts or ends there.
    """
    by_stage: dict[int, list[dict[str, Any]]] = {}
    for r in rows:
        by_stage.setdefault(int(r["stage"]), []).append(r)
    stages = []
    for s in sorted(by_stage):
        rs = by_stage[s]
        latest = [r for r in rs if r["eval_scene"] == r["stage_scene"]]
        stages.append(
            {
                "stage": s,
                "scene": rs[0]["stage_scene"],
                "sr_seen": defined_mean([r["sr"] for r in rs]),
                "sr_latest": latest[0]["sr"] if latest else None,
                "gc_waypoint_cos_seen": defined_mean([r["gc_waypoint_cos"] for r in rs]),
                "gc_action_mse_seen": defined_mean([r["gc_action_mse"] for r in rs]),
                "stage_seconds": rs[0]["stage_seconds"],
                "stage_steps": rs[0]["stage_steps"],
                "train_loss": rs[0]["train_loss"],
            }
        )
    ends = (stages[0]["sr_seen"], stages[-1]["sr_seen"]) if len(stages) >= 2 else (None, None)
    drop = ends[0] - ends[1] if ends[0] is not None and ends[1] is not None else None
    without = sorted({str(r["eval_scene"]) for r in rows if r["sr"] is None})
    return {"stages": stages, "drop": drop, "forgetting": forgetting(rows), "scenes_without_test_cases": without}


def forgetting(rows: Sequence[dict[str, Any]]) -> float | None:
    """Mean over the scenes before the last of (best SR on the scene before the last stage - its SR at the last stage).

    Chaudhry et al.'s definition, the one the report's ``SRMatrix.forgetting``
    computes: the best is taken over stages 1..T-1, so a scene that improves at
    the last stage has negative forgetting.

    Not a number of the paper; it complements Drop, which also moves with how
    well stage 1 learned and with how well the last scene is learned. Scenes
    without test cases have no SR and are left out.
    """
    if not rows:
        return None
    last = max(int(r["stage"]) for r in rows)
    final = {r["eval_scene"]: r["sr"] for r in rows if int(r["stage"]) == last and r["sr"] is not None}
    latest_scene = next(r["stage_scene"] for r in rows if int(r["stage"]) == last)
    best: dict[str, float] = {}
    for r in rows:
        if r["sr"] is not None and int(r["stage"]) < last:
            best[r["eval_scene"]] = max(best.get(r["eval_scene"], float("-inf")), r["sr"])
    old = [s for s in final if s != latest_scene and s in best]
    return sum(best[s] - final[s] for s in old) / len(old) if old else None


def _num(value: float | None, spec: str) -> str:
    return NO_CASES if value is None else format(value, spec)


def format_summary(rows: Sequence[dict[str, Any]]) -> str:
    """A small text table: one line per stage, then Drop."""
    s = summarise(rows)
    if not s["stages"]:
        return "no finished stages"
    w = len(NO_CASES) + 1
    lines = [f"{'stage':<8}{'SR(1~X)':>{w}}{'SR latest':>{w}}{'gc cos':>{w}}{'gc mse':>{w}}{'seconds':>9}{'steps':>7}"]
    for st in s["stages"]:
        label = f"1~{st['scene']}"
        lines.append(
            f"{label:<8}{_num(st['sr_seen'], '.1f'):>{w}}{_num(st['sr_latest'], '.1f'):>{w}}"
            f"{_num(st['gc_waypoint_cos_seen'], '.3f'):>{w}}{_num(st['gc_action_mse_seen'], '.3f'):>{w}}"
            f"{st['stage_seconds']:>9.1f}{st['stage_steps']:>7d}"
        )
    first, last = s["stages"][0]["scene"], s["stages"][-1]["scene"]
    if len(s["stages"]) >= 2:
        lines.append(f"Drop = SR(1~{first}) - SR(1~{last}) = {_num(s['drop'], '.1f')}")
        lines.append(f"Forgetting = mean over earlier scenes of (best SR before the last stage - final SR) = {_num(s['forgetting'], '.1f')}")
    if s["scenes_without_test_cases"]:
        lines.append(
            f"scenes without test cases (left out of SR(1~X), Drop and Forgetting): {', '.join(s['scenes_without_test_cases'])}; "
            "their recordings put no trajectory in the test split (see decode's warnings; decode.min_segment_frames)"
        )
    return "\n".join(lines)
