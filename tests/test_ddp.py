"""Data-parallel training (`train --nproc N`, training/distributed.py) against a single process.

Two gloo ranks on the CPU; tiny policy (``TINY_POLICY``, ``mha_dropout=0``:
dropout masks cannot match across per-rank batch shapes) over two tiny
simulator scenes built once for the module.

(a) The sharded loss: the mean of the ranks' DDP gradients -- policy loss,
    an LwF distillation and an EWC penalty, with uneven shards and a
    padded rank -- is the single-process gradient (relative L2 error < 1e-4).
(b) `hyp`, 2 ranks vs 1 process, same arguments (same run id): equal SR,
    metrics within 1 %, weights within the stated tolerance; the trace shows
    both ranks trained on the same global batches and replay draws (those of
    the single process) and split them exactly; the run directory holds the
    same files, none half-written.
(c) A 2-rank run killed mid-stage resumes single-process, and a killed
    single-process run resumes with 2 ranks; both end within tolerance of
    the uninterrupted run.
(d) `ewc`, 2 ranks vs 1 process (the Fisher computed on rank 0 after stage 1
    and broadcast for stage 2's penalty): within tolerance; every checkpoint
    and results write came from rank 0, once.
(e) One clear error line: `--nproc 0`, `--nproc 2 --device cuda` without
    CUDA, and a rank that fails while its peer waits in a collective.

Tolerance (all lr 1e-4, a few dozen optimizer steps): the whole model's and the EMA's
relative L2 distance to the single-process weights < 5e-4 (measured ~9e-5;
`--threads 2` against `--threads 1` in one process moves them as much), and
every weight within 1e-4 relative + 20 lr absolute: Adam turns the rounding
noise in the gradient of a weight whose true gradient is ~0 into steps of up
to lr in a random direction.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.conftest import TINY_POLICY, cli_env, kill_cli_when
from training.run_dir import RunDir

SCENES = ["A", "B"]
LR = 1e-4
EPOCHS = 3
COMMON = TINY_POLICY + [
    "policy.mha_dropout=0",
    f"policy.lr={LR}",
    "train.eval_cases=24",
    "train.success_delta=12",  # SR well away from 0 and 100 for this barely trained policy
    "train.checkpoint_every_epochs=1",
    "method.memory_size=64",
    "method.clusters=4",
]
COST_COLUMNS = {"stage_seconds", "eval_seconds", "hook_seconds"}
WEIGHT_RELNORM = 5e-4
# metrics go through 10 sampled denoising steps of a barely trained policy, which turn the
# ~1e-4 weight differences into up to ~0.4 % (measured on uc_action_mse)
METRIC_RTOL = 1e-2
WEIGHT_RTOL, WEIGHT_ATOL = 1e-4, 20 * LR


def train_args(method: str) -> list[str]:
    args = ["train", "--method", method, "--scenes", ",".join(SCENES), "--epochs-per-scene", str(EPOCHS), "--seed", "1"]
    for s in COMMON:
        args += ["--set", s]
    return args


def cli(args: list[str], cwd: Path, timeout: float = 240, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cli.app", *args], cwd=cwd, env=cli_env(**env), capture_output=True, text=True, timeout=timeout)


def run_dir_of(stdout: str) -> Path:
    line = next(l for l in stdout.splitlines() if l.startswith("run "))
    return Path(line.split()[3])


@pytest.fixture(scope="module")
def project(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sim.config import SimConfig
    from sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("ddp_project")
    generate_dataset(root / "data", SCENES, seed=3, config=SimConfig(trajectories_per_scene=4, recordings_per_scene=1, workers=1))
    scenes = "".join(f'[scenes.{s}]\nrecordings = ["data/{s}/*.mcap"]\n\n' for s in SCENES)
    (root / "hyperdcm.toml").write_text(f'[project]\nname = "ddp"\n\n[store]\npath = "artifacts"\n\n{scenes}')
    built = cli(["run", "project", "--scene", "A,B"], root)
    assert built.returncode == 0, built.stderr
    return root


@pytest.fixture(scope="module")
def steps(project: Path) -> int:
    return expected_steps(project)


@pytest.fixture(scope="module")
def single_hyp(project: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The uninterrupted single-process `hyp` run, moved out of the store (its id stays free)."""
    trace = tmp_path_factory.mktemp("trace_single")
    done = cli(train_args("hyp"), project, HYPERDCM_TRAIN_TRACE=str(trace))
    assert done.returncode == 0, done.stdout + done.stderr
    run = run_dir_of(done.stdout)
    kept = tmp_path_factory.mktemp("single_hyp") / run.name
    shutil.move(str(run), kept)
    return {"run_id": run.name, "dir": kept, "trace": read_trace(trace / "rank-0.jsonl")}


