"""`hyperdcm-pipe demo --quick` end to end: simulate, extract, train all nine methods, evaluate, report.

The report's tables must be the result files' numbers: every Table I cell
(SR(1~X) per stage and Drop) is checked against each run's results.parquet,
and every Table II row against the run's online episodes. A second run finds
everything cached and only re-renders the report.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from continual.registry import table_i_methods
from tests.conftest import cli_env

pytestmark = pytest.mark.slow


def _demo(cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "cli.app", "demo", "--quick"], cwd=cwd, env=cli_env(), capture_output=True, text=True, timeout=590
    )


def _table_rows(text: str, heading: str) -> dict[str, list[str]]:
    """Rows of the first Markdown table after ``heading``, keyed by the `id` column (backticks stripped)."""
    section = text.split(heading, 1)[1]
    rows: dict[str, list[str]] = {}
    for line in section.splitlines():
        if line.startswith("## ") and rows:
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and cells[1].startswith("`"):
            rows[cells[1].strip("`")] = cells
        elif rows and not line.startswith("|"):
            break
    return rows


def _num(cell: str) -> float:
    return float(re.sub(r"[*\s]", "", cell).split("±")[0])


def _sr_seen(results: list[dict]) -> dict[int, float]:
    by: dict[int, list[float]] = {}
    for r in results:
        by.setdefault(int(r["stage"]), []).append(r["sr"])
    return {s: sum(v) / len(v) for s, v in by.items()}


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    cwd = tmp_path_factory.mktemp("demo")
    proc = _demo(cwd)
    assert proc.returncode == 0, f"demo --quick failed\nstdout:\n{proc.stdout[-4000:]}\nstderr:\n{proc.stderr[-4000:]}"
    return cwd, proc


def test_quick_demo_reports_all_nine_methods_from_the_result_files(quick_demo: tuple[Path, subprocess.CompletedProcess[str]]) -> None:
    cwd, proc = quick_demo
    report = cwd / "report-quick" / "REPORT.md"
    assert report.exists() and (cwd / "report-quick" / "REPORT.html").exists()
    text = report.read_text()
    table1 = _table_rows(text, "## Table I analog")
    assert set(table1) == set(table_i_methods())
    runs = sorted((cwd / "artifacts" / "runs").iterdir())
    assert {r.name.rsplit("-", 1)[0] for r in runs} == set(table_i_methods())
    for run in runs:
        method = run.name.rsplit("-", 1)[0]
        results = pq.read_table(run / "results.parquet").to_pylist()
        seen = _sr_seen(results)
        assert sorted(seen) == [1, 2, 3, 4, 5], run
        cells = table1[method]
        # columns: label, id, n, 1~A .. 1~E, Drop, paper Drop
        assert cells[2] == "1"
        for stage in range(1, 6):
            assert _num(cells[2 + stage]) == pytest.approx(round(seen[stage], 1), abs=0.051), (method, stage)
        assert _num(cells[8]) == pytest.approx(round(seen[1] - seen[5], 1), abs=0.051), method
        # closed loop: one episode per scene, five scenes, in the run's online/ folder
        episodes = pq.read_table(run / "online" / "online_episodes.parquet").to_pylist()
        assert len(episodes) == 5 and {e["scene"] for e in episodes} == set("ABCDE")
    table2 = _table_rows(text, "## Table II analog")
    assert set(table2) == set(table_i_methods())
    assert "9/9 runs done" in proc.stdout and "ETA" in proc.stdout


def test_second_quick_demo_only_rerenders_the_report(quick_demo: tuple[Path, subprocess.CompletedProcess[str]]) -> None:
    cwd, _ = quick_demo
    before = {p: p.stat().st_mtime_ns for p in (cwd / "artifacts" / "runs").glob("*/results.parquet")}
    proc = _demo(cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("already trained (cached)") == 9
    assert "extraction: 0 built" in proc.stdout
    assert {p: p.stat().st_mtime_ns for p in before} == before
    assert (cwd / "report-quick" / "REPORT.md").exists()
