"""Hostile use of `sim generate` and `eval online`: what the user sees when the input is wrong.

Each test states the behaviour a user gets; each failed on the code before
its fix (a traceback from deep inside a library, a file destroyed without a
word, reused results that belong to other settings, episodes counted twice).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from evaluation.episodes import EpisodeConfig, make_episodes
from evaluation.online import OnlineConfig, OnlineResults, evaluate_online
from evaluation.online_files import EPISODES_FILE, SUMMARY_FILE
from evaluation.policy_api import scripted_policy
from pipeline.errors import ConfigError
from sim.config import SimConfig

TINY_SIM = SimConfig(image_width=96, image_height=96, recordings_per_scene=1, trajectories_per_scene=1, workers=1)


def _eval_app() -> typer.Typer:
    from cli.eval import eval_app

    app = typer.Typer()
    app.add_typer(eval_app, name="eval")
    return app


def _sim_app() -> typer.Typer:
    from cli.sim import sim_app

    return sim_app


# ------------------------------------------------------------------------------------ sim generate


@pytest.mark.parametrize("below", [False, True])
def test_generate_into_a_file_is_a_config_error_naming_it(tmp_path: Path, below: bool) -> None:
    """--out naming a file (or a folder below one) is exit 2 with the file named, not NotADirectoryError."""
    blocker = tmp_path / "notes.txt"
    blocker.write_text("mine")
    out = blocker / "sim" if below else blocker
    res = CliRunner().invoke(_sim_app(), ["generate", "--out", str(out), "--scenes", "E", "--trajectories", "1"])
    assert isinstance(res.exception, ConfigError), res.exception
    assert str(blocker) in str(res.exception) and "not a directory" in str(res.exception)
    assert blocker.read_text() == "mine"


def test_generate_into_a_scene_folder_that_is_a_file_is_a_config_error(tmp_path: Path) -> None:
    (tmp_path / "E").write_text("not a folder")
    res = CliRunner().invoke(_sim_app(), ["generate", "--out", str(tmp_path), "--scenes", "E", "--trajectories", "1"])
    assert isinstance(res.exception, ConfigError), res.exception
    assert str(tmp_path / "E") in str(res.exception)


def _foreign_mcap(path: Path) -> None:
    """A small MCAP another tool wrote (a robot's own recording, say)."""
    from mcap.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="rosbag2")
        w.add_metadata("robot", {"site": "lab"})
        w.finish()


@pytest.mark.parametrize("kind", ["mcap", "text"])
def test_generate_never_overwrites_a_recording_it_did_not_write(tmp_path: Path, kind: str) -> None:
    """A robot's rec_00.mcap in the output folder is kept byte for byte and named in a ConfigError; nothing is written."""
    from sim.generate import generate_dataset

    theirs = tmp_path / "E" / "rec_00.mcap"
    if kind == "mcap":
        _foreign_mcap(theirs)
    else:
        theirs.parent.mkdir(parents=True)
        theirs.write_bytes(b"half-copied robot data")
    before = theirs.read_bytes()
    with pytest.raises(ConfigError, match="not written by the simulator") as exc:
        generate_dataset(tmp_path, "E", seed=1, config=TINY_SIM)
    assert str(theirs) in str(exc.value)
    assert theirs.read_bytes() == before
    assert sorted(p.name for p in (tmp_path / "E").iterdir()) == ["rec_00.mcap"]
    assert not (tmp_path / "GENERATION.json").exists()


def test_generate_still_replaces_its_own_outdated_or_torn_files(tmp_path: Path) -> None:
    """The guard lets the simulator's own files through: an empty file and a torn recording of ours are regenerated."""
    from sim.generate import generate_dataset
    from sim.recorder import read_metadata

    path = generate_dataset(tmp_path, "E", seed=1, config=TINY_SIM)["E"][0]
    good = path.read_bytes()
    path.write_bytes(good[:200])  # the header survives
    generate_dataset(tmp_path, "E", seed=1, config=TINY_SIM)
    assert path.read_bytes() == good
    path.write_bytes(b"")
    generate_dataset(tmp_path, "E", seed=1, config=TINY_SIM)
    assert path.read_bytes() == good and read_metadata(path) is not None


# ------------------------------------------------------------------------------------ stored results


