"""Hostile input to the recently added options: goal guidance, the heading augmentation and read-out
weight of the policy, the closed-loop result cache and run ids looked up for `report` / `eval online`.

Each test names what the old code did with the input. One tiny real run (scene A, one stage) is trained
once for the module for the cache tests; they write stored results under the run's settings key by hand,
so no episode is driven.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from evaluation.online import EPISODE_COLUMNS, OnlineConfig, OnlineResults
from evaluation.online_files import BY_SETTINGS_DIR, EPISODES_FILE, ONLINE_DIR, SUMMARY_FILE
from pipeline.errors import ConfigError, HyperdcmError
from policies.nomad.config import NomadConfig, preset
from tests.conftest import TINY_POLICY

torch.set_num_threads(1)


# --------------------------------------------------------------------------------- policy options


@pytest.mark.parametrize("fov", [179.9999999, 1e-300, 0.5, 175.0])
def test_a_camera_fov_with_a_degenerate_focal_length_is_refused(fov: float) -> None:
    """camera_fov_deg 179.9999999 was accepted with f = 7e-9 px (a 1-pixel shift labelled a 90 deg turn), 1e-300 with f = 1e302."""
    with pytest.raises(ConfigError, match="camera_fov_deg must lie in 1..170"):
        preset("cpu", yaw_augment_px=2, camera_fov_deg=fov)
    assert preset("cpu", yaw_augment_px=2, camera_fov_deg=60.0).focal_px == pytest.approx(16 / 0.57735, rel=1e-4)


def test_a_camera_fov_without_the_augmentation_is_refused_not_ignored() -> None:
    """camera_fov_deg=60 with yaw_augment_px 0 was dropped from the run id: the default run, the setting silently ignored."""
    with pytest.raises(ConfigError, match="camera_fov_deg=60 only matters with yaw_augment_px > 0"):
        preset("cpu", camera_fov_deg=60.0)
    assert "camera_fov_deg" not in preset("cpu").to_dict()  # old run ids stay


@pytest.mark.parametrize("weight", [1e308, 1e6, 100.5])
def test_a_huge_read_out_weight_is_refused(weight: float) -> None:
    """action_aux_weight 1e308 was accepted: the first loss overflows, reported as divergence blamed on the learning rate."""
    with pytest.raises(ConfigError, match="action_aux_weight must lie in 0..100"):
        preset("cpu", action_aux_weight=weight)
    assert preset("cpu", action_aux_weight=100.0).action_aux_weight == 100.0


@pytest.mark.parametrize(
    ("field", "value", "said"),
    [
        ("yaw_augment_px", 2.5, "yaw_augment_px must be a whole number of pixels, got 2.5"),  # was accepted
        ("yaw_augment_px", True, "yaw_augment_px must be a whole number of pixels, got True"),  # was accepted
        ("yaw_augment_px", "3", "yaw_augment_px must be a whole number"),  # was TypeError
        ("camera_fov_deg", "90", "camera_fov_deg must be a number"),  # was TypeError
        ("action_aux_weight", "1", "action_aux_weight must be a number"),  # was TypeError
    ],
)
def test_a_python_caller_s_wrong_kind_is_a_config_error(field: str, value: object, said: str) -> None:
    with pytest.raises(ConfigError, match=said):
        NomadConfig(**{field: value})  # type: ignore[arg-type]


def test_each_heading_problem_names_its_own_field() -> None:
    """The old message named yaw_augment_px and camera_fov_deg together whichever was wrong."""
    with pytest.raises(ConfigError) as exc:
        preset("cpu", yaw_augment_px=2, camera_fov_deg=0.0)
    assert "yaw_augment_px" not in str(exc.value)
    with pytest.raises(ConfigError, match=r"yaw_augment_px must lie in 0..15 .* got 16") as exc:
        preset("cpu", yaw_augment_px=16)
    assert "camera_fov_deg" not in str(exc.value)


# --------------------------------------------------------------------------------- goal guidance


@pytest.mark.parametrize("w", [1e6, 1e30, 1e39, 1e300, 100.01])
def test_a_huge_goal_guidance_is_refused(w: float) -> None:
    """1e6 .. 1e300 were accepted and drove episodes with waypoints saturated at the clip bounds, all the same."""
    with pytest.raises(ConfigError, match="goal_guidance must lie in 0..100"):
        OnlineConfig(goal_guidance=w)


def test_goal_guidance_of_the_wrong_kind_and_an_int() -> None:
    with pytest.raises(ConfigError, match="goal_guidance must be a number, got '2'"):  # was TypeError
        OnlineConfig(goal_guidance="2")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="goal_guidance must be a number"):
        OnlineConfig(goal_guidance=True)
    # an int entered the results' key as 2, the CLI's float as 2.0: one setting, two keys
    assert json.dumps(OnlineConfig(goal_guidance=2).to_dict()) == json.dumps(OnlineConfig(goal_guidance=2.0).to_dict())


def test_cli_goal_guidance_1e30_fails_before_anything_runs(tmp_path: Path) -> None:
    from cli.eval import eval_app
    import typer

    app = typer.Typer()
    app.add_typer(eval_app, name="eval")
    res = CliRunner().invoke(app, ["eval", "online", str(tmp_path / "no-run"), "-n", "1", "--goal-guidance", "1e30"])
    assert isinstance(res.exception, ConfigError), res.output
    assert "goal_guidance must lie in 0..100" in str(res.exception)


def test_goal_guidance_on_a_run_without_goal_masking_is_refused(run: Path, unmasked_run: Path) -> None:
    """A run trained with goal_mask_prob=0 never learned the goal-masked mode; --goal-guidance 0 or 3 drove it anyway."""
    from evaluation.learned_policy import plan_run_evaluation

    for w in (0.0, 3.0):
        with pytest.raises(ConfigError, match="goal_mask_prob=0.*goal_guidance"):
            plan_run_evaluation(unmasked_run, ["A"], 1, OnlineConfig(goal_guidance=w))
        assert plan_run_evaluation(run, ["A"], 1, OnlineConfig(goal_guidance=w)).config.goal_guidance == w
    assert plan_run_evaluation(unmasked_run, ["A"], 1, OnlineConfig()).config.goal_guidance == 1.0  # as it was trained


# --------------------------------------------------------------------------------- stored results


def _results(config: dict) -> OnlineResults:
    row = {"method": "m", "scene": "A", "episode": 0, "success": False, "spl": 0.0, "path_length": 1.5, "shortest_path": 4.0,
           "collisions": 0, "steps": 20, "max_steps": 20, "final_distance": 3.0, "start_distance": 4.0, "subgoals": 1, "subgoals_reached": 0}  # fmt: skip
    rows = [row, {**row, "episode": 1, "path_length": 2.0}]
    return OnlineResults(rows=rows, config=config, episodes=[], seconds=1.0, env_steps=40)


def _edit_rows(folder: Path) -> None:
    """Flip the first episode to a success the way a hand edit does: read, change, write back (the schema's stamp kept)."""
    t = pq.read_table(folder / EPISODES_FILE)
    rows = t.to_pylist()
    rows[0]["success"], rows[0]["spl"] = True, 0.9
    pq.write_table(pa.Table.from_pylist(rows, schema=t.schema), folder / EPISODES_FILE)


def test_hand_edited_episode_rows_are_not_reused(tmp_path: Path) -> None:
    """A parquet edited by hand kept its settings stamp and was read back as measured (SR 50 %, from 0)."""
    res = _results({"engine": {}})
    res.write(tmp_path)
    assert OnlineResults.read(tmp_path) is not None
    _edit_rows(tmp_path)
    assert OnlineResults.read(tmp_path) is None


def test_summary_written_before_the_episodes_digest_is_still_reused(tmp_path: Path) -> None:
    """Results stored before the digest existed keep being read back (not driven again), judged by the other checks."""
    res = _results({"engine": {}})
    res.write(tmp_path)
    summary = json.loads((tmp_path / SUMMARY_FILE).read_text())
    assert summary["episodes_file_sha256"] == hashlib.sha256((tmp_path / EPISODES_FILE).read_bytes()).hexdigest()
    del summary["episodes_file_sha256"]
    (tmp_path / SUMMARY_FILE).write_text(json.dumps(summary))
    back = OnlineResults.read(tmp_path)
    assert back is not None and back.rows == res.rows


def test_the_report_refuses_episode_rows_that_do_not_match_their_digest(tmp_path: Path) -> None:
    """The report reads a run's current online results itself: an edited parquet is a note there, not a Table II row."""
    from reporting.collect import _load_online

    folder = tmp_path / ONLINE_DIR
    res = _results({"engine": {}})
    res.write(folder)
    spec = SimpleNamespace(method="m")
    record, note = _load_online(tmp_path, spec, "m-0")  # type: ignore[arg-type]
    assert record is not None and note is None
    _edit_rows(folder)
    record, note = _load_online(tmp_path, spec, "m-0")  # type: ignore[arg-type]
    assert record is None and note is not None and "does not match" in note and "--force" in note


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Finished one-stage `none` runs over simulator scene A, tiny policy: NoMaD's goal masking, and none."""
    from cli.session import Session
    from sim.config import SimConfig
    from sim.generate import generate_dataset
    from training.launch import prepare, split_overrides

    root = tmp_path_factory.mktemp("hostile_options")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HYPERDCM_STATE_DIR", str(tmp_path_factory.mktemp("state")))
        generate_dataset(root / "data", ["A"], seed=3, config=SimConfig(trajectories_per_scene=3, recordings_per_scene=1, workers=1))
        (root / "hyperdcm.toml").write_text('[project]\nname = "h"\n\n[store]\npath = "artifacts"\n\n[scenes.A]\nrecordings = ["data/A/*.mcap"]\n')
        runner = Session(config_path=root / "hyperdcm.toml").runner()
        runner.run(runner.plan("decode", ["A"]))
        out = {}
        for name, extra in (("masked", []), ("unmasked", ["policy.goal_mask_prob=0.0"])):
            over, _ = split_overrides([*TINY_POLICY, "train.eval_cases=8", *extra])
            prepared = prepare(runner, "none", ["A"], "cpu", 1, 0, over)
            prepared.trainer.run()
            out[name] = prepared.run_dir.path
    return out


@pytest.fixture(scope="module")
def run(runs: dict[str, Path]) -> Path:
    return runs["masked"]


@pytest.fixture(scope="module")
def unmasked_run(runs: dict[str, Path]) -> Path:
    return runs["unmasked"]


@pytest.fixture()
def fresh_run(run: Path, tmp_path: Path) -> Path:
    """A copy of the module's run without online results (the tests below change its online/ folder)."""
    copy = tmp_path / run.name
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns(ONLINE_DIR))
    return copy


