"""Data-parallel training when the launcher or the environment goes wrong.

(a) `train --nproc N` killed alone (SIGKILL/SIGTERM of the launcher, not of
    its process group) takes its ranks with it, also when it was started in
    the background of a script (`train --nproc 2 &`: SIGINT ignored, so
    torch's parent-death SIGINT does not reach the ranks): they would
    otherwise go on writing the run's checkpoints after the training lock
    went with the launcher, next to the rerun that resumes the run.
(b) torchrun's variables set partially (RANK without WORLD_SIZE, ...) or
    without MASTER_ADDR/MASTER_PORT are a one-line error, not a silent
    single-process run or a torch traceback.
(c) Under torchrun rank 0 holds the run's training lock: a second job (or a
    `train` or a study) training the same run is refused on every rank
    before any of them reads a checkpoint.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from pipeline.errors import ConfigError
from tests.conftest import REPO, cli_env


def _sleeping_rank(dist: Any, root: str) -> None:
    (Path(root) / f"rank-{dist.rank}.pid").write_text(str(os.getpid()))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        time.sleep(0.2)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc to see the ranks")
@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_ranks_end_with_a_killed_launcher(tmp_path: Path, sig: signal.Signals) -> None:
    script = (
        "import sys\n"
        "from training.distributed import launch\n"
        "from tests.test_ddp_robustness import _sleeping_rank\n"
        "launch(_sleeping_rank, 2, sys.argv[1], 'cpu')\n"
    )
    scratch = tmp_path / "tmpdir"  # the launcher's TMPDIR: its rendezvous folder goes there
    scratch.mkdir()
    # what `hyperdcm-pipe train --nproc 2 &` in a shell script gets: SIGINT ignored, inherited by the ranks
    launcher = subprocess.Popen(
        [sys.executable, "-c", script, str(tmp_path)], cwd=REPO, env={**cli_env(), "TMPDIR": str(scratch)},
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )  # fmt: skip
    pids: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while len(pids) < 2:
            assert launcher.poll() is None, "the launcher ended before its ranks started"
            assert time.monotonic() < deadline, "the ranks did not start"
            time.sleep(0.2)
            pids = [int(p.read_text()) for p in sorted(tmp_path.glob("rank-*.pid")) if p.read_text()]
        launcher.send_signal(sig)
        launcher.wait(timeout=30)
        deadline = time.monotonic() + 15
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(p) for p in pids), f"ranks {pids} outlived their launcher (killed by {sig.name})"
        assert not list(scratch.glob("hyperdcm-ddp-*")), "the killed launcher's rendezvous folder was left behind"
    finally:
        if launcher.poll() is None:
            launcher.kill()
        for p in pids:
            if _alive(p):
                os.kill(p, signal.SIGKILL)


# ---- torchrun's environment ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("env", "message"),
    [
        ({"RANK": "1"}, "RANK=1 is set but not WORLD_SIZE, LOCAL_RANK"),
        ({"RANK": "0", "WORLD_SIZE": "2"}, "RANK=0, WORLD_SIZE=2 is set but not LOCAL_RANK"),
        ({"LOCAL_RANK": "0"}, "LOCAL_RANK=0 is set but not RANK, WORLD_SIZE"),
        ({"RANK": "2", "WORLD_SIZE": "2", "LOCAL_RANK": "0"}, "need WORLD_SIZE >= 1, 0 <= RANK < WORLD_SIZE"),
        ({"RANK": "0", "WORLD_SIZE": "2", "LOCAL_RANK": "0"}, "WORLD_SIZE=2 but MASTER_ADDR and MASTER_PORT are not set"),
        ({"RANK": "0", "WORLD_SIZE": "2", "LOCAL_RANK": "0", "MASTER_ADDR": "127.0.0.1"}, "WORLD_SIZE=2 but MASTER_PORT is not set"),
    ],
)
def test_partial_torchrun_environment_is_a_config_error(monkeypatch: pytest.MonkeyPatch, env: dict[str, str], message: str) -> None:
    from training.distributed import torchrun_env

    for v in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(v, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(ConfigError) as err:
        torchrun_env()
    assert message in str(err.value), str(err.value)
    assert err.value.exit_code == 2


def test_complete_torchrun_environment_is_a_rank(monkeypatch: pytest.MonkeyPatch) -> None:
    from training.distributed import TorchrunEnv, torchrun_env

    for v in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(v, raising=False)
    assert torchrun_env() is None
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "1")
    monkeypatch.setenv("LOCAL_RANK", "0")
    assert torchrun_env() == TorchrunEnv(0, 1, 0)  # one rank needs no rendezvous address
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", "29500")
    assert torchrun_env() == TorchrunEnv(1, 2, 0)


def test_train_with_rank_but_no_world_size_stops_with_one_line(toy_project: Path) -> None:
    """Before: every process a launcher started this way trained the whole run in one process, exit 0."""
    proc = subprocess.run(
        [sys.executable, "-m", "cli.app", "train", "--method", "none"], cwd=toy_project, env=cli_env(RANK="1", HYPERDCM_DEBUG="0"),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: RANK=1 is set but not WORLD_SIZE, LOCAL_RANK"), proc.stderr


# ---- the training lock under torchrun ----------------------------------------------------------

SCENES = ("A", "B")


def _train_args() -> list[str]:
    from tests.conftest import TINY_POLICY

    args = ["train", "--method", "none", "--scenes", ",".join(SCENES), "--epochs-per-scene", "1", "--set", "train.eval_cases=4"]
    for s in TINY_POLICY:
        args += ["--set", s]
    return args


@pytest.fixture(scope="module")
def decoded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.conftest import decoded_project

    return decoded_project(tmp_path_factory.mktemp("torchrun"), SCENES, first_move_s=20.0, last_move_s=15.0)


def _run_dir(root: Path) -> Any:
    from cli.session import Session
    from training.launch import plan_run, split_overrides

    args = _train_args()
    train_over, _ = split_overrides([args[i + 1] for i, a in enumerate(args) if a == "--set"])
    session = Session(config_path=root / "hyperdcm.toml")
    return plan_run(session.runner(), "none", list(SCENES), "cpu", 1, 0, train_over).run_dir


def _torchrun(root: Path, world: int = 2) -> list[subprocess.CompletedProcess[str]]:
    """The ranks torchrun would start: the command with RANK/WORLD_SIZE/LOCAL_RANK/MASTER_* set."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "cli.app", *_train_args()], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env=cli_env(RANK=str(r), WORLD_SIZE=str(world), LOCAL_RANK=str(r), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), HYPERDCM_DEBUG="0"),
        )  # fmt: skip
        for r in range(world)
    ]
    done = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=300)
            done.append(subprocess.CompletedProcess(p.args, p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return done


@pytest.mark.slow
def test_torchrun_ranks_refuse_a_run_another_process_trains(decoded: Path) -> None:
    """Before: the torchrun ranks took no training lock and trained the run next to its holder."""
    run_dir = _run_dir(decoded)
    with run_dir.training_lock("flock"):  # what `train`, a study's job or another torchrun job holds while it trains
        ranks = _torchrun(decoded)
    for r, proc in enumerate(ranks):
        assert proc.returncode != 0, (r, proc.stdout, proc.stderr)
        last = proc.stderr.strip().splitlines()[-1]
        assert last.startswith(f"error: training rank {r} of 2: run {run_dir.run_id}: another process is training it"), proc.stderr
    assert not run_dir.results_parquet.exists()
    assert not list(run_dir.checkpoints.glob("*")), list(run_dir.checkpoints.glob("*"))

    ranks = _torchrun(decoded)  # the lock is free now: the same job trains the run
    for proc in ranks:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    import pyarrow.parquet as pq

    assert {row["stage"] for row in pq.read_table(run_dir.results_parquet).to_pylist()} == {1, 2}
    assert not run_dir.training_lock("flock").held_by_other()  # rank 0 let it go