@pytest.fixture(scope="module")
def two_evaluations() -> tuple[OnlineResults, OnlineResults]:
    """The oracle on scene E, one episode, under two engine settings (other numbers, other settings)."""
    es = make_episodes("E", EpisodeConfig(episodes_per_scene=1))
    a = evaluate_online(lambda s: scripted_policy("oracle"), ["E"], method="oracle", config=OnlineConfig(), episode_sets={"E": es})
    b = evaluate_online(lambda s: scripted_policy("straight"), ["E"], method="straight", config=OnlineConfig(success_radius_m=1.5), episode_sets={"E": es})
    return a, b


def test_results_read_back_as_written(tmp_path: Path, two_evaluations: tuple[OnlineResults, OnlineResults]) -> None:
    a, _b = two_evaluations
    a.write(tmp_path)
    back = OnlineResults.read(tmp_path)
    assert back is not None and back.rows == a.rows and back.config == a.config


def test_a_write_stopped_between_the_two_files_is_not_reused(
    tmp_path: Path, two_evaluations: tuple[OnlineResults, OnlineResults], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Killed after the new parquet landed and before the new summary: read gives None (recompute), never B's rows under A's settings."""
    import os

    a, b = two_evaluations
    a.write(tmp_path)
    real_replace = os.replace

    def stop_at_summary(src: object, dst: object) -> None:
        if str(dst).endswith(SUMMARY_FILE):
            raise KeyboardInterrupt
        real_replace(src, dst)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "replace", stop_at_summary)
    with pytest.raises(KeyboardInterrupt):
        b.write(tmp_path)
    monkeypatch.setattr(os, "replace", real_replace)
    assert OnlineResults.read(tmp_path) is None


def test_a_pair_of_files_from_two_evaluations_is_not_reused(tmp_path: Path, two_evaluations: tuple[OnlineResults, OnlineResults]) -> None:
    """One evaluation's summary beside another's episodes (copied by hand, or left by an old writer) is not read as either."""
    a, b = two_evaluations
    a.write(tmp_path / "a")
    b.write(tmp_path / "b")
    shutil.copy(tmp_path / "b" / EPISODES_FILE, tmp_path / "a" / EPISODES_FILE)
    assert OnlineResults.read(tmp_path / "a") is None


@pytest.mark.parametrize(
    "summary",
    ["[]", '"text"', '{"engine_version": "3", "config": [], "episodes": [], "timing": {}}', '{"engine_version": "3", "config": {}, "timing": []}'],
)
def test_a_damaged_summary_reads_as_absent(tmp_path: Path, two_evaluations: tuple[OnlineResults, OnlineResults], summary: str) -> None:
    """Valid JSON of the wrong shape is no crash (it was AttributeError inside read): the results are recomputed."""
    a, _b = two_evaluations
    a.write(tmp_path)
    (tmp_path / SUMMARY_FILE).write_text(summary)
    assert OnlineResults.read(tmp_path) is None


def test_stored_rows_holding_nan_are_not_reused(tmp_path: Path, two_evaluations: tuple[OnlineResults, OnlineResults]) -> None:
    """A row with NaN SPL would come back as a table cell 'nan'; it is recomputed instead."""
    a, _b = two_evaluations
    bad = OnlineResults(rows=[{**r, "spl": math.nan} for r in a.rows], config=a.config, episodes=a.episodes, seconds=a.seconds, env_steps=a.env_steps)
    bad.write(tmp_path)
    assert OnlineResults.read(tmp_path) is None


# ------------------------------------------------------------------------------------ eval online CLI


def test_out_that_is_a_file_fails_before_any_episode_is_driven(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--out naming a file is exit 2 up front (it was FileExistsError after the whole evaluation)."""
    import evaluation.comparison as comparison

    def must_not_run(*args: object, **kwargs: object) -> None:
        raise AssertionError("the evaluation ran before --out was checked")

    monkeypatch.setattr(comparison, "run_comparison", must_not_run)
    blocker = tmp_path / "results.txt"
    blocker.write_text("keep")
    for out in (blocker, blocker / "sub"):
        res = CliRunner().invoke(_eval_app(), ["eval", "online", "-p", "oracle", "-s", "E", "-n", "1", "-o", str(out)])
        assert isinstance(res.exception, ConfigError), res.exception
        assert str(blocker) in str(res.exception)
    assert blocker.read_text() == "keep"


def test_a_policy_named_twice_is_evaluated_once(tmp_path: Path) -> None:
    """-p oracle,oracle: each episode once in the table (it counted every episode twice)."""
    res = CliRunner().invoke(_eval_app(), ["eval", "online", "-p", "oracle,oracle", "-p", "oracle", "-s", "E", "-n", "1", "--format", "json"])
    assert res.exit_code == 0, res.output
    table = json.loads(res.stdout[res.stdout.index("{"):])["table"]
    assert [(r["method"], r["episodes"]) for r in table] == [("oracle", 1)]
    assert "given more than once" in res.stderr


def test_a_run_named_twice_is_planned_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same run as a path and as another spelling of it: planned (and so driven and tabled) once."""
    import evaluation.comparison as comparison

    run = tmp_path / "runs" / "none-abc"
    run.mkdir(parents=True)
    seen: list[list[Path]] = []

    class Planned(Exception):
        pass

    def capture(dirs: list[Path], *args: object, **kwargs: object) -> None:
        seen.append(list(dirs))
        raise Planned

    monkeypatch.setattr(comparison, "comparison_scenes", lambda dirs, scenes: ["E"])
    monkeypatch.setattr(comparison, "plan_comparison", capture)
    res = CliRunner().invoke(_eval_app(), ["eval", "online", str(run), str(tmp_path / "runs" / ".." / "runs" / "none-abc"), "-s", "E"])
    assert isinstance(res.exception, Planned), res.exception
    assert [len(d) for d in seen] == [1]
    assert "same run" in res.stderr


def test_out_inside_a_runs_own_online_folder_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The combined table written over a run's online/ would become that run's reusable results."""
    import evaluation.comparison as comparison

    run = tmp_path / "none-abc"
    run.mkdir()
    monkeypatch.setattr(comparison, "comparison_scenes", lambda dirs, scenes: ["E"])
    res = CliRunner().invoke(_eval_app(), ["eval", "online", str(run), "-p", "oracle", "-s", "E", "-o", str(run / "online")])
    assert isinstance(res.exception, ConfigError), res.exception
    assert "online/" in str(res.exception)


def test_stage_without_a_run_is_a_config_error() -> None:
    """--stage only picks a run's checkpoint: with scripted policies alone it was silently ignored."""
    res = CliRunner().invoke(_eval_app(), ["eval", "online", "-p", "oracle", "-s", "E", "-n", "1", "--stage", "2"])
    assert isinstance(res.exception, ConfigError) and "--stage" in str(res.exception)


def test_method_and_scene_names_print_as_text_not_markup(capsys: pytest.CaptureFixture[str]) -> None:
    """A label holding rich markup is shown as typed (it raised MarkupError, or vanished into a style)."""
    from cli.eval import print_table

    row = {
        "method": "[/]run[bold]x", "scene": "[red]E", "episode": 0, "success": True, "spl": 1.0, "path_length": 5.0,
        "shortest_path": 5.0, "collisions": 0, "steps": 10, "max_steps": 40, "final_distance": 0.2, "start_distance": 5.0,
        "subgoals": 1, "subgoals_reached": 1,
    }
    print_table(OnlineResults(rows=[row]), per_scene=True)
    out = capsys.readouterr().out
    assert "[/]run[bold]x" in out and "[red]E" in out


def test_no_measured_time_prints_no_nan_rate(tmp_path: Path, capsys: pytest.CaptureFixture[str], two_evaluations: tuple[OnlineResults, OnlineResults]) -> None:
    """Reused results stored without timing: the line leaves the rate out instead of printing 'nan episodes/s'."""
    from cli.eval import _show

    a, _b = two_evaluations
    _show(OnlineResults(rows=list(a.rows), config=a.config, seconds=0.0), reused=1, fmt="table", per_scene=False, out=None)
    out = capsys.readouterr().out
    assert "nan" not in out and "1 episodes in 0.0 s" in out


@pytest.mark.parametrize("body", ["[]", '{"spec": []}', '{"spec": 3}'])
def test_a_run_json_of_the_wrong_shape_is_a_learned_policy_error(tmp_path: Path, body: str) -> None:
    """Valid JSON that is no run spec names run.json and says to retrain (it was an unexpected TypeError, exit 70)."""
    from evaluation.learned_policy import LearnedPolicyError, open_run

    (tmp_path / "run.json").write_text(body)
    with pytest.raises(LearnedPolicyError, match="run.json: not a readable run spec"):
        open_run(tmp_path)


def test_more_recordings_than_trajectories_is_refused_not_cut(tmp_path: Path) -> None:
    """-r 5 -t 2 wrote 2 files without a word; an explicit --recordings is now honoured or refused."""
    out = tmp_path / "sim"
    res = CliRunner().invoke(_sim_app(), ["generate", "--out", str(out), "--scenes", "E", "--trajectories", "2", "--recordings", "5"])
    assert isinstance(res.exception, ConfigError), res.exception
    assert "--recordings 5" in str(res.exception) and "--trajectories" in str(res.exception)
    assert not out.exists()


@pytest.mark.parametrize("device", ["gpu", "cuda:not-a-number"])
def test_a_device_torch_does_not_know_is_a_config_error(device: str) -> None:
    """--device gpu reached torch.device and ended as an unexpected RuntimeError (exit 70)."""
    from types import SimpleNamespace

    from evaluation.learned_policy import load_ema_policy

    with pytest.raises(ConfigError, match="--device"):
        load_ema_policy(Path("no-checkpoint.pt"), SimpleNamespace(policy={}, run_id="x"), device)  # type: ignore[arg-type]


def _run_outside_its_store(root: Path) -> Path:
    """A run directory with its spec and a stage checkpoint, and no store around it (copied elsewhere, say)."""
    from training.run_dir import RunSpec

    spec = RunSpec(method="none", scenes=("A",), preset="cpu", seed=0, policy={}, train={}, method_config={})
    run = root / spec.run_id
    (run / "checkpoints").mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"run_id": spec.run_id, "spec": spec.to_dict()}))
    (run / "checkpoints" / "stage-01-A.pt").write_bytes(b"never loaded: the results are reused")
    return run