def _no_driving(monkeypatch: pytest.MonkeyPatch) -> None:
    import evaluation.learned_policy as lp

    def must_not_run(*args: object, **kwargs: object) -> None:
        raise AssertionError("the policy was loaded to drive episodes")

    monkeypatch.setattr(lp, "load_ema_policy", must_not_run)


def test_by_settings_that_is_a_file_fails_before_any_episode_is_driven(fresh_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """online/by_settings a file: was NotADirectoryError after every episode had been driven."""
    from evaluation.learned_policy import LearnedPolicyError, evaluate_run_online

    _no_driving(monkeypatch)
    (fresh_run / ONLINE_DIR).mkdir()
    (fresh_run / ONLINE_DIR / BY_SETTINGS_DIR).write_text("keep")
    with pytest.raises(LearnedPolicyError, match=f"{BY_SETTINGS_DIR} is a file"):
        evaluate_run_online(fresh_run, ["A"], 1)
    assert (fresh_run / ONLINE_DIR / BY_SETTINGS_DIR).read_text() == "keep"


def test_a_file_at_the_kept_folder_fails_before_any_episode_is_driven(fresh_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """online/by_settings/<key> a file: was FileExistsError after every episode had been driven."""
    from evaluation.learned_policy import LearnedPolicyError, plan_run_evaluation

    _no_driving(monkeypatch)
    plan = plan_run_evaluation(fresh_run, ["A"], 1)
    plan.kept_dir.parent.mkdir(parents=True)
    plan.kept_dir.write_text("keep")
    assert plan.cached() is None
    with pytest.raises(LearnedPolicyError, match=f"{plan.key} is a file"):
        plan.run_episodes()
    assert plan.kept_dir.read_text() == "keep"


def test_hand_edited_kept_results_are_recomputed_not_reused(fresh_run: Path) -> None:
    """A kept folder's edited parquet became the run's current results (its flipped success shown as measured)."""
    from evaluation.learned_policy import plan_run_evaluation

    plan = plan_run_evaluation(fresh_run, ["A"], 1)
    kept = _results({"engine": {}, "learned": plan.settings})
    kept.write(plan.kept_dir)
    back = plan.cached()
    assert back is not None and back.rows == kept.rows  # as written: reused, and made the current results
    for name in (EPISODES_FILE, SUMMARY_FILE):
        (plan.out_dir / name).unlink()
    _edit_rows(plan.kept_dir)
    assert plan.cached() is None
    assert not (plan.out_dir / EPISODES_FILE).exists()  # the edited rows were not copied into the current folder


def test_results_that_cannot_be_written_are_a_clear_error(fresh_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A read-only run folder (simulated: the test may run as root) was a PermissionError traceback."""
    from evaluation.learned_policy import LearnedPolicyError, plan_run_evaluation

    plan = plan_run_evaluation(fresh_run, ["A"], 1)
    _results({"engine": {}, "learned": plan.settings}).write(plan.kept_dir)

    def refuse(self: OnlineResults, out_dir: Path) -> None:
        raise PermissionError(13, "Permission denied", str(out_dir))

    monkeypatch.setattr(OnlineResults, "write", refuse)
    with pytest.raises(LearnedPolicyError, match="cannot write the run's online results into .*Permission denied.*make it writable"):
        plan.cached()

    def no_mkdir(self: Path, *args: object, **kwargs: object) -> None:
        raise PermissionError(13, "Permission denied", str(self))

    _no_driving(monkeypatch)
    shutil.rmtree(plan.out_dir)
    monkeypatch.setattr(Path, "mkdir", no_mkdir)
    with pytest.raises(LearnedPolicyError, match=f"cannot create .*{ONLINE_DIR}.*make .* writable"):
        plan.run_episodes()


# --------------------------------------------------------------------------------- run ids


def test_a_runs_area_that_is_a_file_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`report RUN-ID` / `eval online RUN-ID` with <store>/runs a file: was NotADirectoryError from find_run."""
    from cli.eval import resolve_run
    from cli.report import resolve_runs
    from pipeline.store import ArtifactStore

    (tmp_path / "store").mkdir()
    (tmp_path / "store" / "STORE.json").write_text('{"layout": 2, "created_by": "hyperdcm-pipe"}')
    (tmp_path / "store" / "runs").write_text("keep")
    store = ArtifactStore(tmp_path / "store")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(HyperdcmError, match="runs, which is a file, not the store's runs folder"):
        resolve_runs(["none-5"], store)
    monkeypatch.setenv("HYPERDCM_ARTIFACTS", str(tmp_path / "store"))
    with pytest.raises(HyperdcmError, match="runs, which is a file, not the store's runs folder"):
        resolve_run(None, "none-5")


def test_report_run_id_lookups_still_name_what_is_wrong(run: Path, tmp_path: Path) -> None:
    """Ambiguous and unknown prefixes were already clear; kept so."""
    from cli.report import resolve_runs
    from pipeline.store import ArtifactStore

    store = ArtifactStore(run.parents[1])
    (run.parent / "none-zz1").mkdir(exist_ok=True)
    (run.parent / "none-zz2").mkdir(exist_ok=True)
    try:
        with pytest.raises(HyperdcmError, match="ambiguous"):
            resolve_runs(["none-zz"], store)
        with pytest.raises(HyperdcmError, match="no training run 'absent'"):
            resolve_runs(["absent"], store)
        assert resolve_runs([run.name[:12]], store) == [run]
    finally:
        (run.parent / "none-zz1").rmdir()
        (run.parent / "none-zz2").rmdir()


def test_a_killed_writers_temporaries_are_removed_by_the_next_write(tmp_path: Path) -> None:
    """A writer killed between its temporary and the rename left `.online_*.tmp` files in online/ for good."""
    import os
    import socket
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    host = socket.gethostname()
    leftover = tmp_path / f".{EPISODES_FILE}.{host}.{int(dead.stdout)}.0badf00d.tmp"
    live = tmp_path / f".{SUMMARY_FILE}.{host}.{os.getpid()}.0badf00d.tmp"  # a writer still running (this process)
    tmp_path.mkdir(exist_ok=True)
    leftover.write_bytes(b"PAR1 half a table")
    live.write_bytes(b"{")
    _results({"engine": {}}).write(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([EPISODES_FILE, SUMMARY_FILE, live.name])
    assert OnlineResults.read(tmp_path) is not None


def test_a_whole_run_id_beside_a_copy_named_after_it_is_that_run(tmp_path: Path) -> None:
    """`memory show ewc-<id>` with runs/ewc-<id>.bak beside it: 'ambiguous prefix; give more of the id' (it was whole)."""
    from pipeline.store import ArtifactStore
    from training.run_dir import find_run

    (tmp_path / "store").mkdir()
    (tmp_path / "store" / "STORE.json").write_text('{"layout": 2, "created_by": "hyperdcm-pipe"}')
    store = ArtifactStore(tmp_path / "store")
    for name in ("ewc-aaaaaaaaaaaa", "ewc-aaaaaaaaaaaa.bak", "ewc-aaab00000000"):
        (tmp_path / "store" / "runs" / name).mkdir(parents=True)
    assert find_run(store, "ewc-aaaaaaaaaaaa").path.name == "ewc-aaaaaaaaaaaa"
    assert find_run(store, "ewc-aaab").path.name == "ewc-aaab00000000"
    with pytest.raises(HyperdcmError, match="ambiguous"):
        find_run(store, "ewc-aaa")
    with pytest.raises(HyperdcmError, match="names no run"):
        find_run(store, "")
