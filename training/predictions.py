"""Sampled vs true waypoints of a few test cases per (stage, scene): the data behind the paper's Fig. 4.

One row per case: ``stage`` (1-based), ``stage_scene``, ``eval_scene``,
``case`` (index into the scene's fixed test cases, so the same case across
methods and stages), its ``anchor`` / ``goal`` frame rows and temporal
``distance``, and three flattened (8, 2) trajectories in waypoint-spacing
units: ``truth``, ``goal_conditioned`` and ``unconditional`` samples of the
EMA policy with the evaluation's seeded noise. Rewritten atomically after
every stage, like the results table.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.temporaries import write_atomic
from training.results import read_run_table

if TYPE_CHECKING:  # readers of the table need no torch
    from training.evaluate import CasePreview

PREDICTION_SCHEMA = pa.schema(
    [
        ("run_id", pa.string()),
        ("method", pa.string()),
        ("seed", pa.int64()),
        ("stage", pa.int64()),
        ("stage_scene", pa.string()),
        ("eval_scene", pa.string()),
        ("case", pa.int64()),
        ("anchor", pa.int64()),
        ("goal", pa.int64()),
        ("distance", pa.int64()),
        ("truth", pa.list_(pa.float32())),
        ("goal_conditioned", pa.list_(pa.float32())),
        ("unconditional", pa.list_(pa.float32())),
    ]
)


def preview_rows(ident: dict[str, Any], cases: np.ndarray, preview: CasePreview) -> list[dict[str, Any]]:
    """Rows for one (stage, eval scene); ``ident`` holds run_id, method, seed, stage, stage_scene, eval_scene."""
    rows = []
    for k in range(len(preview.truth)):
        rows.append(
            {
                **ident,
                "case": k,
                "anchor": int(cases[k]["anchor"]),
                "goal": int(cases[k]["goal"]),
                "distance": int(cases[k]["distance"]),
                "truth": preview.truth[k].reshape(-1).tolist(),
                "goal_conditioned": preview.goal_conditioned[k].reshape(-1).tolist(),
                "unconditional": preview.unconditional[k].reshape(-1).tolist(),
            }
        )
    return rows


class PredictionsTable:
    """``predictions.parquet`` of a run."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows: list[dict[str, Any]] = read_run_table(path)

    def add_stage(self, stage: int, rows: list[dict[str, Any]]) -> None:
        self.rows = [r for r in self.rows if int(r["stage"]) != stage] + rows
        self.rows.sort(key=lambda r: (int(r["stage"]), str(r["eval_scene"]), int(r["case"])))
        table = pa.Table.from_pylist(self.rows, schema=PREDICTION_SCHEMA)
        write_atomic(self.path, lambda f: pq.write_table(table, f, compression="zstd"))


def trajectories(row: dict[str, Any], column: str) -> np.ndarray:
    """A row's flattened trajectory back as (8, 2)."""
    return np.asarray(row[column], dtype=np.float64).reshape(-1, 2)
