"""Metrics over zero test cases are undefined: null in the results, n/a on screen and in the report, never 0."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

from tests.conftest import run_cli
from tests.fixtures.recordings import make_scene, write_mcap
from training.results import NO_CASES, format_summary, summarise


def _row(stage: int, stage_scene: str, scene: str, sr: float | None) -> dict[str, object]:
    cases = 0 if sr is None else 96
    return {
        "stage": stage, "stage_scene": stage_scene, "eval_scene": scene, "sr": sr, "n_cases": cases,
        "gc_waypoint_cos": None if sr is None else 0.5, "gc_action_mse": None if sr is None else 1.0,
        "stage_seconds": 1.0, "stage_steps": 10, "train_loss": 0.1,
    }  # fmt: skip


def test_scenes_without_cases_stay_out_of_sr_drop_and_forgetting() -> None:
    rows = [
        _row(1, "A", "A", 40.0),
        _row(2, "B", "A", 30.0), _row(2, "B", "B", None),
        _row(3, "C", "A", 20.0), _row(3, "C", "B", None), _row(3, "C", "C", 50.0),
    ]  # fmt: skip
    s = summarise(rows)
    assert [st["sr_seen"] for st in s["stages"]] == [40.0, 30.0, 35.0]  # B is not averaged in as 0
    assert s["drop"] == 5.0 and s["forgetting"] == 20.0 and s["scenes_without_test_cases"] == ["B"]
    text = format_summary(rows)
    assert f"{NO_CASES}" in text.splitlines()[2] and "without test cases" in text and "B" in text.splitlines()[-1]


def test_a_first_scene_without_cases_has_no_drop() -> None:
    rows = [_row(1, "A", "A", None), _row(2, "B", "A", None), _row(2, "B", "B", 60.0)]
    s = summarise(rows)
    assert s["stages"][0]["sr_seen"] is None and s["drop"] is None
    assert f"Drop = SR(1~A) - SR(1~B) = {NO_CASES}" in format_summary(rows)


def _one_split_project(root: Path, train_ratio: float) -> Path:
    write_mcap(root / "data" / "run.mcap", make_scene(phases=(("move", 30.0),), width=160, height=120))
    (root / "hyperdcm.toml").write_text(
        '[project]\nname = "t"\n[store]\npath = "artifacts"\n[scenes.A]\nrecordings = ["data/run.mcap"]\n'
        f"[stages.decode]\nsplit_train_ratio = {train_ratio}\n"
    )
    run_cli(["run", "decode", "--scene", "A"], root, check=True)
    return root


def test_train_on_a_scene_without_train_trajectories_says_so(tmp_path: Path) -> None:
    proc = run_cli(["train", "--method", "none", "--scenes", "A", "--epochs-per-scene", "1"], _one_split_project(tmp_path, 0.0))
    assert proc.returncode == 1, (proc.stdout, proc.stderr)
    assert "no trajectory is in the train split" in proc.stderr and "shorter than" not in proc.stderr


def test_train_on_a_scene_without_test_cases_prints_na_stores_null_and_the_report_marks_it(tmp_path: Path) -> None:
    _one_split_project(tmp_path, 1.0)  # every trajectory to train: no test case exists
    proc = run_cli(["train", "--method", "none", "--scenes", "A", "--epochs-per-scene", "1"], tmp_path, check=True)
    assert NO_CASES in proc.stdout and "0 test cases" in proc.stdout
    assert "SR(seen) 0.0" not in proc.stdout and " 0.0 " not in proc.stdout.split("stage")[-1].splitlines()[1]
    run = next((tmp_path / "artifacts" / "runs").iterdir())
    table = pq.read_table(run / "results.parquet").to_pylist()
    assert [r["sr"] for r in table] == [None] and table[0]["n_cases"] == 0
    assert json.loads((run / "results.json").read_text())["rows"][0]["sr"] is None
    report = tmp_path / "report"
    run_cli(["report", str(run), "--out", str(report)], tmp_path, check=True)
    md = (report / "REPORT.md").read_text()
    assert "n/a (0 test cases): scene A" in md
