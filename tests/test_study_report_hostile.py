"""The report and the study given hostile inputs: an --out or --data that cannot be written, damaged or foreign
run files, a run that lost its run.json, runs of two trainer versions or two sets of recordings, closed-loop
results of two protocols, a rerun interrupted while drawing, two studies writing one job's log. Each must fail
in one line naming the file and the fix (or keep the data), never end in a traceback or in a table that mixes,
ranks or pairs what cannot be compared.

Runs are written by :func:`tests.test_report_stats.write_run`: nothing trains.
"""

from __future__ import annotations

import json
import multiprocessing
import shutil
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from reporting.collect import load_study
from reporting.errors import ReportError
from tests.conftest import run_cli
from tests.test_report_stats import write_run


@pytest.fixture()
def runs(tmp_path: Path) -> Path:
    root = tmp_path / "runs"
    for m in ("joint", "hyp", "euc"):
        for s in (0, 1):
            write_run(root, m, s)
    return root


def _one(runs: Path, method: str) -> Path:
    return sorted(runs.glob(f"{method}-*"))[0]


def _one_line_error(proc: Any, code: int) -> str:
    assert proc.returncode == code, proc.stderr  # not 70, the CLI's "unexpected error" (a traceback on file)
    assert "Traceback" not in proc.stderr and "unexpected" not in proc.stderr, proc.stderr
    return proc.stderr


@pytest.mark.parametrize("where", ["a_file", "a_file/below"])
def test_report_out_that_is_or_lies_under_a_file_is_refused_in_one_line(runs: Path, tmp_path: Path, where: str) -> None:
    (tmp_path / "a_file").write_text("mine\n")
    proc = run_cli(["report", str(runs), "--out", str(tmp_path / where), "--no-store"], tmp_path)
    err = _one_line_error(proc, 1)  # a ReportError
    assert f"--out {tmp_path / where}" in err and "file" in err
    assert (tmp_path / "a_file").read_text() == "mine\n"