def test_a_run_whose_recordings_are_unreadable_is_evaluated_with_a_loud_warning(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, two_evaluations: tuple[OnlineResults, OnlineResults]
) -> None:
    """Without its recordings' seed the run drives in seed-0 worlds; that is said on stderr (JSON too), it was silent."""
    from evaluation.learned_policy import RunEvaluation, plan_run_evaluation

    run = _run_outside_its_store(tmp_path)
    a, _b = two_evaluations
    monkeypatch.setattr(RunEvaluation, "cached", lambda self: a)
    res = CliRunner().invoke(_eval_app(), ["eval", "online", str(run), "-s", "A", "-n", "1", "--format", "json"])
    assert res.exit_code == 0, res.output
    warned = [line for line in res.stderr.splitlines() if line.startswith("warning:")]
    assert any("seed 0" in line and "--seed" in line for line in warned), res.stderr
    assert any("decode's defaults" in line for line in warned), res.stderr
    json.loads(res.stdout)  # stdout is still the JSON alone
    # a --seed given is no guess; the key (and so reuse of stored results) does not depend on the warnings
    plain, seeded = plan_run_evaluation(run, ["A"], 1), plan_run_evaluation(run, ["A"], 1, seed=3)
    assert not any("seed 0" in w for w in seeded.warnings()) and plain.key != seeded.key
    assert "guesses" not in plain.settings


