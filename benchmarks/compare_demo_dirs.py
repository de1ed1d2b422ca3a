"""Do two demo directories hold the same study? Recordings, store keys, run results, report tables.

Made for the reproducibility check across library releases: run
``hyperdcm-pipe demo --quick`` in two fresh directories, each with a venv that
differs only in (say) the opencv and mcap versions, then

    .venv/bin/python benchmarks/compare_demo_dirs.py DIR_A DIR_B

It prints, and exits 1 on any difference: the sha256 of every recording, the
entry keys of every stage in the store, every run's ``results.parquet`` (all
columns but wall-clock timings) and the report's table lines (but provenance
rows, which hold times and paths).
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import pyarrow.parquet as pq

TIMING_COLUMNS = {"stage_seconds", "hook_seconds", "eval_seconds"}
#: report rows that differ by design: wall times, dates, the directory
PROVENANCE_MARKERS = ("| seconds |", "| generated |", "| report generation |", "/artifacts/runs/")


def recordings(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((root / "data").rglob("*.mcap"))}


def store_keys(root: Path) -> dict[str, set[str]]:
    keys: dict[str, set[str]] = {}
    for manifest in (root / "artifacts").glob("*/??/*/manifest.json"):
        keys.setdefault(manifest.parts[-4], set()).add(manifest.parts[-2])
    return keys


def run_results(root: Path) -> dict[str, list[dict[str, object]]]:
    out = {}
    for path in sorted((root / "artifacts" / "runs").glob("*/results.parquet")):
        out[path.parent.name] = [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in pq.read_table(path).to_pylist()]
    return out


def report_tables(root: Path) -> list[str]:
    lines: list[str] = []
    for report in sorted(root.glob("report*/REPORT.md")):
        lines += [l for l in report.read_text().splitlines() if l.startswith("|") and not any(m in l for m in PROVENANCE_MARKERS)]
    return lines


def main(a: Path, b: Path) -> int:
    same = True

    def check(what: str, x: object, y: object, size: int) -> None:
        nonlocal same
        same &= x == y
        print(f"{what}: {size} {'identical' if x == y else 'DIFFER'}")

    ra, rb = recordings(a), recordings(b)
    check("recordings (sha256)", ra, rb, len(ra))
    ka, kb = store_keys(a), store_keys(b)
    for stage in sorted(set(ka) | set(kb)):
        check(f"store entries of {stage}", ka.get(stage), kb.get(stage), len(ka.get(stage, ())))
    ua, ub = run_results(a), run_results(b)
    check("runs' results (every column but timings)", ua, ub, len(ua))
    for run in sorted(set(ua) | set(ub)):
        if ua.get(run) != ub.get(run):
            print(f"  differs: {run}")
    ta, tb = report_tables(a), report_tables(b)
    check("report table lines (but provenance)", ta, tb, len(ta))
    return 0 if same else 1


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
