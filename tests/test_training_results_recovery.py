"""A run whose result files were damaged or lost: refused in one line, then rebuilt from the stage checkpoints.

results.parquet and predictions.parquet are derived from the stage checkpoints
(the evaluation is seeded), so a rerun of `train` evaluates a finished stage
that lacks rows again and gets the rows it had; a lost latest.pt resumes from
the last stage checkpoint instead of training every stage again.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from tests.conftest import TINY_POLICY, decoded_project, run_cli

SCENES = ("A", "B")
#: columns that are wall-clock times: the only ones allowed to differ after an evaluation is repeated
TIMES = {"eval_seconds"}


def train_args(*extra: str) -> list[str]:
    args = ["train", "--method", "none", "--scenes", ",".join(SCENES), "--epochs-per-scene", "1", "--set", "train.eval_cases=6"]
    for s in TINY_POLICY:
        args += ["--set", s]
    return [*args, *extra]


def rows_without_times(path: Path) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in TIMES} for r in pq.read_table(path).to_pylist()]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(project, its finished run, a pristine copy of that run)."""
    root = decoded_project(tmp_path_factory.mktemp("recovery"), SCENES, first_move_s=30.0, last_move_s=25.0)
    run_cli(train_args(), root, check=True)
    run = next((root / "artifacts" / "runs").iterdir())
    table = pq.read_table(run / "results.parquet").to_pylist()
    assert {r["stage"] for r in table} == {1, 2} and all(r["n_cases"] > 0 for r in table)  # the fixture tests what it should
    pristine = root / "pristine"
    shutil.copytree(run, pristine)
    return root, run, pristine


@pytest.fixture
def run(trained: tuple[Path, Path, Path]) -> Path:
    """The finished run, restored before each test."""
    _, path, pristine = trained
    shutil.rmtree(path)
    shutil.copytree(pristine, path)
    return path