def test_a_killed_generations_temporaries_are_removed_by_the_next(tmp_path: Path) -> None:
    """SIGKILL leaves a hidden half-written recording per worker; the next generation removes the dead writers' ones (kept forever before)."""
    import os
    import socket
    import subprocess
    import sys

    from sim.generate import generate_dataset

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    host = socket.gethostname()
    scene = tmp_path / "E"
    scene.mkdir()
    leftover = scene / f".rec_00.mcap.{host}.{int(dead.stdout)}.0badf00d.tmp"
    leftover.write_bytes(b"\x89MCAP0\r\n half a recording")
    live = scene / f".rec_00.mcap.{host}.{os.getpid()}.0badf00d.tmp"  # a writer still running (this process)
    live.write_bytes(b"in progress")
    generate_dataset(tmp_path, "E", seed=1, config=TINY_SIM)
    assert not leftover.exists() and live.exists()
    assert sorted(p.name for p in scene.iterdir()) == sorted(["rec_00.mcap", live.name])


def test_the_episodes_line_of_no_episodes_says_n_a() -> None:
    """The diagnostic scripts' one-line summary printed 'SR   nan %' for an empty evaluation."""
    from evaluation.metrics import episodes_line

    line = episodes_line([])
    assert "nan" not in line and line.startswith("SR   n/a % (0 episodes)")


