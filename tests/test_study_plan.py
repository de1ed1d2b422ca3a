"""The study's plan: paired seeds, test cases for a <= 3-point binomial std, the capacity sweep's runs, variants."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from continual.registry import replay_methods, table_i_methods
from pipeline.errors import ConfigError
from reporting.statistics import binomial_std
from study.plan import CAPACITY_SWEEP, memory_size_of, study_plan
from tests.conftest import run_cli


def test_full_study_pairs_five_seeds_and_sweeps_four_sizes_besides_the_main_runs() -> None:
    plan = study_plan(seeds=5, sweep=True)
    main = plan.main_jobs()
    # every method on every seed: seed s is paired across all nine methods
    assert Counter(j.method for j in main) == {m: 5 for m in table_i_methods()}
    assert {(j.method, j.seed) for j in main} == {(m, s) for m in table_i_methods() for s in range(5)}
    cases = [int(s.split("=")[1]) for s in plan.train_sets if s.startswith("train.eval_cases=")]
    assert cases == [288] and binomial_std(cases[0]) <= 3.0 < binomial_std(256)
    sweep = plan.sweep_jobs()
    # 1280 is the Table I runs' own size: those runs are the sweep's last point, not trained twice
    assert sorted({memory_size_of(j.sets) for j in sweep}) == [c for c in CAPACITY_SWEEP if c != 1280]
    assert Counter((j.method, memory_size_of(j.sets)) for j in sweep) == {(m, c): 3 for m in replay_methods() for c in CAPACITY_SWEEP[:-1]}
    assert {j.seed for j in sweep} == {0, 1, 2} and all(j.online.episodes_per_scene == 0 for j in sweep)
    labels = [j.label for j in plan.jobs()]
    assert len(labels) == len(set(labels)) == 45 + 48
    assert "hyp[memory_size=64]/seed2" in labels
    assert study_plan(seeds=5).sweep_jobs() == []


def test_variants_have_their_own_recordings_and_simulator_settings() -> None:
    on = study_plan(structure="hierarchical", yaw_offsets=True)
    off = study_plan(structure="hierarchical", yaw_offsets=False)
    flat = study_plan(structure="flat", yaw_offsets=True)
    assert len({on.data_dir, off.data_dir, flat.data_dir}) == 3
    assert on.sim.yaw_offsets and not off.sim.yaw_offsets and flat.sim.scene_structure == "flat"
    # the closed loop deploys in the recordings' world, so it runs without the yaw offsets too
    assert on.online == off.online and off.online.episodes_per_scene > 0
    assert study_plan(closed_loop=False).online.episodes_per_scene == 0
    assert all(on.data_dir.as_posix() in s for s in on.project_sets)
    quick = study_plan(seeds=2, sweep=True, quick=True)
    assert quick.epochs_per_scene == 2 and {j.seed for j in quick.sweep_jobs()} == {0}


def test_sweep_methods_choose_which_replay_methods_the_sweep_trains() -> None:
    # the flat control's images are the hierarchical ones: only the graph-reading methods need sweeping there
    plan = study_plan(seeds=5, sweep=True, structure="flat", sweep_methods=("hyp", "euc"))
    assert plan.sweep_methods == ("euc", "hyp")  # Table I order, whatever order was asked
    sweep = plan.sweep_jobs()
    assert Counter(j.method for j in sweep) == {"euc": 3 * (len(CAPACITY_SWEEP) - 1), "hyp": 3 * (len(CAPACITY_SWEEP) - 1)}
    assert len(plan.main_jobs()) == 45  # Table I keeps every method
    with pytest.raises(ConfigError, match="sweep methods ewc: choose among the replay methods"):
        study_plan(sweep=True, sweep_methods=("hyp", "ewc"))
    with pytest.raises(ConfigError, match=r"\(none\)"):
        study_plan(sweep=True, sweep_methods=())


@pytest.mark.parametrize(
    "args, message",
    [(["--sweep", "tau"], "--sweep 'tau': choose capacity"), (["--scenes", "tree"], "choose hierarchical or flat"),
     (["--yaw-offsets", "maybe"], "choose on or off"), (["--seeds", "0"], "--seeds must be >= 1"),
     (["--sweep-methods", "hyp"], "--sweep-methods needs --sweep capacity"),
     (["--sweep", "capacity", "--sweep-methods", "hyp,none"], "sweep methods none: choose among"),
     (["--workers", "-1"], "--workers -1: give a number of processes >= 1")],
)  # fmt: skip
def test_bad_study_options_are_config_errors(tmp_path: Path, args: list[str], message: str) -> None:
    proc = run_cli(["study", *args], tmp_path)
    assert proc.returncode == 2 and message in proc.stderr
    assert not (tmp_path / "data").exists()  # nothing was simulated


@pytest.mark.parametrize(
    "args, message",
    [(["--methods", ","], "--methods: no method given"), (["--methods", ""], "--methods: no method given"),
     (["--methods", "hyp,bogus"], "--methods: unknown bogus"), (["--workers", "-2"], "--workers -2: give a number"),
     (["--seeds", "-1"], "--seeds must be >= 1")],
)  # fmt: skip
def test_bad_demo_options_are_one_line_errors_before_anything_is_written(tmp_path: Path, args: list[str], message: str) -> None:
    proc = run_cli(["demo", "--quick", *args], tmp_path)
    assert proc.returncode == 2 and message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert list(tmp_path.iterdir()) == []  # no config, no recordings


def test_protocol_settings_change_named_fields_and_refuse_unknown_or_mistyped_ones() -> None:
    from study.plan import OnlineProtocol

    base = OnlineProtocol()
    changed = base.with_settings(["success_radius_m=1.25", "episodes_per_scene=3"])
    assert (changed.success_radius_m, changed.episodes_per_scene) == (1.25, 3)
    assert changed.engine_config().success_radius_m == 1.25 and changed.episode_config().episodes_per_scene == 3
    assert base.with_settings([]) == base and changed.subgoal_radius_m == base.subgoal_radius_m
    with pytest.raises(ConfigError, match="FIELD one of episodes_per_scene"):
        base.with_settings(["radius=1"])
    with pytest.raises(ConfigError, match="episodes_per_scene takes an integer"):
        base.with_settings(["episodes_per_scene=1.5"])
    with pytest.raises(ConfigError, match="FIELD=VALUE"):
        base.with_settings(["success_radius_m"])
    with pytest.raises(ConfigError, match="success_radius_m takes a finite number"):
        base.with_settings(["success_radius_m=inf"])
    # the engine's own settings (the benchmarks' --engine), typed as --set values are
    engine = changed.engine_config(["target_waypoint=2", "slide_on_collision=true"])
    assert (engine.target_waypoint, engine.slide_on_collision, engine.success_radius_m) == (2, True, 1.25)
    assert base.engine_config() == base.engine_config([])
    with pytest.raises(ConfigError, match="unknown engine setting"):
        base.engine_config(["target_waypont=2"])
    with pytest.raises(ConfigError, match="target_waypoint 9 outside 0..7"):
        base.engine_config(["target_waypoint=9"])


def test_a_demo_trains_on_the_recordings_it_simulated_and_its_config_names_them() -> None:
    """`demo --data DIR` and `demo --quick` point every scene at the plan's own recordings, over an older config
    that reads data/sim, and a config the demo writes reads them too (`status` and `embed plot` afterwards)."""
    import tomllib

    from pipeline.template import project_template
    from stages import default_registry
    from study.plan import demo_plan, quick_plan

    for plan, folder in ((demo_plan(Path("elsewhere/sim")), "elsewhere/sim"), (quick_plan(), "data/sim-quick"), (demo_plan(), "data/sim")):
        assert plan.project_sets == tuple(f'scenes.{s}.recordings=["{Path(folder).absolute().as_posix()}/{s}/*.mcap"]' for s in plan.scenes)
        written = tomllib.loads(project_template(True, default_registry(), demo_data=plan.data_dir.as_posix()))
        assert {s: v["recordings"] for s, v in written["scenes"].items()} == {s: [f"{folder}/{s}/*.mcap"] for s in plan.scenes}


@pytest.mark.parametrize("data", ["data", "runs [2026]", 'say "hi"', "runs 😀"])
def test_the_recordings_a_study_simulates_are_the_ones_its_config_reads(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, data: str) -> None:
    """The simulator writes under --data from the working directory; the config read it from the config's own
    folder (`-c proj/hyperdcm.toml`: no file there, or older recordings), a folder name with brackets as a glob
    pattern, and one with a quote as no list at all."""
    from pipeline.config import load_config
    from study.plan import study_plan

    monkeypatch.chdir(tmp_path)  # where the command runs, and so where the simulator writes
    plan = study_plan(1, data_root=Path(data), quick=True)
    for s in plan.scenes:
        (tmp_path / plan.data_dir / s).mkdir(parents=True)
        (tmp_path / plan.data_dir / s / "rec_00.mcap").write_bytes(b"")
    (tmp_path / "proj").mkdir()
    (tmp_path / "proj" / "hyperdcm.toml").write_text('[project]\nname = "p"\n[scenes.A]\nrecordings = ["data/A/*.mcap"]\n')
    config = load_config(Path("proj/hyperdcm.toml"), plan.project_sets)
    for s in plan.scenes:
        assert [path for _, path in config.recordings(s)] == [tmp_path / plan.data_dir / s / "rec_00.mcap"]
