"""`train`, `memory show` and `embed` driven the way a careless or hostile user drives them.

Each case is one line on stderr with the project's exit code, never a traceback, and never a
run directory, a checkpoint or a results row made from settings that cannot give real numbers.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tests.conftest import TINY_POLICY, decoded_project, run_cli


@pytest.fixture
def bare_project(tmp_path: Path) -> Path:
    """A project whose recording does not exist: whatever is refused before the inputs are read stops here."""
    (tmp_path / "hyperdcm.toml").write_text('[project]\nname = "b"\n[store]\npath = "artifacts"\n[scenes.A]\nrecordings = ["data/A.mcap"]\n')
    return tmp_path


def one_error_line(proc: object, code: int) -> str:
    lines = proc.stderr.strip().splitlines()  # type: ignore[attr-defined]
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)  # type: ignore[attr-defined]
    assert "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr  # type: ignore[attr-defined]
    return lines[0]


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        # a negative eval seed used to pass the config check and crash in NumPy once the scenes were loaded
        (["--set", "train.eval_seed=-1"], "eval_seed must be >= 0"),
        # the cluster memory is built at the first step: a negative tau stopped the run there with a ValueError
        (["--method", "hyp", "--set", "method.tau_hyp=-0.5"], "tau_hyp=-0.5"),
        (["--method", "hyp", "--set", "method.karcher_iters=0"], "karcher_iters=0"),
        # zero Fisher batches gave a zero Fisher: EWC trained exactly as `none`
        (["--method", "ewc", "--set", "method.ewc_fisher_batches=0"], "ewc_fisher_batches=0 must be >= 1"),
        # AdamW refused it with a ValueError traceback once the trainer was built
        (["--set", "policy.weight_decay=-0.1"], "weight_decay and warmup_epochs must be >= 0"),
        # the results tables hold the seed as int64: the old code trained a stage, then failed on an OverflowError
        (["--seed", str(2**63)], "--seed must be below 2**63"),
        # torch names these devices on every build; moving the model there raised a RuntimeError
        (["--device", "mps"], "--device mps: not usable with this torch"),
        (["--device", "meta"], "the meta device holds no data"),
        # --epochs-per-scene silently won over the --set
        (["--epochs-per-scene", "2", "--set", "train.epochs_per_scene=3"], "--epochs-per-scene 2 and --set train.epochs_per_scene=3 disagree"),
    ],
)
def test_settings_that_cannot_train_are_refused_before_a_run_exists(bare_project: Path, args: list[str], expected: str) -> None:
    if "--method" not in args:
        args = ["--method", "none", *args]
    line = one_error_line(run_cli(["train", *args], bare_project), 2)
    assert expected in line, line
    assert not (bare_project / "artifacts" / "runs").exists()


@pytest.mark.parametrize("content", ["[1]", '{"spec": {"method": "none", "scenes": 3, "preset": "cpu", "seed": "x"}}', '{"spec": []}'])
def test_memory_show_on_a_run_json_of_the_wrong_shape_is_one_line(bare_project: Path, tmp_path: Path, content: str) -> None:
    run = tmp_path / "notarun"
    run.mkdir()
    (run / "run.json").write_text(content)
    line = one_error_line(run_cli(["memory", "show", str(run)], bare_project), 1)
    assert line.startswith(f"error: {run / 'run.json'}: not a readable run spec"), line


def test_embed_refuses_an_unwritable_output_before_any_work(bare_project: Path) -> None:
    (bare_project / "afile").write_text("x")
    for cmd, name in ((["embed", "pretrain"], "w.pt"), (["embed", "plot"], "map.png")):
        line = one_error_line(run_cli([*cmd, "--out", str(bare_project / "afile" / name)], bare_project), 2)
        assert f"{bare_project / 'afile'} is a file, not a folder" in line, line
        # the recording is missing: had the command gone on, it would have stopped on that (exit 3) instead
    line = one_error_line(run_cli(["embed", "plot", "--out", str(bare_project)], bare_project), 2)
    assert "is a directory; give a file name" in line
    proc = run_cli(["embed", "plot", "--max-points", "0"], bare_project)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "--max-points" in proc.stderr


@pytest.fixture(scope="module")
def tiny_project(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return decoded_project(tmp_path_factory.mktemp("hostile"), ("A", "B"), first_move_s=20.0, last_move_s=15.0)


def test_embed_of_scenes_whose_artifacts_are_not_built_is_exit_6_with_the_command(tiny_project: Path, tmp_path: Path) -> None:
    # the same failure as train's and export's (exit 6, README's exit-code table), not "another error" (1)
    line = one_error_line(run_cli(["embed", "plot", "--scenes", "B", "--source", "visfeat", "--out", str(tmp_path / "m.png")], tiny_project), 6)
    assert "visfeat is not built for scene(s) B" in line and "`hyperdcm-pipe run visfeat --scene B`" in line, line
    line = one_error_line(run_cli(["embed", "pretrain", "--scenes", "B", "--out", str(tmp_path / "w.pt")], tiny_project), 6)
    assert "graph is not built for scene(s) B" in line and "`hyperdcm-pipe run graph --scene B`" in line, line
    assert not (tmp_path / "m.png").exists() and not (tmp_path / "w.pt").exists()


def test_a_diverging_run_stops_instead_of_reporting_nan_weights_as_results(tiny_project: Path) -> None:
    args = ["train", "--method", "none", "--scenes", "A,B", "--epochs-per-scene", "2", "--set", "train.eval_cases=4"]
    for s in [*TINY_POLICY, "policy.lr=1e12", "policy.grad_clip_norm=1e30"]:
        args += ["--set", s]
    proc = run_cli(args, tiny_project)
    line = one_error_line(proc, 1)
    assert "the training loss became loss nan" in line and "stage 1 (A) epoch 1" in line and "lower policy.lr" in line, line
    (run,) = (tiny_project / "artifacts" / "runs").iterdir()
    assert not (run / "results.parquet").exists()  # the old code evaluated the NaN weights to SR 0.0
    assert list((run / "checkpoints").iterdir()) == []
    assert json.loads((run / "run.json").read_text())["spec"]["policy"]["lr"] == 1e12


def test_a_scene_whose_embeddings_are_all_one_point_is_warned_about() -> None:
    import numpy as np

    from training.trainer import same_embedding_warning

    origin = np.zeros((5, 4))
    warning = same_embedding_warning("A", origin, "hyp", ("project", "ball"))
    assert warning is not None and warning.startswith("WARNING scene A: all 5 training frames have the same project.ball embedding (the origin")
    one_point = np.tile([0.1, 0.0, 0.2, 0.0], (3, 1))
    assert "(one point" in (same_embedding_warning("B", one_point, "euc", ("project", "z")) or "")
    spread = origin.copy()
    spread[2, 1] = 1e-9
    assert same_embedding_warning("A", spread, "hyp", ("project", "ball")) is None
    assert same_embedding_warning("A", origin[:1], "hyp", ("project", "ball")) is None  # one frame: nothing to tell apart


@pytest.mark.slow
def test_embed_plot_of_one_scene_does_not_print_nan_as_its_separation(tiny_project: Path, tmp_path: Path) -> None:
    run_cli(["run", "project", "--scene", "A"], tiny_project, check=True)
    proc = run_cli(["embed", "plot", "--scenes", "A", "--out", str(tmp_path / "map.png")], tiny_project, check=True)
    assert "separation undefined (it compares scenes: plot two or more)" in proc.stdout, proc.stdout
    assert "nan" not in proc.stdout  # the old line read "separation Euclidean nan, Poincare nan"
    assert (tmp_path / "map.png").stat().st_size > 0


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"alpha": -1.0}, "alpha in [0, 1]"),  # trained to maximise the distance error, without a sign
        ({"grad_clip_norm": 0.0}, "grad_clip_norm must be > 0"),  # every step clipped to nothing
        ({"image_std": (0.0, 0.2, 0.2)}, "image_std must be > 0"),  # inf inputs, NaN loss
        ({"min_action_distance": 20, "max_action_distance": 5}, "min_action_distance must be below max_action_distance"),
        ({"ema_max_decay": 1.5}, "ema_max_decay in [0, 1)"),
        ({"mha_dropout": 1.0}, "mha_dropout must lie in [0, 1)"),
        ({"down_dims": ()}, "down_dims must list at least one width"),
        ({"kernel_size": 0, "mha_num_layers": 0}, "mha_num_layers=0, kernel_size=0 must be >= 1"),
        ({"mha_num_heads": 0, "n_groups": 0}, "mha_num_heads=0, n_groups=0 must be >= 1"),  # was a ZeroDivisionError
        ({"beta_schedule": "cosine"}, "beta_schedule 'cosine' is not one of"),
        ({"prediction_type": "sample"}, "only 'epsilon' is trained"),  # the loss regresses noise: sampling would misread it
    ],
)
def test_policy_settings_that_crash_the_model_or_train_nonsense_are_config_errors(change: dict[str, object], expected: str) -> None:
    from pipeline.errors import ConfigError
    from policies.nomad.config import preset

    with pytest.raises(ConfigError, match=re.escape(expected)):
        preset("cpu", **change)
    preset("cpu", dist_hidden=(), conv_channels=())  # empty ones are a linear head and no conv stage: still valid


def test_a_curvature_whose_ball_float32_cannot_hold_is_refused(bare_project: Path) -> None:
    # at c = 1e300 the project stage stored every ball point as exactly 0 (|ball| <= 1/sqrt(c) = 1e-150)
    line = one_error_line(run_cli(["run", "project", "--scene", "A", "--set", "stages.project.curvature=1e300"], bare_project), 2)
    assert "'stages.project.curvature': Input should be less than or equal to 1000000" in line, line


def _one_tiny_run(tmp_path: Path, method: str) -> tuple[Path, Path, list[str]]:
    """A two-scene project, one epoch a scene of a tiny policy trained with ``method``: (project, run folder, train args)."""
    project = decoded_project(tmp_path, ("A", "B"), first_move_s=20.0, last_move_s=15.0)
    args = ["train", "--method", method, "--scenes", "A,B", "--epochs-per-scene", "1", "--set", "train.eval_cases=4"]
    for s in TINY_POLICY:
        args += ["--set", s]
    run_cli(args, project, check=True)
    (run,) = (project / "artifacts" / "runs").iterdir()
    return project, run, args


@pytest.mark.slow
def test_a_mid_stage_checkpoint_without_its_schedule_is_refused_not_restarted(tmp_path: Path) -> None:
    import torch

    project, run, args = _one_tiny_run(tmp_path, "none")
    latest = run / "checkpoints" / "latest.pt"
    state = torch.load(latest, weights_only=True)
    # what an older or hand-edited checkpoint looks like: inside stage 2, its LR schedule missing
    state["position"].update(stage=1, epoch=1, stage_done=False)
    state["lr_scheduler"] = None
    torch.save(state, latest)
    for name in ("results.parquet", "results.json", "predictions.parquet"):
        (run / name).unlink()
    line = one_error_line(run_cli(args, project), 4)
    # the old code trained stage 2 again from its first epoch on top of the mid-stage weights, and exited 0
    assert line.startswith(f"error: {latest}: not a checkpoint this version can use") and "holds no LR schedule" in line, line
    if (run / "results.parquet").exists():  # stage 1's rows come back from its stage checkpoint before the refusal
        assert set(pq.read_table(run / "results.parquet").column("stage").to_pylist()) == {1}


@pytest.mark.slow
def test_memory_show_without_latest_pt_reads_the_newest_stage_checkpoint(tmp_path: Path) -> None:
    """A latest.pt moved away (the advice for a damaged one): train resumed from the stage checkpoints,
    while `memory show` said "no checkpoint yet"."""
    project, run, args = _one_tiny_run(tmp_path, "tiny-er")
    with_latest = json.loads(run_cli(["memory", "show", run.name, "--format", "json"], project, check=True).stdout)
    (run / "checkpoints" / "latest.pt").rename(tmp_path / "latest.pt")
    proc = run_cli(["memory", "show", run.name], project, check=True)
    assert "checkpoint stage-02-B.pt" in proc.stdout, proc.stdout
    assert json.loads(run_cli(["memory", "show", run.name, "--format", "json"], project, check=True).stdout) == with_latest
    line = one_error_line(run_cli(["memory", "show", run.name, "--stage", "3"], project), 1)
    assert "no checkpoint for stage 3 (it has: stage-01-A.pt, stage-02-B.pt)" in line, line


def test_the_build_command_train_asks_for_repeats_its_stage_overrides(tiny_project: Path) -> None:
    """`train --set decode.rate_hz=2` said to run `run extract --scene A,B`, which builds the default config's
    entries: the same two stayed missing however often the user ran it."""
    args = ["train", "--method", "none", "--scenes", "A", "--epochs-per-scene", "1", "--set", "decode.rate_hz=2"]
    proc = run_cli(args, tiny_project)
    line = one_error_line(proc, 6)
    command = line[line.index("`") + 1 : line.rindex("`")]
    assert command == "hyperdcm-pipe run extract --scene A --set decode.rate_hz=2", line
    run_cli(command.split()[1:], tiny_project, check=True)
    again = run_cli(["run", "decode", "--scene", "A", "--set", "decode.rate_hz=2", "--dry-run", "--format", "json"], tiny_project, check=True)
    assert json.loads(again.stdout)["misses"] == 0, again.stdout


def test_the_embedding_figure_of_one_scene_titles_its_separation_undefined() -> None:
    import numpy as np

    from reporting.embeddings import EmbeddingSet, ScenePoints
    from reporting.figures import embedding_map

    rng = np.random.default_rng(0)
    z = rng.normal(size=(20, 8))
    ball = 0.3 * z / np.linalg.norm(z, axis=1, keepdims=True)
    drawn = embedding_map(EmbeddingSet({"A": ScenePoints("A", z, ball, 0)}, 1.0, []))
    titles = [ax.get_title() for ax in drawn.fig.axes[:2]]
    assert all("undefined (one scene or one point)" in t and "nan" not in t for t in titles), titles