def test_a_file_where_the_runs_online_folder_goes_fails_at_planning(tmp_path: Path) -> None:
    """<run>/online as a file was a FileExistsError (exit 70) after all episodes had been driven; now it stops the plan."""
    from evaluation.learned_policy import LearnedPolicyError, plan_run_evaluation

    run = _run_outside_its_store(tmp_path)
    (run / "online").write_text("notes")
    with pytest.raises(LearnedPolicyError, match="online is a file"):
        plan_run_evaluation(run, ["A"], 1)
    assert (run / "online").read_text() == "notes"


@pytest.mark.parametrize(
    "field, value",
    [("stop_s", math.nan), ("odom_noise_xy_per_m", math.nan), ("odom_noise_yaw_per_m", math.inf), ("leg_max_s", math.inf)],
)
def test_sim_config_refuses_nan_and_infinity(field: str, value: float) -> None:
    """NaN compares false with every bound: stop_s=nan or a NaN odometry noise passed and gave recordings of NaN poses."""
    with pytest.raises(ConfigError, match=field.split("_")[0] if field != "leg_max_s" else "leg duration"):
        SimConfig(**{field: value})


@pytest.mark.parametrize("field, value", [("min_goal_distance_m", math.nan), ("leg_max_s", math.inf)])
def test_episode_config_refuses_nan_and_infinity(field: str, value: float) -> None:
    """min_goal_distance_m=nan passed the check and ended in 'could not draw evaluation episode' (a RuntimeError)."""
    with pytest.raises(ConfigError):
        EpisodeConfig(**{field: value})


def test_a_second_run_from_other_worlds_is_warned_about_in_a_comparison(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Runs of one comparison share the first run's worlds; a run whose recordings came from another seed was driven there silently."""
    import evaluation.learned_policy as lp

    run = _run_outside_its_store(tmp_path)
    monkeypatch.setattr(lp, "scene_provenance", lambda r, spec, scene: lp.SceneProvenance({}, "run inputs", sim_seed=5))
    alone = lp.plan_run_evaluation(run, ["A"], 1)
    assert alone.episode_configs["A"].seed == 5 and alone.warnings() == []
    shared = lp.plan_run_evaluation(run, ["A"], 1, episode_configs={"A": EpisodeConfig(episodes_per_scene=1, seed=3)})
    (line,) = shared.warnings()
    assert "seed 5" in line and "seed 3" in line
    assert shared.key == lp.plan_run_evaluation(run, ["A"], 1, episode_configs={"A": EpisodeConfig(episodes_per_scene=1, seed=3)}).key


def test_recordings_written_before_a_failure_keep_their_provenance(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """GENERATION.json was written after the last recording only: a failed one left those before it 'libraries: None'."""
    import sim.generate as gen

    real = gen._generate_one

    def second_fails(out: str, scene: str, *args: object) -> object:
        if scene == "B":
            raise RuntimeError("a worker died")
        return real(out, scene, *args)

    monkeypatch.setattr(gen, "_generate_one", second_fails)
    with pytest.raises(RuntimeError, match="a worker died"):
        gen.generate_dataset(tmp_path, "AB", seed=1, config=TINY_SIM)
    recordings = json.loads((tmp_path / gen.GENERATION_REPORT).read_text())["recordings"]
    assert set(recordings) == {"A/rec_00.mcap"} and recordings["A/rec_00.mcap"]["libraries"] == gen.library_versions()


def test_an_out_that_is_a_dangling_link_is_named(tmp_path: Path) -> None:
    from pipeline.errors import ConfigError
    from sim.generate import generate_dataset

    (tmp_path / "dlink").symlink_to(tmp_path / "nowhere")
    with pytest.raises(ConfigError, match="dlink is a symbolic link to .*nowhere.*, which does not exist"):
        generate_dataset(tmp_path / "dlink", "A", seed=1, config=TINY_SIM)
