"""Planning and running: HIT/MISS with reasons, no repeated work, kills, races."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

from tests.conftest import CLI, cli_env, run_cli


def _calls(log: Path) -> list[str]:
    return log.read_text().splitlines() if log.exists() else []


def test_second_run_does_no_stage_work(toy_runner, tmp_path: Path, monkeypatch) -> None:
    log = tmp_path / "calls.log"
    monkeypatch.setenv("TOY_CALLS_LOG", str(log))
    first = toy_runner().run(toy_runner().plan("toy"))
    assert len(first.computed) == 9 and len(_calls(log)) == 9
    runner = toy_runner()
    plan = runner.plan("toy")
    assert all(n.status == "HIT" for n in plan.nodes)
    second = runner.run(plan)
    assert second.computed == [] and len(second.hits) == 9
    assert len(_calls(log)) == 9, "a cached run called a stage function"


def test_results_are_correct_and_per_recording(toy_runner) -> None:
    runner = toy_runner()
    runner.run(runner.plan("toy", ["B"]))
    totals = {n.unit.recording: n.entry.read().to_pylist()[0] for n in runner.plan("toy", ["B"]).nodes if n.stage == "total"}
    # offset 1 from the project config: sum((i+1)^2) over 0..6, and over 0,-1..-8
    assert totals["data/b1.txt"] == {"rows": 7, "total": sum((i + 1) ** 2 for i in range(7))}
    assert totals["data/b2.txt"] == {"rows": 9, "total": sum((1 - i) ** 2 for i in range(9))}


def test_miss_reasons_name_what_changed(toy_runner) -> None:
    runner = toy_runner()
    fresh = runner.plan("toy", ["A"])  # a fresh store: nothing changed, everything is new
    assert {n.reason for n in fresh.nodes} == {"not built yet"}
    runner.run(runner.plan("toy", ["A"]))
    plan = toy_runner(("squares.offset=5",)).plan("toy", ["A"])
    by_stage = {n.stage: n for n in plan.nodes}
    assert by_stage["numbers"].status == "HIT"
    assert by_stage["squares"].status == "MISS" and "new config (offset: 1 -> 5)" in by_stage["squares"].reason
    assert by_stage["total"].status == "MISS" and "new input (squares)" in by_stage["total"].reason


def test_miss_reasons_count_a_settings_table_that_appears_instead_of_printing_it() -> None:
    from pipeline.runner import _diff

    old = {"backend": "offline", "offline": {"seed": 0}}
    new = {"backend": "transformers", "transformers": {f"k{i}": "x" * 40 for i in range(12)}, "prompt": "p" * 300}
    changes = _diff(old, new)
    assert "backend: 'offline' -> 'transformers'" in changes
    assert "offline: {1 settings} -> '<unset>'" in changes and "transformers: '<unset>' -> {12 settings}" in changes
    assert all(len(c) < 150 for c in changes), changes  # one row of `run --dry-run`, not a page


def test_adding_a_recording_builds_only_that_recording(toy_project: Path, toy_runner, tmp_path, monkeypatch) -> None:
    log = tmp_path / "calls.log"
    monkeypatch.setenv("TOY_CALLS_LOG", str(log))
    toy_runner().run(toy_runner().plan("toy", ["B"]))
    (toy_project / "data" / "b3.txt").write_text("1 2 3")
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text().replace('"data/b2.txt"]', '"data/b2.txt", "data/b3.txt"]'))
    before = len(_calls(log))
    summary = toy_runner().run(toy_runner().plan("toy", ["B"]))
    assert [n.unit.recording for n in summary.computed] == ["data/b3.txt"] * 3
    assert len(_calls(log)) - before == 3


def test_sigkill_mid_write_leaves_no_entry_and_rerun_completes(toy_project: Path, tmp_path: Path) -> None:
    marker = tmp_path / "halfway"
    slow = ["--set", "numbers.batch_rows=10", "--set", "numbers.sleep_per_batch_s=0.15"]
    proc = subprocess.Popen(
        [*CLI, "run", "numbers", "--scene", "A", *slow],
        cwd=toy_project,
        env=cli_env(TOY_MARKER=str(marker)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 60
    while not marker.exists():
        assert proc.poll() is None, "writer finished before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    store = toy_project / "artifacts"
    assert not list((store / "numbers").rglob("manifest.json")) if (store / "numbers").exists() else True
    leftovers = list((store / ".staging").iterdir())
    assert leftovers, "the killed writer should have left a staging dir"
    dry = run_cli(["run", "numbers", "--scene", "A", "--dry-run", *slow], toy_project, check=True)
    assert "MISS" in dry.stdout and "HIT" not in dry.stdout.replace("0 HIT", "")
    run_cli(["run", "numbers", "--scene", "A", *slow], toy_project, check=True)
    assert len(list((store / "numbers").rglob("manifest.json"))) == 1
    assert list((store / ".staging").iterdir()) == []
    dry = run_cli(["run", "numbers", "--scene", "A", "--dry-run", *slow], toy_project, check=True)
    assert "1 HIT, 0 MISS" in dry.stdout


def test_two_processes_build_an_entry_once(toy_project: Path, tmp_path: Path) -> None:
    log = tmp_path / "calls.log"
    slow = ["--set", "numbers.batch_rows=10", "--set", "numbers.sleep_per_batch_s=0.1"]
    env = cli_env(TOY_CALLS_LOG=str(log))
    procs = [
        subprocess.Popen(
            [*CLI, "run", "toy", "--scene", "A", *slow], cwd=toy_project, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    stages = [line.split()[0] for line in _calls(log)]
    assert sorted(stages) == ["numbers", "squares", "total"], "each entry must be computed exactly once"
    summaries = " ".join(o[0] for o in outs)
    # which process builds which entry depends on scheduling; together they build each once, and one waits
    built = [int(n) for n in re.findall(r"(\d+) built", summaries)]
    assert sum(built) == 3 and "reused from another process" in summaries, summaries
    entries = list((toy_project / "artifacts").rglob("manifest.json"))
    assert len(entries) == 3
    verify = run_cli(["cache", "verify"], toy_project, check=True)
    assert "3 ok, 0 damaged" in verify.stdout


def test_interrupted_sharded_stage_resumes_with_only_missing_shards(toy_project: Path, tmp_path: Path) -> None:
    log = tmp_path / "calls.log"
    crashed = run_cli(["run", "chunked", "--scene", "A"], toy_project, TOY_CALLS_LOG=str(log), TOY_CRASH_AFTER="4")
    assert crashed.returncode == 9
    assert [line for line in _calls(log) if line.startswith("chunked-shard")] == [f"chunked-shard {i}" for i in range(4)]
    run_cli(["run", "chunked", "--scene", "A"], toy_project, check=True, TOY_CALLS_LOG=str(log))
    shards = [line for line in _calls(log) if line.startswith("chunked-shard")]
    assert shards == [f"chunked-shard {i}" for i in range(10)], "finished shards were recomputed"
    show = run_cli(["cache", "ls", "--format", "json", "--stage", "chunked"], toy_project, check=True).stdout
    import json

    entry = json.loads(show)["entries"][0]
    assert entry["rows"] == 100
    assert not (toy_project / "artifacts" / ".partial").exists() or not any((toy_project / "artifacts" / ".partial").iterdir())
