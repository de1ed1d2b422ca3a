from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "cli.app"]


#: Test files that take a minute or more. `make test` hands whole files to its
#: workers in collection order (pytest-xdist's loadfile), so these start first and
#: no worker begins one while the other sits idle at the end.
LONGEST_FILES = (
    "test_study_demo.py",
    "test_ddp.py",
    "test_training_integration.py",
    "test_train_hostile.py",
    "test_ray_worker_deaths.py",
    "test_ray_executor.py",
    "test_store_s3.py",
    "test_online_learned.py",
    "test_ddp_robustness.py",
    "test_experiment_logging.py",
    "test_training_results_recovery.py",
    "test_zero_test_cases.py",
    "test_determinism_threads.py",
    "test_export.py",
    "test_report.py",
    "test_study_report_hostile.py",
    "test_cli_hostile.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: other files keep their order


@pytest.fixture(autouse=True)
def _isolated_state(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    # The digest state table and any env-selected store must never leak between tests.
    monkeypatch.setenv("HYPERDCM_STATE_DIR", str(tmp_path_factory.mktemp("state")))
    monkeypatch.delenv("HYPERDCM_ARTIFACTS", raising=False)
    monkeypatch.delenv("HYPERDCM_CONFIG", raising=False)


#: `--set` overrides that shrink the cpu preset to a policy trained in seconds (training tests)
TINY_POLICY = [
    "policy.image_size=[16,16]",
    "policy.conv_channels=[8,16]",
    "policy.encoding_size=16",
    "policy.mha_num_layers=1",
    "policy.mha_ff_dim=32",
    "policy.down_dims=[8,16,32]",
    "policy.diffusion_step_embed_dim=8",
    "policy.dist_hidden=[8]",
    "policy.batch_size=16",
]


def cli_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("HYPERDCM_DEBUG", "1")  # a failing CLI call shows its whole traceback in the test report
    env.update(extra)
    return env


def kill_cli_when(args: list[str], cwd: Path, marker: str, deadline_s: float = 180) -> list[str]:
    """Start the CLI, SIGKILL its whole process group once a line contains ``marker``; the lines so far."""
    import signal
    import time

    proc = subprocess.Popen(
        [*CLI, *args], cwd=cwd, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    lines: list[str] = []
    deadline = time.monotonic() + deadline_s
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line)
        if marker in line:
            os.killpg(proc.pid, signal.SIGKILL)
            break
        assert time.monotonic() < deadline, "".join(lines)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, f"the CLI ended before {marker!r}:\n" + "".join(lines)
    return lines


def run_cli(args: list[str], cwd: Path, check: bool = False, **env: str) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([*CLI, *args], cwd=cwd, env=cli_env(**env), capture_output=True, text=True, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"{args} exited {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}")
    return proc


def decoded_project(root: Path, scenes: tuple[str, ...], first_move_s: float, last_move_s: float) -> Path:
    """A project of one small synthetic MCAP per scene (scene i drives ``first_move_s + 5 i`` s, stops, drives
    ``last_move_s`` s), decoded: what a training test needs and nothing more."""
    from tests.fixtures.recordings import make_scene, write_mcap

    for i, s in enumerate(scenes):
        phases = (("move", first_move_s + 5 * i), ("stop", 2.0), ("move", last_move_s))
        write_mcap(root / "data" / f"{s}.mcap", make_scene(phases=phases, width=64, height=48))
    tables = "".join(f'[scenes.{s}]\nrecordings = ["data/{s}.mcap"]\n' for s in scenes)
    (root / "hyperdcm.toml").write_text(f'[project]\nname = "t"\n[store]\npath = "artifacts"\n{tables}[stages.decode]\nsegment_frames = 40\n')
    run_cli(["run", "decode", "--scene", ",".join(scenes)], root, check=True)
    return root


TOY_CONFIG = """\
[project]
name = "toy"
plugins = ["tests.toy_stages"]

[scenes.A]
recordings = ["data/a.txt"]

[scenes.B]
recordings = ["data/b1.txt", "data/b2.txt"]

[stages.squares]
offset = 1
"""


@pytest.fixture
def toy_project(tmp_path: Path) -> Path:
    """A project with three toy stages and two scenes (B has two recordings)."""
    data = tmp_path / "data"
    data.mkdir()
    (data / "a.txt").write_text("\n".join(str(i) for i in range(100)))
    (data / "b1.txt").write_text("\n".join(str(i) for i in range(7)))
    (data / "b2.txt").write_text("\n".join(str(-i) for i in range(9)))
    (tmp_path / "hyperdcm.toml").write_text(TOY_CONFIG)
    return tmp_path


@pytest.fixture
def toy_runner(toy_project: Path) -> Callable[..., object]:
    from pipeline.config import load_config
    from pipeline.registry import load_registry
    from pipeline.runner import make_runner
    from stages import default_registry

    def make(overrides: tuple[str, ...] = ()):  # type: ignore[no-untyped-def]
        registry = load_registry(default_registry(), ["tests.toy_stages"])
        cfg = load_config(toy_project / "hyperdcm.toml", overrides, registry.names)
        return make_runner(cfg, registry)

    return make


def load_benchmark(name: str) -> ModuleType:
    """The script ``benchmarks/<name>.py`` as a module (benchmarks are scripts, not a package), for testing its helpers."""
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
