"""End to end: simulator -> extraction -> `train --method hyp` over 3 tiny scenes, kill, resume.

Checks the missing-artifact and bad-method errors, the checkpoints and the
results table, that a run killed mid-stage and rerun with the same arguments
resumes from its last checkpoint and ends with exactly the results of an
uninterrupted run, that a finished run is not retrained, and `memory show`.
Uses the ``cpu`` preset with tiny overrides so it fits in well under 3 minutes.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import TINY_POLICY, cli_env, kill_cli_when

# Stages this test needs; registered through the project's plugin mechanism only
# where the installation does not register them itself (``[project] plugins``).
_NEEDED = {
    "caption": "stages.caption.stage:CaptionStage",
    "triples": "stages.triples.stage:TriplesStage",
    "graph": "stages.graph.stage:GraphStage",
    "embed": "stages.embed.stage:EmbedStage",
    "project": "stages.project.stage:ProjectStage",
}


def _base_specs() -> dict[str, str]:
    from stages import STAGE_SPECS as base

    return dict(base)


STAGE_SPECS = {k: v for k, v in _NEEDED.items() if k not in _base_specs()}

SCENES = ["A", "B", "C"]
TINY = TINY_POLICY + [
    "train.eval_cases=12",
    "train.checkpoint_every_epochs=1",
    "method.memory_size=64",
    "method.clusters=4",
]
COST_COLUMNS = {"stage_seconds", "eval_seconds", "hook_seconds"}


def cli(args: list[str], cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cli.app", *args], cwd=cwd, env=cli_env(), capture_output=True, text=True, timeout=timeout)


def tmp_path_of(project: Path) -> Path:
    out = project.parent / "hostile"
    out.mkdir(exist_ok=True)
    return out


class _RunsCode:
    """Unpickled by anything but an allow-listing loader, this runs a shell command."""

    def __init__(self, cmd: str) -> None:
        self.cmd = cmd

    def __reduce__(self):  # type: ignore[no-untyped-def]
        import os

        return (os.system, (self.cmd,))


def hostile_checkpoints_are_refused(project: Path, run_id: str, ckpts: Path, scratch: Path) -> None:
    import torch

    good = (ckpts / "latest.pt").read_bytes()
    marker = scratch / "pwned"
    # a torch zip checkpoint and a bare pickle whose only object calls os.system when unpickled
    torch.save({"format": 1, "run_id": run_id, "model": _RunsCode(f"touch {marker}")}, scratch / "zip.pt")
    import pickle

    (scratch / "bare.pt").write_bytes(pickle.dumps(_RunsCode(f"touch {marker}")))
    # the right format and run, with contents of the wrong kinds
    state = torch.load(ckpts / "latest.pt", weights_only=True)
    state["position"] = {"stage": "two"}
    state["method"] = {"memory": [1, 2, 3]}
    torch.save(state, scratch / "wrong.pt")
    def unchanged() -> dict[Path, bytes]:  # the project outside the store, and the run's results
        outside_store = [p for p in project.rglob("*") if "artifacts" not in p.relative_to(project).parts]
        return {p: p.read_bytes() for p in [*outside_store, *ckpts.parent.glob("results.*")] if p.is_file()}

    outside = unchanged()
    for name in ("zip.pt", "bare.pt", "wrong.pt"):
        hostile = (scratch / name).read_bytes()
        (ckpts / "latest.pt").write_bytes(hostile)
        # `train` resumes through every hostile file; `memory show` shares its loader, so the code-running one suffices
        for args in (train_args(), ["memory", "show", run_id]) if name == "bare.pt" else (train_args(),):
            proc = cli(args, project)
            lines = proc.stderr.strip().splitlines()
            assert proc.returncode == 4, (name, args[0], proc.stdout, proc.stderr)
            assert "Traceback" not in proc.stderr and len(lines) == 1, (name, proc.stderr)
            assert lines[0].startswith(f"error: {ckpts / 'latest.pt'}: "), lines[0]
            assert "not a checkpoint this version can use" in lines[0] and "move it out of the run's checkpoints/" in lines[0]
            assert not marker.exists()  # nothing in it ran
            assert (ckpts / "latest.pt").read_bytes() == hostile  # refused, not deleted or overwritten
        assert not (ckpts / "stage-02-B.pt").exists()  # no training happened on it
    assert unchanged() == outside
    (ckpts / "latest.pt").write_bytes(good)


def train_args(epochs: int = 3) -> list[str]:
    args = ["train", "--method", "hyp", "--scenes", ",".join(SCENES), "--preset", "cpu", "--epochs-per-scene", str(epochs), "--seed", "1"]
    for s in TINY:
        args += ["--set", s]
    return args


@pytest.fixture(scope="module")
def project(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sim.config import SimConfig
    from sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("train_project")
    generate_dataset(root / "data", SCENES, seed=3, config=SimConfig(trajectories_per_scene=5, recordings_per_scene=1, workers=1))
    plugins = '["tests.test_training_integration"]' if STAGE_SPECS else "[]"
    scenes = "".join(f'[scenes.{s}]\nrecordings = ["data/{s}/*.mcap"]\n\n' for s in SCENES)
    (root / "hyperdcm.toml").write_text(f'[project]\nname = "it"\nplugins = {plugins}\n\n[store]\npath = "artifacts"\n\n{scenes}')
    return root


@pytest.mark.slow
def test_train_hyp_checkpoints_results_and_resume(project: Path) -> None:
    # ---- errors first: bad method, then missing embeddings name the exact command
    bad = cli(["train", "--method", "hyperbolic"], project)
    assert bad.returncode == 2
    assert "unknown method 'hyperbolic'; choose one of: none, ewc, si, lwf, tiny-er, visfeat, euc, hyp, joint" in bad.stderr
    built = cli(["run", "project", "--scene", "A,B"], project)
    assert built.returncode == 0, built.stderr
    missing = cli(train_args(), project)
    assert missing.returncode == 6, missing.stderr
    assert "scene C" in missing.stderr and "`hyperdcm-pipe run extract --scene C`" in missing.stderr
    assert "scene A" not in missing.stderr
    assert cli(["run", "project", "--scene", "C"], project).returncode == 0

    # ---- a run killed in the middle of stage 2 (after its first in-stage checkpoint)
    # the checkpoint after epoch 1 of stage 2 is on disk once epoch 2 is announced
    lines = kill_cli_when(train_args(), project, "stage 2/3 (B) epoch 2/3", deadline_s=150)
    run_line = next(l for l in lines if l.startswith("run "))
    run_id, run_path = run_line.split()[1], Path(run_line.split()[3])
    assert run_path == project / "artifacts" / "runs" / run_id
    ckpts = run_path / "checkpoints"
    assert (ckpts / "stage-01-A.pt").exists() and not (ckpts / "stage-02-B.pt").exists()
    # no torn checkpoint: every named file loads (a SIGKILL mid-write may leave only a temporary)
    import torch

    for named in ckpts.glob("*.pt"):
        torch.load(named, weights_only=True)
    results = json.loads((run_path / "results.json").read_text())["rows"]
    assert {r["stage"] for r in results} == {1}

    # ---- a hostile latest.pt: `train` (resuming) and `memory show` exit 4 with one line and run nothing
    hostile_checkpoints_are_refused(project, run_id, ckpts, tmp_path_of(project))

    # ---- rerun the same command: resumes at stage 2, epoch 1, and finishes
    resumed = cli(train_args(), project)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert f"resuming {run_id} from latest.pt: stage 2 (B) at epoch 1" in resumed.stdout
    assert "stage 1/3" not in resumed.stdout  # stage 1 was not retrained
    assert "Drop = SR(1~A) - SR(1~C)" in resumed.stdout
    assert not list(ckpts.glob(".*.tmp"))  # a killed writer's temporaries are gone after the resume

    import pyarrow.parquet as pq

    table = pq.read_table(run_path / "results.parquet").to_pylist()
    assert [(r["stage"], r["eval_scene"]) for r in table] == [(1, "A"), (2, "A"), (2, "B"), (3, "A"), (3, "B"), (3, "C")]
    cases: dict[str, int] = {}
    for r in table:
        assert r["method"] == "hyp" and r["seed"] == 1 and r["run_id"] == run_id
        assert 0.0 <= r["sr"] <= 100.0 and -1.0 <= r["gc_waypoint_cos"] <= 1.0 and r["gc_action_mse"] >= 0
        # eval_cases=12, fewer where a scene's test split has fewer eligible cases;
        # one fixed set of cases per scene, so the same count after every stage
        assert 0 < r["n_cases"] <= 12 and r["n_cases"] == cases.setdefault(r["eval_scene"], r["n_cases"])
        assert r["stage_steps"] > 0 and r["stage_seconds"] > 0
        assert 0 < r["memory_size"] <= 64
    steps = {r["stage"]: r["stage_steps"] for r in table}
    for st in (1, 2, 3):
        ck = torch.load(ckpts / f"stage-{st:02d}-{SCENES[st - 1]}.pt", weights_only=True)
        assert set(ck) >= {"model", "ema", "optimizer", "method", "rng", "position", "run_id"}
        pos = ck["position"]
        assert pos["stage"] == st - 1 and pos["stage_done"] and pos["epoch"] == 3
        assert pos["stage_steps"] == steps[st] and steps[st] % 3 == 0  # 3 epochs of equal length
        mem = ck["method"]["memory"]
        assert mem["num_clusters"] <= 4 and int(mem["sizes"].sum()) <= 64
        assert ck["ema"]["optimization_step"] == pos["global_step"] == sum(steps[s] for s in range(1, st + 1))

    # ---- the same command again: complete, nothing retrained
    again = cli(train_args(), project)
    assert again.returncode == 0 and "is complete" in again.stdout and "epoch" not in again.stdout

    # ---- memory show: clusters, sizes, scenes represented, centre norms
    shown = cli(["memory", "show", run_id[:8]], project)
    assert shown.returncode == 0, shown.stderr
    assert "poincare memory" in shown.stdout and "|centre|" in shown.stdout and "A:" in shown.stdout
    as_json = json.loads(cli(["memory", "show", run_id, "--format", "json", "--stage", "1"], project).stdout)
    assert as_json["stage"] == 1 and set().union(*[c["scenes"] for c in as_json["clusters"]]) == {"A"}

    # ---- an uninterrupted run of the same arguments gives the same numbers
    shutil.rmtree(run_path)
    fresh = cli(train_args(), project)
    assert fresh.returncode == 0, fresh.stderr
    again_table = pq.read_table(run_path / "results.parquet").to_pylist()
    for a, b in zip(table, again_table):
        assert {k: v for k, v in a.items() if k not in COST_COLUMNS} == {k: v for k, v in b.items() if k not in COST_COLUMNS}
