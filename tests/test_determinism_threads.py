"""One seed, one result: `train` pins torch to ``--threads`` (default 1) whatever the environment asks for.

Why this is worth a test: torch's CPU kernels sum in an order that depends on
the thread count, so a run trained with 2 threads ends with other weights
than one trained with 1 (measured on the tiny policy, 2 scenes x 2 epochs:
training loss 1.0037 against 1.0035 after stage 1, goal-conditioned waypoint
cosine 0.578 against 0.592), and the thread count is not part of the run id.
The results are only reproducible because the count is pinned: `train
--threads` defaults to 1 and a study's jobs set 1. An inherited
``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` (a cluster's job script, a
notebook) must not change it, which is what this test holds: two trainings
of one seed in two stores, one with OMP/MKL at 2, give the same
``results.parquet`` and ``predictions.parquet`` bit for bit (wall times
aside).

Not covered, and not true: the same bits on a CPU with other vector
instructions. With ``ATEN_CPU_CAPABILITY=default`` (torch's non-AVX kernels)
or ``MKL_CBWR=COMPATIBLE`` the same run ends with other losses and
predictions, so "one seed, one result" holds per CPU kind and library build.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import TINY_POLICY, cli_env

TINY = [*TINY_POLICY, "train.eval_cases=8"]


def _cli(args: list[str], cwd: Path, **env: str) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([sys.executable, "-m", "cli.app", *args], cwd=cwd, env=cli_env(**env), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{args}\n{proc.stdout}\n{proc.stderr}"
    return proc


@pytest.fixture(scope="module")
def project(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sim.config import SimConfig
    from sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("det_project")
    generate_dataset(root / "data", ["A"], seed=3, config=SimConfig(trajectories_per_scene=4, recordings_per_scene=1, workers=1))
    (root / "hyperdcm.toml").write_text('[project]\nname = "det"\n\n[store]\npath = "artifacts"\n\n[scenes.A]\nrecordings = ["data/A/*.mcap"]\n')
    _cli(["run", "decode", "--scene", "A"], root)
    return root


def _train(project: Path, name: str, **env: str) -> Path:
    """Train seed 1 of ``none`` in a copy of the project's store; the run directory."""
    store = project / f"store-{name}"
    shutil.copytree(project / "artifacts", store)
    args = ["--artifacts", str(store), "train", "--method", "none", "--scenes", "A", "--preset", "cpu", "--epochs-per-scene", "2", "--seed", "1"]
    for s in TINY:
        args += ["--set", s]
    _cli(args, project, **env)
    (run,) = (store / "runs").iterdir()
    return run


def _table(path: Path) -> list[dict[str, object]]:
    import pyarrow.parquet as pq

    # wall times are the only columns allowed to differ
    return [{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in pq.read_table(path).to_pylist()]


def test_inherited_thread_settings_do_not_change_a_run(project: Path) -> None:
    plain = _train(project, "plain", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    wide = _train(project, "wide", OMP_NUM_THREADS="2", MKL_NUM_THREADS="2")
    assert plain.name == wide.name  # the thread count is no part of the run id ...
    for f in ("results.parquet", "predictions.parquet"):
        a, b = _table(plain / f), _table(wide / f)
        assert a and a == b, f  # ... so it must not change what the run computes


def test_a_reused_worker_gives_a_job_the_result_it_has_alone(project: Path) -> None:
    """A study worker runs job after job in one process: what ran before must not leak into the next run
    (global RNGs, torch flags, caches), or the study's results would depend on its worker count."""
    import json

    import torch

    from cli.session import Session
    from training.launch import prepare

    over: dict[str, dict[str, object]] = {"policy": {}, "train": {}}
    for s in TINY:
        key, value = s.split("=", 1)
        group, name = key.split(".", 1)
        over[group][name] = json.loads(value)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as study.jobs.run_job does
    try:
        got = {}
        for name, jobs in (("alone", [("none", 1)]), ("after", [("tiny-er", 2), ("none", 1)])):
            store = project / f"store-{name}"
            shutil.copytree(project / "artifacts", store)
            session = Session(config_path=project / "hyperdcm.toml", artifacts=store, overrides=[])
            for method, seed in jobs:
                prepared = prepare(session.runner(), method, ["A"], "cpu", 2, seed, over, log=lambda m: None)
                prepared.trainer.run()
            got[name] = prepared.run_dir.path
    finally:
        torch.set_num_threads(threads)
    for f in ("results.parquet", "predictions.parquet"):
        assert _table(got["alone"] / f) == _table(got["after"] / f), f