def test_study_checks_its_report_folder_before_simulating(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import study.runner as runner
    from tests.test_study_runner import _Session, _frontend, _study

    plan, _, _ = _study(tmp_path, monkeypatch, ("ok",), 1)
    simulated: list[bool] = []
    monkeypatch.setattr(runner, "simulate", lambda plan, frontend: simulated.append(True) or 0.0)
    (tmp_path / "report-file").write_text("")
    with pytest.raises(ReportError, match="is a file"):
        runner.run_study(_Session(tmp_path / "hyperdcm.toml"), plan, tmp_path / "report-file", _frontend([]), workers=1)
    assert not simulated


@pytest.mark.parametrize("body", ["[1, 2]", '{"run_id": "x", "spec": [1]}', '{"spec": {"method": "hyp", "scenes": "not json"'])
def test_a_run_json_that_is_no_spec_is_a_report_error(runs: Path, body: str) -> None:
    (_one(runs, "hyp") / "run.json").write_text(body)
    with pytest.raises(Exception) as info:
        load_study([runs])
    from pipeline.errors import HyperdcmError

    assert isinstance(info.value, HyperdcmError) and "run.json" in str(info.value)


@pytest.mark.parametrize(("column", "value"), [("sr", "66.0"), ("stage", None), ("stage", 1.5), ("eval_scene", None)])
def test_a_results_column_that_holds_no_numbers_is_named(runs: Path, column: str, value: Any) -> None:
    path = _one(runs, "euc") / "results.parquet"
    table = pq.read_table(path)
    i = table.schema.get_field_index(column)
    kind = pa.string() if isinstance(value, str) or value is None else pa.float64()
    table = table.set_column(i, column, pa.array([value] * table.num_rows, kind))
    pq.write_table(table, path)
    with pytest.raises(ReportError, match=rf"results\.parquet: row 0 has {column} = "):
        load_study([runs])


def _as_older_trainer(run: Path, version: str | None) -> None:
    body = json.loads((run / "run.json").read_text())
    if version is None:
        body["spec"].pop("trainer_version")
    else:
        body["spec"]["trainer_version"] = version
    (run / "run.json").write_text(json.dumps(body))


@pytest.mark.parametrize("version", ["1", None])
def test_runs_of_two_trainer_versions_never_share_a_table(runs: Path, version: str | None) -> None:
    # an older euc seed beside current ones: before, it was averaged into euc's row and paired with hyp's seed
    old = _one(runs, "euc")
    _as_older_trainer(old, version)
    with pytest.raises(ReportError, match="different trainer versions") as info:
        load_study([runs])
    assert old.name in str(info.value)
    study = load_study([p for p in sorted(runs.iterdir()) if p != old])  # one version: reported as before
    assert sorted(g.method for g in study.groups) == ["euc", "hyp", "joint"]


def _failing_run_job(*args: Any, **kw: Any) -> Any:
    raise ValueError("second attempt failed")


def _job_process_as_a_worker(*args: Any) -> None:
    """``job_process`` with stdout and stderr on file descriptors 1 and 2, as in a spawned worker (pytest's
    capture replaces them in the forked child)."""
    import os
    import sys

    import study.jobs as jobs

    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    jobs.job_process(*args)


def test_a_job_appends_to_its_log_so_a_second_study_never_wipes_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    import study.jobs as jobs
    from study.plan import OnlineProtocol, TrainJob

    log = tmp_path / "hyp-seed0.log"
    log.write_text("study job hyp/seed0 (pid 1)\nepoch 7 of the job that still trains\n")
    monkeypatch.setattr(jobs, "run_job", _failing_run_job)
    job = TrainJob("hyp", 0, ("A",), "cpu", 1, (), OnlineProtocol(episodes_per_scene=0))
    ctx = multiprocessing.get_context("fork")  # the patched run_job travels with the fork
    queue = ctx.Queue()
    proc = ctx.Process(target=_job_process_as_a_worker, args=(job, None, queue, str(log), os.getpid()))
    proc.start()
    proc.join(timeout=60)
    assert queue.get(timeout=10) == ("error", "hyp/seed0", "ValueError: second attempt failed")
    text = log.read_text()
    assert "epoch 7 of the job that still trains" in text and "ValueError: second attempt failed" in text


def test_an_interrupted_rerun_leaves_the_earlier_report_and_its_figures_as_they_were(runs: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from reporting import figures, write_report

    pytest.importorskip("matplotlib")
    out = tmp_path / "report"
    write_report([runs], out, figure_formats=("png",))
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert (out / "figures" / "forgetting.png").is_file()
    write_run(runs, "none", 0)  # the rerun has another method, so every figure differs
    save = figures.save
    calls: list[int] = []

    def save_then_interrupt(*args: Any, **kw: Any) -> Any:
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return save(*args, **kw)

    monkeypatch.setattr(figures, "save", save_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        write_report([runs], out, figure_formats=("png",))
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # nothing half-new: the old REPORT.md still shows its own figures, no staging is left
    monkeypatch.setattr(figures, "save", save)
    import socket

    killed = out / f".figures.partial-{socket.gethostname()}-999999999-0badf00d"  # what a kill -9 leaves: no such pid
    (killed / "figures").mkdir(parents=True)
    write_report([runs], out, figure_formats=("png",))
    assert not killed.exists()
    assert (out / "figures" / "forgetting.png").read_bytes() != before[Path("figures/forgetting.png")]
    assert "`none`" in (out / "REPORT.md").read_text()


def test_study_data_that_is_a_file_names_the_data_option(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("")
    proc = run_cli(["study", "--quick", "--data", "afile/below"], tmp_path)
    err = _one_line_error(proc, 2)  # a ConfigError: the option is wrong
    assert "--data afile/below: afile is a file" in err and "simulating" not in proc.stdout


def _write_online(run: Path, successes: int, config: dict[str, Any] | None, **changes: Any) -> Path:
    """Ten closed-loop episodes of ``run``, ``successes`` of them reached; ``changes``: columns to overwrite."""
    from evaluation.online import OnlineResults

    rows = [
        {
            "method": run.name, "scene": "ABC"[e % 3], "episode": e, "success": e < successes, "spl": 0.5, "path_length": 10.0,
            "shortest_path": 8.0, "collisions": 0, "steps": 40, "max_steps": 100, "final_distance": 1.0, "start_distance": 8.0,
            "subgoals": 3, "subgoals_reached": 3,
        }
        for e in range(10)
    ]  # fmt: skip
    OnlineResults(rows=rows, config=config or {"engine": {}}).write(run / "online")
    path = run / "online" / "online_episodes.parquet"
    if changes:
        table = pq.read_table(path)
        for column, value in changes.items():
            i = table.schema.get_field_index(column)
            table = table.set_column(i, column, pa.array([value] * table.num_rows, table.schema.field(i).type))
        pq.write_table(table, path)
    return path


@pytest.mark.parametrize(("changes", "named"), [({"success": None}, "success = None"), ({"path_length": float("nan")}, "path_length = nan")])
def test_a_damaged_online_episode_is_named_never_counted(runs: Path, changes: dict[str, Any], named: str) -> None:
    # a null success counted as a failure, a NaN path made SPL NaN: both looked measured
    path = _write_online(_one(runs, "hyp"), 6, None, **changes)
    with pytest.raises(ReportError, match="episode row 0 has " + named.replace("(", r"\(")) as info:
        load_study([runs])
    assert str(path) in str(info.value) and "eval online" in str(info.value)


def test_closed_loop_rows_of_two_protocols_get_no_bold_and_no_decision(tmp_path: Path) -> None:
    from reporting import write_report

    root = tmp_path / "runs"
    engine = {"success_radius_m": 0.5, "subgoal_radius_m": 0.5}
    for s in range(6):
        write_run(root, "joint", s)
        for method, reached in (("hyp", 9), ("euc", 2)):
            run = write_run(root, method, s)
            # seed 5 of hyp was evaluated with a goal twice as wide: its SR is not the same measure
            radius = {"success_radius_m": 1.0} if (method, s) == ("hyp", 5) else {}
            _write_online(run, reached, {"engine": {**engine, **radius}, "episodes": {}})
    md = write_report([root], tmp_path / "report", figure_formats=("png",)).read_text()
    section = md[md.index("## Table II analog") : md.index("## Figures")]
    assert "different protocols" in section and "no column is bold" in section
    cells = [line for line in section.splitlines() if line.startswith("| HyperDCM") and "| 60 |" in line]
    assert len(cells) == 2 and not any("**" in line for line in cells)  # with one protocol, hyp's 90 % vs 20 % is bold
    paired = md[md.index("## Paired comparisons") : md.index("## Table II analog")]
    assert "closed-loop SR" not in paired


def test_runs_of_two_sets_of_recordings_never_share_a_table(runs: Path) -> None:
    # two study variants (hierarchical and flat worlds) in one store: same scene names, other frames entries
    flat = [p for p in sorted(runs.iterdir()) if p.name.startswith(("euc-", "joint-"))][:2]
    for run in flat:
        body = json.loads((run / "run.json").read_text())
        body["spec"]["inputs"] = {s: ["f" * 64] for s in body["spec"]["inputs"]}
        (run / "run.json").write_text(json.dumps(body))
    with pytest.raises(ReportError, match="different recordings") as info:
        load_study([runs])
    assert all(run.name in str(info.value) for run in flat)
    # an embedding method reads the frames entries and more: it shares them with the methods that read frames only
    body = json.loads((flat[0] / "run.json").read_text())
    body["spec"]["inputs"] = {s: ["0" * 64, "e" * 64] for s in body["spec"]["inputs"]}
    (flat[0] / "run.json").write_text(json.dumps(body))
    (flat[1] / "run.json").write_text(json.dumps({**body, "spec": {**json.loads((flat[1] / "run.json").read_text())["spec"], "inputs": {}}}))
    assert len(load_study([runs]).runs) == 6


def test_a_run_folder_that_lost_its_run_json_is_named_not_skipped(runs: Path) -> None:
    # before, <store>/runs was expanded to the folders with a run.json, and this seed vanished from every table
    lost = _one(runs, "hyp")
    (lost / "run.json").unlink()
    with pytest.raises(ReportError, match="no run.json") as info:
        load_study([runs])
    assert lost.name in str(info.value)
    (runs / "killed-before-its-spec" / "checkpoints").mkdir(parents=True)  # what a kill in the first second leaves
    lost.rename(runs.parent / lost.name)
    assert len(load_study([runs]).runs) == 5


@pytest.mark.parametrize(
    ("learned", "episodes", "named"),
    [
        ({"checkpoint": {"stage": 1}, "scenes": ["A", "B", "C"]}, {}, "the checkpoint after stage 1 of 3"),
        ({"checkpoint": {"stage": 3}, "scenes": ["A"]}, {}, "driven on scenes A while the run trained on A,B,C"),
        ({"checkpoint": {"stage": 3}, "scenes": ["A", "B", "C"]}, {"episodes_per_scene": 8}, "where its protocol draws 8 each"),
    ],
)
def test_a_quick_check_that_replaced_a_runs_closed_loop_is_listed_not_averaged(
    tmp_path: Path, learned: dict[str, Any], episodes: dict[str, Any], named: str
) -> None:
    """`eval online RUN --scenes A` (or --stage 1, --episodes 2) rewrites online/: the report must not read it as the run's."""
    from reporting import write_report

    root = tmp_path / "runs"
    engine = {"success_radius_m": 0.5, "subgoal_radius_m": 0.5}
    for s in range(6):
        write_run(root, "joint", s)
        for method in ("hyp", "euc"):
            run = write_run(root, method, s)
            ok = {"checkpoint": {"stage": 3}, "scenes": ["A", "B", "C"]}
            odd = (method, s) == ("hyp", 2)
            # 10 episodes over A, B, C (4, 3, 3): only the odd run's protocol says how many each scene should have
            _write_online(run, 9 if method == "hyp" else 2, {"engine": engine, "episodes": episodes if odd else {}, "learned": learned if odd else ok})
    study = load_study([root])
    (odd_run,) = [r for r in study.runs if r.method == "hyp" and r.seed == 2]
    assert odd_run.online is None and named in (odd_run.online_note or "") and "eval online" in odd_run.online_note
    assert all(r.online is not None for r in study.runs if r.method != "joint" and r is not odd_run)
    md = write_report([root], tmp_path / "report", figure_formats=("png",)).read_text()
    section = md[md.index("## Table II analog") : md.index("## Figures")]
    assert odd_run.run_id in section and named in section  # listed with why, among the runs without online results
    hyp_row = next(line for line in section.splitlines() if line.startswith("| HyperDCM-Hyp"))
    assert "| 5 |" in hyp_row, hyp_row  # the other five seeds: 90 % each, the odd one not among them


def test_a_closed_loop_that_drove_no_episode_of_one_scene_is_listed_not_averaged(tmp_path: Path) -> None:
    """Ten episodes, all in scene A, where the protocol draws ten a scene over A, B, C: every scene that has
    rows has the right count, and the run's SR covered one scene of three as if it were the run's."""
    root = tmp_path / "runs"
    learned = {"checkpoint": {"stage": 3}, "scenes": ["A", "B", "C"]}
    from evaluation.online import OnlineResults

    run = write_run(root, "hyp", 0)
    _write_online(run, 9, {"engine": {}})
    rows = [{**r, "scene": "A"} for r in pq.read_table(run / "online" / "online_episodes.parquet").to_pylist()]
    config = {"engine": {"success_radius_m": 0.5}, "episodes": {"episodes_per_scene": 10}, "learned": learned}
    OnlineResults(rows=rows, config=config).write(run / "online")  # as the engine writes them, digest included
    (record,) = load_study([root]).runs
    assert record.online is None and "A 10, B 0, C 0 episodes per scene" in (record.online_note or ""), record.online_note


def test_episodes_without_their_summary_are_an_interrupted_evaluation_not_a_result(runs: Path) -> None:
    """`OnlineResults.write` removes the summary, writes the rows, then the summary: rows alone may be the old ones."""
    run = _one(runs, "hyp")
    path = _write_online(run, 6, None)
    (path.parent / "online_summary.json").unlink()
    try:
        (record,) = [r for r in load_study([runs]).runs if r.path == run]
        assert record.online is None and "interrupted" in (record.online_note or "") and f"eval online {run}" in record.online_note
    finally:
        shutil.rmtree(path.parent)  # the runs are the module's: leave this one as it was


def test_a_results_table_without_a_column_the_summary_reads_is_named(tmp_path: Path) -> None:
    """gc_action_mse and train_loss are read by the summary: without them the report ended in a bare KeyError."""
    run = write_run(tmp_path / "runs", "hyp", 0)
    table = pq.read_table(run / "results.parquet")
    pq.write_table(table.drop_columns(["train_loss"]), run / "results.parquet")
    with pytest.raises(ReportError, match=r"results\.parquet: columns train_loss missing"):
        load_study([run])


@pytest.mark.parametrize("config", [{"engine": {}, "episodes": 5}, {"engine": {}, "learned": {"checkpoint": [1]}}, {"engine": 3}])
def test_a_damaged_summary_config_is_a_note_not_a_crash(runs: Path, config: dict[str, Any]) -> None:
    run = _one(runs, "euc")
    path = _write_online(run, 6, config)
    try:
        (record,) = [r for r in load_study([runs]).runs if r.path == run]
        assert record.online is None and "is not an object (damaged)" in (record.online_note or "")
    finally:
        shutil.rmtree(path.parent)


@pytest.mark.parametrize(
    "edit",
    [{"seed": 1e999}, {"seed": True}, {"scenes": "ABC"}, {"preset": 5}, {"policy": {"lr": float("nan")}}],
    ids=["seed-inf", "seed-bool", "scenes-str", "preset-int", "policy-nan"],
)
def test_a_hand_edited_run_spec_is_one_line_not_an_unexpected_error(tmp_path: Path, edit: dict[str, Any]) -> None:
    """run.json with "seed": 1e999 was an OverflowError, NaN in policy a ValueError from the keys, "preset": 5 a
    TypeError in the HTML, all exit 70; "scenes": "ABC" and "seed": true were read as if meant."""
    run = write_run(tmp_path / "runs", "hyp", 0)
    body = json.loads((run / "run.json").read_text())
    body["spec"].update(edit)
    (run / "run.json").write_text(json.dumps(body))  # json writes NaN and Infinity as Python reads them back
    proc = run_cli(["report", str(run), "--out", str(tmp_path / "rep"), "--no-store"], tmp_path)
    err = _one_line_error(proc, 1)
    assert f"{run / 'run.json'}: not a readable run spec" in err or f"{run / 'run.json'}: not a run spec" in err, err


@pytest.mark.parametrize("text", ["{not json", "[1, 2]", "[" * 5000 + "]" * 5000])
def test_an_unreadable_online_summary_is_a_note_never_a_crash_or_trusted_rows(runs: Path, text: str) -> None:
    """Unreadable, it was read as {} (no digest, no settings: the rows reported as measured); nested, a RecursionError."""
    run = _one(runs, "euc")
    path = _write_online(run, 6, None)
    (path.parent / "online_summary.json").write_text(text)
    try:
        (record,) = [r for r in load_study([runs]).runs if r.path == run]
        assert record.online is None and "unreadable (damaged)" in (record.online_note or "")
    finally:
        shutil.rmtree(path.parent)


def _closed_loop_study(root: Path, hyp_engine: dict[str, Any], hyp_episodes: dict[str, Any]) -> None:
    """Six seeds of joint, hyp (9 of 10 episodes reached) and euc (2 of 10), every run driven as the study drives
    it (episode set and noise seed = the run's seed) unless ``hyp_*`` change hyp's settings."""
    engine = {"success_radius_m": 0.5, "subgoal_radius_m": 0.5, "target_waypoint": 1, "control_rate_hz": 4.0}
    for s in range(6):
        write_run(root, "joint", s)
        for method, reached in (("hyp", 9), ("euc", 2)):
            run = write_run(root, method, s)
            episodes = {"seed": 0, "episode_seed": s}
            learned = {"checkpoint": {"stage": 3}, "scenes": ["A", "B", "C"], "policy_seed": s}
            if method == "hyp":
                _write_online(run, reached, {"engine": {**engine, **hyp_engine}, "episodes": {**episodes, **hyp_episodes}, "learned": learned})
            else:
                _write_online(run, reached, {"engine": engine, "episodes": episodes, "learned": learned})


@pytest.mark.parametrize("hyp_engine", [{"target_waypoint": 2}, {"control_rate_hz": 8.0}])
def test_closed_loop_settings_that_the_protocol_sentence_omits_still_make_two_protocols(tmp_path: Path, hyp_engine: dict[str, Any]) -> None:
    """hyp driven with another engine setting read as the same protocol, because only the sentence describing
    a protocol was compared: its 90 % against euc's 20 % was bold and "better"."""
    from reporting import write_report

    _closed_loop_study(tmp_path / "runs", hyp_engine, {})
    md = write_report([tmp_path / "runs"], tmp_path / "report", figure_formats=("png",)).read_text()
    section = md[md.index("## Table II analog") : md.index("## Figures")]
    (name,) = hyp_engine
    assert "different protocols" in section and f"engine.{name}" in section, section
    assert not any("**" in line for line in section.splitlines() if line.startswith("| HyperDCM"))
    assert "closed-loop SR" not in md[md.index("## Paired comparisons") : md.index("## Table II analog")]


def test_closed_loop_runs_of_one_protocol_stay_one_protocol(tmp_path: Path) -> None:
    """The seeds drive their own episode sets and noise: that is the pairing, not a second protocol."""
    from reporting import write_report

    _closed_loop_study(tmp_path / "runs", {}, {})
    md = write_report([tmp_path / "runs"], tmp_path / "report", figure_formats=("png",)).read_text()
    section = md[md.index("## Table II analog") : md.index("## Figures")]
    assert "different protocols" not in section
    hyp = next(line for line in section.splitlines() if line.startswith("| HyperDCM-Hyp"))
    assert "**90.0 ± 0.0**" in hyp
    assert "closed-loop SR % (higher is better) | 6 | +70.0" in md


@pytest.mark.parametrize("hyp_drive", [{"episodes": {"episode_seed": 0}}, {"learned": {"policy_seed": 0}}])
def test_closed_loop_runs_of_one_seed_on_other_episode_sets_are_not_paired(tmp_path: Path, hyp_drive: dict[str, Any]) -> None:
    """hyp driven by hand (`eval online RUN`: episode set 0 and noise seed 0 for every seed) against euc driven on
    each seed's own: the per-seed differences compared other episodes, yet were decided "better" and bold."""
    from reporting import write_report

    root = tmp_path / "runs"
    _closed_loop_study(root, {}, hyp_drive.get("episodes", {}))
    if "learned" in hyp_drive:
        for run in root.glob("hyp-*"):
            summary = json.loads((run / "online" / "online_summary.json").read_text())
            summary["config"]["learned"].update(hyp_drive["learned"])
            (run / "online" / "online_summary.json").write_text(json.dumps(summary))
    md = write_report([root], tmp_path / "report", figure_formats=("png",)).read_text()
    section = md[md.index("## Table II analog") : md.index("## Figures")]
    assert "not paired" in section and "seed 3" in section, section
    assert not any("**" in line for line in section.splitlines() if line.startswith("| HyperDCM"))
    assert "closed-loop SR" not in md[md.index("## Paired comparisons") : md.index("## Table II analog")]
    assert "| 90.0 ± 0.0 |" in section  # the means of each run's own episodes stand


def _edit_results(run: Path, edit: Any) -> Path:
    path = run / "results.parquet"
    table = pq.read_table(path)
    pq.write_table(pa.Table.from_pylist(edit(table.to_pylist()), schema=table.schema), path)
    return path


def _with(rows: list[dict[str, Any]], stage: int, scene: str, **changes: Any) -> list[dict[str, Any]]:
    """``rows`` plus a copy of the (stage, scene) row with ``changes``."""
    row = next(r for r in rows if (r["stage"], r["eval_scene"]) == (stage, scene))
    return [*rows, {**row, **changes}]


@pytest.mark.parametrize(
    ("edit", "named"),
    [
        # stage 2 on A twice (two tables merged): SR(1~B) averaged A twice, 40.7 instead of 61.0, while Forgetting took the last
        (lambda rows: _with(rows, 2, "A", sr=0.0), "stage 2 has 2 rows for scene A"),
        # stage 1 also evaluated on C, not trained yet: SR(1~A) 33.0 and Drop -25.7 instead of 66.0 and 7.3
        (lambda rows: _with(rows, 1, "A", eval_scene="C", sr=0.0), "stage 1 has a row for scene C"),
        # a scene the run never trained: SR(1~C) 44.0 instead of 58.7
        (lambda rows: _with(rows, 3, "C", eval_scene="Z", sr=0.0), "stage 3 has a row for scene Z"),
        # stage 2 said to have trained C: not this run's stage
        (lambda rows: [{**r, "stage_scene": "C"} if r["stage"] == 2 else r for r in rows], "stage 2 has stage_scene C"),
        # a row lost: marked † as if the scene had no test case
        (lambda rows: [r for r in rows if (r["stage"], r["eval_scene"]) != (3, "B")], "stage 3 has no row for scene B"),
    ],
)
def test_results_rows_that_do_not_fit_the_runs_stages_and_scenes_are_named_never_averaged(tmp_path: Path, edit: Any, named: str) -> None:
    """The trainer writes one row per stage t and scene seen by then (scenes 1..t), with the stage's scene: any
    other table was merged or edited, and its rows were averaged into SR(1~X) and Drop as if measured."""
    run = write_run(tmp_path / "runs", "hyp", 0)
    path = _edit_results(run, edit)
    with pytest.raises(ReportError, match=named) as info:
        load_study([run])
    assert str(path) in str(info.value) and "rerun the same `hyperdcm-pipe train` command" in str(info.value)