# ---- helpers ------------------------------------------------------------------------------


def read_trace(path: Path) -> list[dict[str, Any]]:
    return [json.loads(l) for l in path.read_text().splitlines()]


def results(run: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    return pq.read_table(run / "results.parquet").to_pylist()


def assert_results_match(got: list[dict[str, Any]], ref: list[dict[str, Any]]) -> None:
    assert [(r["stage"], r["eval_scene"]) for r in got] == [(r["stage"], r["eval_scene"]) for r in ref]
    for a, b in zip(got, ref):
        one_case = 100.0 / b["n_cases"]
        assert abs(a["sr"] - b["sr"]) <= one_case + 1e-9, (a, b)
        for k, v in b.items():
            if k in COST_COLUMNS or k == "sr":
                continue
            if isinstance(v, float):
                assert a[k] == pytest.approx(v, rel=METRIC_RTOL, abs=1e-6), (k, a[k], v)
            else:
                assert a[k] == v, k


def expected_steps(project: Path) -> int:
    """Optimizer steps a 2-scene run takes: epochs x sum over scenes of ceil(train anchors / batch).

    Counted from the frames artifacts themselves: an anchor is a train frame with
    ``context_size`` frames before it and ``len_traj_pred`` after it in its trajectory.
    """
    from pipeline.config import load_config
    from pipeline.runner import make_runner
    from policies.nomad.config import preset
    from stages import default_registry
    from training.data import resolve_inputs

    registry = default_registry()
    runner = make_runner(load_config(project / "hyperdcm.toml", (), registry.names), registry)
    cfg = preset("cpu")
    batch = int(next(s.split("=")[1] for s in TINY_POLICY if s.startswith("policy.batch_size=")))
    total = 0
    for inputs in resolve_inputs(runner, SCENES, None).values():
        anchors = 0
        for entry in inputs.frames:
            t = entry.read(["recording", "trajectory", "split"])
            for (rec, traj, split), n in Counter(zip(*(t.column(c).to_pylist() for c in ("recording", "trajectory", "split")))).items():
                if split == "train":
                    anchors += max(0, n - cfg.context_size - cfg.len_traj_pred)
        total += EPOCHS * math.ceil(anchors / batch)
    assert total > EPOCHS * len(SCENES)  # the fixture has more than one batch per scene
    return total


def assert_weights_match(got: Path, ref: Path, steps: int) -> None:
    a = torch.load(got / "checkpoints" / "latest.pt", weights_only=True)
    b = torch.load(ref / "checkpoints" / "latest.pt", weights_only=True)
    assert a["position"]["global_step"] == b["position"]["global_step"] == steps
    for name, x, y in (
        ("model", list(a["model"].values()), list(b["model"].values())),
        ("ema", a["ema"]["shadow_params"], b["ema"]["shadow_params"]),
    ):
        xs, ys = torch.cat([t.flatten().double() for t in x]), torch.cat([t.flatten().double() for t in y])
        rel = float((xs - ys).norm() / ys.norm())
        assert rel < WEIGHT_RELNORM, (name, rel)
        assert torch.allclose(xs, ys, rtol=WEIGHT_RTOL, atol=WEIGHT_ATOL), (name, float((xs - ys).abs().max()))


def run_files(run: Path) -> set[str]:
    """The run's files, less the training lock (it stays, empty: removing a flock file on release races)."""
    lock = RunDir(run).training_lock_path
    return {str(p.relative_to(run)) for p in run.rglob("*") if p.is_file() and p != lock}


def kill_during(args: list[str], cwd: Path, marker: str) -> str:
    """Start the CLI, SIGKILL its whole process group once ``marker`` is printed; the output so far."""
    return "".join(kill_cli_when(args, cwd, marker))


# ---- (a) the sharded loss ----------------------------------------------------------------------


def _tiny_cfg():  # type: ignore[no-untyped-def]
    from policies.nomad.config import preset

    return preset(
        "cpu", image_size=(16, 16), conv_channels=(8, 16), encoding_size=16, mha_num_layers=1, mha_ff_dim=32,
        down_dims=(8, 16, 32), diffusion_step_embed_dim=8, dist_hidden=(8,), mha_dropout=0.0,
    )


def _global_batch(b: int, seed: int):  # type: ignore[no-untyped-def]
    from policies.nomad.batch import NomadBatch

    g = torch.Generator().manual_seed(seed)
    return NomadBatch(
        obs=torch.randn(b, 4, 3, 16, 16, generator=g),
        goal=torch.randn(b, 3, 16, 16, generator=g),
        actions=torch.randn(b, 8, 2, generator=g),
        distance=torch.randint(0, 20, (b,), generator=g).float(),
        action_mask=(torch.rand(b, generator=g) < 0.7).float(),
        goal_mask=torch.rand(b, generator=g) < 0.5,
    )


def _step_gradient(model: torch.nn.Module, train_model: torch.nn.Module, teacher: torch.nn.Module, batch: Any, shard: Any, cfg: Any) -> torch.Tensor:
    from continual.ewc import ewc_penalty
    from continual.lwf import distillation_loss
    from policies.nomad.diffusion import NomadDiffusion

    model.zero_grad(set_to_none=True)
    out = NomadDiffusion(cfg).loss(train_model, batch, torch.Generator().manual_seed(9), shard)
    params = [p for p in model.parameters()]
    fisher = [torch.full_like(p, 1e-3) for p in params]
    anchor = [p.detach() + 0.01 for p in params]
    loss = out.total + distillation_loss(teacher, out, batch) + ewc_penalty(params, fisher, anchor, 10.0)
    loss.backward()
    return torch.cat([p.grad.flatten() for p in params]).clone()


def _gradient_rank(dist: Any, out_dir: str) -> None:
    """Each rank: DDP gradient of its shard for several global batch sizes; rank 0 also the reference."""
    from continual.lwf import freeze
    from policies.nomad.batch import NomadBatch
    from policies.nomad.model import NomadPolicy

    torch.set_num_threads(1)
    cfg = _tiny_cfg()
    torch.manual_seed(0)
    model = NomadPolicy(cfg).train()
    teacher = freeze(model)
    with torch.no_grad():
        for p in teacher.parameters():
            p.add_(0.02)
    train_model = dist.wrap(model)
    found: dict[str, torch.Tensor] = {}
    for b in (23, 1):  # uneven shards (12 + 11); a global batch of 1 leaves rank 0 padded
        full = _global_batch(b, seed=b)
        samples = np.zeros(b, dtype=[("action_mask", bool)])
        samples["action_mask"] = full.action_mask.numpy() > 0
        rows, shard = dist.shard_batch(samples, full.goal_mask.numpy())
        part = NomadBatch(*(getattr(full, f)[rows] for f in ("obs", "goal", "actions", "distance", "action_mask", "goal_mask")))
        found[f"ddp-{b}"] = _step_gradient(model, train_model, teacher, part, shard, cfg)
        found[f"padded-{b}"] = torch.tensor(shard.padded)
        if dist.is_main:
            torch.manual_seed(0)
            ref = NomadPolicy(cfg).train()
            found[f"ref-{b}"] = _step_gradient(ref, ref, teacher, full, None, cfg)
    torch.save(found, Path(out_dir) / f"grad-{dist.rank}.pt")


def test_sharded_ddp_gradient_is_the_single_process_gradient(tmp_path: Path) -> None:
    from training.distributed import launch

    launch(_gradient_rank, 2, str(tmp_path), "cpu")
    r0, r1 = (torch.load(tmp_path / f"grad-{r}.pt", weights_only=True) for r in (0, 1))
    assert bool(r0["padded-1"]) and not bool(r1["padded-1"]) and not bool(r0["padded-23"])
    for b in (23, 1):
        ref = r0[f"ref-{b}"]
        assert torch.equal(r0[f"ddp-{b}"], r1[f"ddp-{b}"])  # all-reduced: identical on both ranks
        rel = float((r0[f"ddp-{b}"] - ref).norm() / ref.norm())
        assert rel < 1e-4, (b, rel)


# ---- (b) hyp: 2 ranks vs 1 process -----------------------------------------------------------------


@pytest.mark.slow
def test_hyp_on_two_ranks_matches_single_process(
    project: Path, single_hyp: dict[str, Any], steps: int, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    done = cli([*train_args("hyp"), "--nproc", "2"], project, HYPERDCM_TRAIN_TRACE=str(tmp_path))
    assert done.returncode == 0, done.stdout + done.stderr
    run = run_dir_of(done.stdout)
    request.addfinalizer(lambda: shutil.rmtree(run, ignore_errors=True))  # the resume test below trains this run id anew
    assert run.name == single_hyp["run_id"]  # --nproc is not part of the run id
    assert "(2 processes, gloo)" in done.stdout and "Drop = SR(1~A) - SR(1~B)" in done.stdout
    assert done.stdout.count("stage 1/2 (A) epoch 1/3") == 1  # rank 0 alone reports progress
    assert "Traceback" not in done.stderr

    assert_results_match(results(run), results(single_hyp["dir"]))
    assert_weights_match(run, single_hyp["dir"], steps)
    assert sum({r["stage"]: r["stage_steps"] for r in results(run)}.values()) == steps

    # the same global batches and replay draws on both ranks, and the single process's; rows split them
    t0, t1 = (read_trace(tmp_path / f"rank-{r}.jsonl") for r in (0, 1))
    ref = single_hyp["trace"]
    assert len(t0) == len(t1) == len(ref) == steps
    replayed = 0
    for a, b, s in zip(t0, t1, ref):
        assert a["step"] == b["step"] == s["step"]
        assert a["batch"] == b["batch"] == s["batch"] and a["replay"] == b["replay"] == s["replay"]
        assert a["goal_mask"] == b["goal_mask"] == s["goal_mask"]
        replayed += a["replay"] is not None
        n = a["size"]
        assert a["rows"] == [0, n // 2] and b["rows"] == [n // 2, n]
    assert replayed == steps - 1  # all but the run's first step, when the memory is still empty

    # only whole files, and the same ones as the single-process run
    assert run_files(run) == run_files(single_hyp["dir"])
    assert run_files(run) == {
        "run.json", "results.parquet", "results.json", "predictions.parquet", "machine.json",
        "checkpoints/latest.pt", "checkpoints/stage-01-A.pt", "checkpoints/stage-02-B.pt",
    }


# ---- (c) resume across process counts -----------------------------------------------------------------


@pytest.mark.slow
def test_resume_across_process_counts(project: Path, single_hyp: dict[str, Any], steps: int) -> None:
    ref = single_hyp["dir"]
    for first, then in ((["--nproc", "2"], []), ([], ["--nproc", "2"])):
        out = kill_during([*train_args("hyp"), *first], project, "stage 2/2 (B) epoch 2/3")
        run = run_dir_of(out)
        assert run.name == single_hyp["run_id"]
        assert {r["stage"] for r in results(run)} == {1}
        resumed = cli([*train_args("hyp"), *then], project)
        assert resumed.returncode == 0, resumed.stdout + resumed.stderr
        assert f"resuming {run.name} from latest.pt: stage 2 (B) at epoch" in resumed.stdout, (first, resumed.stdout)
        assert "stage 1/2" not in resumed.stdout
        assert_results_match(results(run), results(ref))
        assert_weights_match(run, ref, steps)
        shutil.rmtree(run)


# ---- (d) ewc on 2 ranks; who writes ------------------------------------------------------------------------


def _spy_rank(dist: Any, payload: tuple[Any, str]) -> None:
    """`cli.train.train_rank` with every checkpoint / results / predictions write logged with its rank."""
    import training.trainer as trainer_module
    from cli.train import train_rank
    from training.predictions import PredictionsTable
    from training.results import ResultsTable

    request, log_path = payload

    def note(what: str) -> None:
        with open(log_path, "a") as f:
            f.write(f"{dist.rank} {what}\n")

    save, write, add = trainer_module.save_checkpoint, ResultsTable._write, PredictionsTable.add_stage

    def spy_save(directory: Path, payload: dict[str, Any], stage_name: str | None = None) -> Path:
        note(f"checkpoint {stage_name or 'latest'} {payload['position']['stage']} {payload['position']['epoch']}")
        return save(directory, payload, stage_name)

    def spy_write(self: Any) -> None:
        note(f"results {sorted(self.stages_done())}")
        write(self)

    def spy_add(self: Any, stage: int, rows: list[dict[str, Any]]) -> None:
        note(f"predictions {stage}")
        add(self, stage, rows)

    trainer_module.save_checkpoint = spy_save  # type: ignore[assignment]
    ResultsTable._write = spy_write  # type: ignore[method-assign]
    PredictionsTable.add_stage = spy_add  # type: ignore[method-assign]
    train_rank(dist, request)


@pytest.mark.slow
def test_ewc_on_two_ranks_matches_single_process_and_only_rank0_writes(project: Path, steps: int, tmp_path: Path) -> None:
    from cli.train import TrainRequest
    from training.distributed import launch
    from training.launch import split_overrides

    ref = cli(train_args("ewc"), project)
    assert ref.returncode == 0, ref.stdout + ref.stderr
    ref_run = run_dir_of(ref.stdout)
    ref_dir = tmp_path / "single" / ref_run.name
    shutil.move(str(ref_run), ref_dir)

    train_over, project_over = split_overrides(COMMON)
    request = TrainRequest(
        config_path=project / "hyperdcm.toml", artifacts=None, project_overrides=tuple(project_over), method="ewc",
        scenes=tuple(SCENES), preset="cpu", epochs_per_scene=EPOCHS, seed=1, train_overrides=train_over, threads=1,
        device="cpu", quiet=True, launched=False,  # as under torchrun: rank 0 creates the run directory
    )
    log = tmp_path / "writes.log"
    launch(_spy_rank, 2, (request, str(log)), "cpu")
    run = project / "artifacts" / "runs" / ref_dir.name
    assert_results_match(results(run), results(ref_dir))
    assert_weights_match(run, ref_dir, steps)
    a = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)["method"]
    b = torch.load(ref_dir / "checkpoints" / "latest.pt", weights_only=True)["method"]
    for key, tol in (("anchor", WEIGHT_RELNORM), ("fisher", 5e-2)):  # squared gradients: as sensitive as --threads
        x, y = torch.cat([t.flatten() for t in a[key]]), torch.cat([t.flatten() for t in b[key]])
        assert float((x - y).norm() / y.norm()) < tol, key

    writes = log.read_text().splitlines()
    assert {w.split()[0] for w in writes} == {"0"}, writes
    assert writes == [
        "0 checkpoint latest 0 1", "0 checkpoint latest 0 2", "0 checkpoint A 0 3", "0 predictions 1", "0 results [1]",
        "0 checkpoint latest 1 1", "0 checkpoint latest 1 2", "0 checkpoint B 1 3", "0 predictions 2", "0 results [1, 2]",
    ]
    # no half-written temporaries; the training lock rank 0 took (as under torchrun) stays, empty, as after `train`
    assert not [p for p in run.rglob("*") if p.name.startswith(".") and p != RunDir(run).training_lock_path]
    shutil.rmtree(run)


# ---- (e) errors ----------------------------------------------------------------------------------------------


def test_clear_errors_for_bad_nproc_and_missing_cuda(tmp_path: Path) -> None:
    # both are refused before any recording is read: a project whose recordings are not even there will do
    project = tmp_path
    scenes = "".join(f'[scenes.{s}]\nrecordings = ["data/{s}/*.mcap"]\n\n' for s in SCENES)
    (project / "hyperdcm.toml").write_text(f'[project]\nname = "ddp"\n\n[store]\npath = "artifacts"\n\n{scenes}')
    zero = cli(["train", "--method", "hyp", "--nproc", "0"], project)
    assert zero.returncode == 2
    assert zero.stderr.strip() == "error: --nproc must be >= 1 (the number of data-parallel training processes), got 0"
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    cuda = cli(["train", "--method", "hyp", "--nproc", "2", "--device", "cuda"], project)
    assert cuda.returncode == 2
    lines = cuda.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --device cuda: CUDA is not available"), cuda.stderr


def _failing_rank(dist: Any, kind: str) -> None:
    from pipeline.errors import StoreError

    if dist.rank == 1:
        time.sleep(0.5)  # rank 0 is waiting in the barrier by now
        if kind == "user":
            raise StoreError("entry abc is damaged; run `hyperdcm-pipe cache verify`")
        raise ValueError("a bug")
    dist.barrier()


def test_a_failing_rank_is_one_error(capfd: pytest.CaptureFixture[str]) -> None:
    from training.distributed import RankFailedError, launch

    with pytest.raises(RankFailedError) as info:
        launch(_failing_rank, 2, "user", "cpu")
    assert str(info.value) == "training rank 1 of 2: entry abc is damaged; run `hyperdcm-pipe cache verify`"
    assert info.value.exit_code == 4
    err = capfd.readouterr().err
    assert "Traceback" not in err and "rank 0" not in err, err

    with pytest.raises(RankFailedError) as info:
        launch(_failing_rank, 2, "bug", "cpu")
    assert str(info.value) == "training rank 1 of 2: ValueError: a bug"
    err = capfd.readouterr().err
    assert err.count("Traceback") == 1 and "the first to fail" in err, err