def test_a_damaged_results_table_is_one_line_for_train_and_report(trained: tuple[Path, Path, Path], run: Path) -> None:
    project = trained[0]
    good = (run / "results.parquet").read_bytes()
    (run / "results.parquet").write_bytes(good[: len(good) // 2])
    proc = run_cli(train_args(), project)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 4 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"error: {run / 'results.parquet'}: unreadable") and "move results.parquet" in lines[0]
    report = run_cli(["report", str(run), "--out", str(project / "report")], project)
    assert report.returncode != 0 and "Traceback" not in report.stderr
    assert "move results.parquet, results.json and predictions.parquet out of the run directory" in report.stderr


def test_lost_results_are_evaluated_again_from_the_stage_checkpoints(trained: tuple[Path, Path, Path], run: Path) -> None:
    project, _, pristine = trained
    for name in ("results.parquet", "results.json", "predictions.parquet"):
        (run / name).unlink()
    proc = run_cli(train_args(), project, check=True)
    assert "stage 1 (A) had no results rows: evaluated again from stage-01-A.pt" in proc.stdout
    assert "epoch" not in proc.stdout  # nothing was trained again
    assert "Drop = SR(1~A) - SR(1~B)" in proc.stdout
    assert rows_without_times(run / "results.parquet") == rows_without_times(pristine / "results.parquet")
    assert pq.read_table(run / "predictions.parquet").equals(pq.read_table(pristine / "predictions.parquet"))


def test_lost_results_without_their_stage_checkpoint_are_an_error(trained: tuple[Path, Path, Path], run: Path) -> None:
    (run / "results.parquet").unlink()
    (run / "checkpoints" / "stage-01-A.pt").unlink()
    proc = run_cli(train_args(), trained[0])
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "lacks the rows of stage 1 (A)" in proc.stderr and "stage-01-A.pt is gone" in proc.stderr
    assert not (run / "results.parquet").exists()  # nothing was reported as if stage 1 had no rows


def test_a_lost_latest_checkpoint_resumes_from_the_last_stage_checkpoint(trained: tuple[Path, Path, Path], run: Path) -> None:
    project, _, pristine = trained
    (run / "checkpoints" / "latest.pt").unlink()
    (run / "results.parquet").unlink()  # stage 2's rows are then evaluated from stage-02-B.pt, stage 1's before it
    proc = run_cli(train_args(), project, check=True)
    assert "from stage-02-B.pt: stage 2 (B) finished" in proc.stdout and "epoch" not in proc.stdout
    assert rows_without_times(run / "results.parquet") == rows_without_times(pristine / "results.parquet")


def test_a_waypoint_spacing_for_an_undeclared_scene_is_refused(trained: tuple[Path, Path, Path]) -> None:
    proc = run_cli(train_args("--set", "train.waypoint_spacing={a=0.1}"), trained[0])
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "train.waypoint_spacing names scene(s) a" in proc.stderr and "declared: A, B" in proc.stderr


def test_train_waits_while_another_process_trains_the_run(trained: tuple[Path, Path, Path], run: Path) -> None:
    """A study's job or another `train` holds the run's training lock: a second `train` waits, says so, then goes on."""
    import subprocess
    import time

    from tests.conftest import CLI, cli_env
    from training.run_dir import RunDir

    project = trained[0]
    (run / "results.parquet").unlink()  # not complete: this train must take the lock (stage rows to evaluate again)
    lock = RunDir(run).training_lock("flock")
    with lock:
        proc = subprocess.Popen([*CLI, *train_args()], cwd=project, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stderr is not None
        said = ""
        while "waiting for it" not in said:  # until train reaches the lock (its imports take seconds)
            line = proc.stderr.readline()
            assert line, f"train ended without waiting: {said}"
            said += line
        assert "another process is training it" in said
        time.sleep(1)
        assert proc.poll() is None and not (run / "results.parquet").exists(), "train went on while the lock was held"
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, said + err
    assert rows_without_times(run / "results.parquet") == rows_without_times(trained[2] / "results.parquet")


def test_a_results_json_a_stage_behind_its_parquet_is_rewritten_by_the_next_train(trained: tuple[Path, Path, Path], run: Path) -> None:
    """Killed between its two writes (an earlier version committed the parquet first), a finished run's JSON
    lacked the last stage for good: `train` answered "complete" from the parquet and never rewrote it."""
    import json

    project = trained[0]
    body = json.loads((run / "results.json").read_text())
    full_rows = body["rows"]
    behind = [r for r in full_rows if r["stage"] == 1]
    (run / "results.json").write_text(json.dumps({"rows": behind, "summary": {}}))
    proc = run_cli(train_args(), project, check=True)
    assert "is complete" in proc.stdout and "rewritten from them" in proc.stderr, proc.stderr
    again = json.loads((run / "results.json").read_text())
    assert again == body  # rows and summary as the run wrote them
    quiet = run_cli(train_args(), project, check=True)
    assert "rewritten" not in quiet.stderr


def test_the_results_parquet_is_written_last(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A kill between the two writes must leave the stage undone (the parquet says which are), not a complete run."""
    import training.results as results_mod
    from training.results import ResultsTable

    table = ResultsTable(tmp_path / "results.parquet", tmp_path / "results.json")
    row = {"run_id": "r", "method": "none", "seed": 0, "stage": 1, "stage_scene": "A", "eval_scene": "A", "sr": 50.0, "n_cases": 4,
           "gc_waypoint_cos": 0.9, "gc_action_mse": 1.0, "train_loss": 0.1, "stage_seconds": 1.0, "stage_steps": 10, "eval_seconds": 0.1}
    written: list[str] = []
    real = results_mod.write_atomic

    def dies_before_the_parquet(path: Path, write: Any) -> None:
        written.append(path.name)
        if path.suffix == ".parquet":
            raise KeyboardInterrupt  # the kill
        real(path, write)

    monkeypatch.setattr(results_mod, "write_atomic", dies_before_the_parquet)
    with pytest.raises(KeyboardInterrupt):
        table.add_stage([row])
    assert written == ["results.json", "results.parquet"] and not (tmp_path / "results.parquet").exists()
    assert ResultsTable(tmp_path / "results.parquet", tmp_path / "results.json").stages_done() == set()


def test_a_run_keeps_which_kind_of_machine_trained_each_stage_and_the_report_says_when_kinds_differ(
    trained: tuple[Path, Path, Path], run: Path
) -> None:
    """One seed gives the same bits only on one kind of CPU with one torch build: a report that compares runs
    from two kinds must say so, since the pairing by seed then holds only in part."""
    import json

    import torch

    from training.machine import MACHINE_FILE, cpu_model, machine_kind, read_machines

    project = trained[0]
    stages = read_machines(run)
    here = {"cpu": cpu_model(), "torch": torch.__version__, "torch_cpu_capability": str(torch.backends.cpu.get_cpu_capability()), "device": "cpu"}
    assert stages == {1: [here], 2: [here]}  # both stages, trained and evaluated by this machine

    # a second run of another seed, "trained elsewhere": its record names another instruction set
    run_cli(train_args("--seed", "1"), project, check=True)
    other = next(p for p in (project / "artifacts" / "runs").iterdir() if p != run)
    elsewhere = {**here, "torch_cpu_capability": "AVX2" if here["torch_cpu_capability"] != "AVX2" else "DEFAULT"}
    (other / MACHINE_FILE).write_text(json.dumps({"stages": {"1": [elsewhere], "2": [elsewhere]}}))
    run_cli(["report", str(run), str(other), "--out", str(project / "mixed")], project, check=True)
    md = (project / "mixed" / "REPORT.md").read_text()
    assert "Caution: the runs in these tables were trained on more than one kind of machine" in md
    assert f"{machine_kind(here)} (1 run)" in md and f"{machine_kind(elsewhere)} (1 run)" in md
    assert f"M1: {machine_kind(here)}; M2: {machine_kind(elsewhere)}" in md

    # one kind: no caution; a run without a record beside a recorded one: the caution names it
    (other / MACHINE_FILE).write_text(json.dumps({"stages": {"1": [here], "2": [here]}}))
    run_cli(["report", str(run), str(other), "--out", str(project / "one")], project, check=True)
    assert "more than one kind of machine" not in (project / "one" / "REPORT.md").read_text()
    (other / MACHINE_FILE).unlink()
    run_cli(["report", str(run), str(other), "--out", str(project / "unrecorded")], project, check=True)
    assert "not recorded (1 run, trained before runs kept `machine.json`)" in (project / "unrecorded" / "REPORT.md").read_text()


@pytest.mark.parametrize(
    ("cpuinfo", "model"),
    [
        ("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC  7B13 64-Core Processor\n", "AMD EPYC 7B13 64-Core Processor"),
        # ARM Linux names no model: two ARM CPUs differ in their implementer and part numbers (0xd0c: Neoverse N1)
        ("processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd\nCPU implementer\t: 0x41\nCPU architecture: 8\n"
         "CPU variant\t: 0x3\nCPU part\t: 0xd0c\nCPU revision\t: 1\n\nprocessor\t: 1\nCPU implementer\t: 0x41\nCPU part\t: 0xd0c\n",
         "ARM CPU implementer 0x41, part 0xd0c"),
    ],
)
def test_the_cpu_model_tells_arm_cpus_apart(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, cpuinfo: str, model: str) -> None:
    """platform.processor() says "aarch64" for every ARM CPU, which made all of them one kind of machine."""
    import training.machine as machine

    (tmp_path / "cpuinfo").write_text(cpuinfo)
    monkeypatch.setattr(machine, "CPU_INFO", tmp_path / "cpuinfo")
    assert machine.cpu_model() == model
