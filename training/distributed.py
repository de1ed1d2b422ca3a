"""Data-parallel training: the process group, rank helpers, broadcasts and the local launcher.

``hyperdcm-pipe train ... --nproc N`` (or the same command under ``torchrun
--nproc-per-node N``) trains one run with N processes and torch
DistributedDataParallel: gloo on CPU, nccl on CUDA (rank r on ``cuda:r``).
The trainer (:mod:`training.trainer`) talks to this module through a
:class:`Dist` object and a handful of calls; with one process every call is a
no-op and the trainer is exactly the single-process one.

How a step is split
-------------------
The global batch stays ``policy.batch_size`` current samples plus the replay
samples, and every rank derives it identically: goal offsets, shuffling and
goal masks come from the same (seed, stage, epoch) streams, the replay
samples are drawn on rank 0 and broadcast (:meth:`Dist.broadcast_samples`).
Each rank then computes on a contiguous slice of the global batch
(:meth:`Dist.shard_batch`); the diffusion noise and steps are drawn for the
*global* batch on every rank and sliced, and each rank's loss is its scaled
share of the global loss (:class:`policies.nomad.diffusion.BatchShard`), so
the averaged DDP gradient is the single-process gradient up to float
summation order.

What lives on rank 0
--------------------
The method's state-changing hooks (replay draws, memory insertion, the SI
path integral, the EWC Fisher, the LwF teacher: everything but
``extra_loss``) run on rank 0 only, as do the EMA, checkpoints, evaluation
and the results and predictions tables. After every scene rank 0's method
state is broadcast (:meth:`Dist.broadcast_object`) so the other ranks'
``extra_loss`` (EWC/SI penalties, LwF distillation) sees the same Fisher,
importance and teacher. Every rank reads a checkpoint itself when resuming,
so a multi-node run would need the store on a shared filesystem (untested).

What does not match a single process
------------------------------------
Float summation order (per-rank batch shapes, the all-reduce), so weights
agree to about 1e-4 relative after dozens of steps rather than bit for bit,
and an evaluation case near the success radius can flip. Dropout
(``policy.mha_dropout``) masks are drawn per rank for its own batch shape and
cannot match the single-process masks; results then agree only
statistically. ``--nproc`` is a speed setting like ``--threads``: it is not
part of the run id, and a run can be resumed with another process count
(within the same tolerance).

Errors
------
:func:`launch` spawns the ranks; a rank that fails records its error, the
others are stopped, and the caller gets one :class:`RankFailedError` naming
the first rank that failed (its traceback is printed once when the error is
not a :class:`pipeline.errors.HyperdcmError`). A spawned rank ends itself when
its launcher is gone (:func:`_exit_with_launcher`). Under torchrun, RANK,
WORLD_SIZE and LOCAL_RANK set only in part, or MASTER_ADDR/MASTER_PORT
missing, is a one-line ConfigError (:func:`torchrun_env`).

Debugging: with ``HYPERDCM_TRAIN_TRACE=DIR`` every rank (and a single
process) appends one JSON line per step to ``DIR/rank-R.jsonl``: the global
batch's sample references, the rank's rows and the replayed samples
(:class:`StepTrace`).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as tdist
from torch import nn

from pipeline.errors import ConfigError, HyperdcmError
from policies.nomad.diffusion import BatchShard

#: how long a rank waits in a collective; rank 0 evaluates each stage while the others wait
COLLECTIVE_TIMEOUT = timedelta(minutes=60)
TRACE_ENV = "HYPERDCM_TRAIN_TRACE"
_TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


class RankFailedError(HyperdcmError):
    """A rank of a data-parallel run failed; the message is the first failure, the exit code its code."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass(frozen=True)
class Dist:
    """This process's place in a data-parallel run; ``Dist()`` is a single process."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def _comm_device(self) -> torch.device:
        # nccl moves CUDA tensors only; gloo works on CPU tensors
        return self.device if self.device.type == "cuda" else torch.device("cpu")

    # ---- the model -----------------------------------------------------------------------
    def wrap(self, model: nn.Module) -> nn.Module:
        """The module the training step calls: DistributedDataParallel around ``model``, or ``model``."""
        if not self.enabled:
            return model
        from torch.nn.parallel import DistributedDataParallel

        ids = [self.device.index] if self.device.type == "cuda" else None
        # GroupNorm only: no buffer changes during training, so none need syncing per step (they are at init)
        import inspect

        newer = "forward_sync_buffers" in inspect.signature(DistributedDataParallel.__init__).parameters
        no_sync = {"forward_sync_buffers": False} if newer else {"broadcast_buffers": False}
        return DistributedDataParallel(model, device_ids=ids, **no_sync)

    # ---- batches -------------------------------------------------------------------------
    def shard_batch(self, samples: np.ndarray, goal_mask: np.ndarray) -> tuple[slice, BatchShard | None]:
        """(rows of the global batch this rank computes on, the loss's shard; None in one process)."""
        if not self.enabled:
            return slice(None), None
        n = len(samples)
        start, stop = n * self.rank // self.world, n * (self.rank + 1) // self.world
        shard = BatchShard(
            start=start,
            stop=stop,
            size=n,
            world=self.world,
            visible=float(np.count_nonzero(~np.asarray(goal_mask, dtype=bool))),
            supervised=float(np.count_nonzero(samples["action_mask"])),
        )
        return shard.rows, shard

    # ---- collectives -----------------------------------------------------------------------
    def broadcast_samples(self, samples: np.ndarray | None, dtype: np.dtype) -> np.ndarray | None:
        """Rank 0's structured array (or None) on every rank; the others pass anything (ignored)."""
        if not self.enabled:
            return samples
        dev = self._comm_device
        n = torch.tensor([-1 if samples is None else len(samples)], dtype=torch.int64, device=dev)
        tdist.broadcast(n, src=0)
        count = int(n.item())
        if count < 0:
            return None
        if count == 0:
            return np.zeros(0, dtype=dtype)
        if self.is_main:
            assert samples is not None
            raw = np.ascontiguousarray(samples, dtype=dtype).view(np.uint8).reshape(-1)
            buf = torch.from_numpy(raw.copy()).to(dev)
        else:
            buf = torch.empty(count * dtype.itemsize, dtype=torch.uint8, device=dev)
        tdist.broadcast(buf, src=0)
        return buf.cpu().numpy().view(dtype).copy()

    def broadcast_object(self, obj: Any) -> Any:
        """Rank 0's ``obj`` (picklable; tensors travel as CPU tensors) on every rank."""
        if not self.enabled:
            return obj
        box = [_to_cpu(obj) if self.is_main else None]
        tdist.broadcast_object_list(box, src=0, device=self._comm_device)
        return box[0]

    def mean(self, values: Sequence[float]) -> list[float]:
        """The mean over ranks of each value (float64)."""
        if not self.enabled:
            return list(values)
        t = torch.tensor(list(values), dtype=torch.float64, device=self._comm_device)
        tdist.all_reduce(t, op=tdist.ReduceOp.SUM)
        return (t / self.world).cpu().tolist()

    def barrier(self) -> None:
        if self.enabled:
            tdist.barrier()


SINGLE = Dist()


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


# ---- process group ------------------------------------------------------------------------


@dataclass(frozen=True)
class TorchrunEnv:
    rank: int
    world: int
    local_rank: int


def torchrun_env() -> TorchrunEnv | None:
    """The rank torchrun (or another env:// launcher) gave this process, or None when it has none.

    Some of the variables without the others is an error, not a single process: every process a
    launcher started without, say, WORLD_SIZE would otherwise train the whole run by itself.
    """
    present = [v for v in _TORCHRUN_VARS if v in os.environ]
    if not present:
        return None
    if len(present) < len(_TORCHRUN_VARS):
        missing = [v for v in _TORCHRUN_VARS if v not in os.environ]
        raise ConfigError(
            f"{', '.join(f'{v}={os.environ[v]}' for v in present)} is set but not {', '.join(missing)}: a data-parallel "
            f"launcher (torchrun) sets all of {', '.join(_TORCHRUN_VARS)}; set the others, or unset {', '.join(present)} "
            "to train in one process (or with --nproc N)"
        )
    try:
        env = TorchrunEnv(*(int(os.environ[v]) for v in _TORCHRUN_VARS))
    except ValueError:
        raise ConfigError(f"{', '.join(_TORCHRUN_VARS)} must be integers, got " + ", ".join(os.environ[v] for v in _TORCHRUN_VARS)) from None
    if env.world < 1 or not 0 <= env.rank < env.world or env.local_rank < 0:
        raise ConfigError(
            f"RANK={env.rank}, WORLD_SIZE={env.world}, LOCAL_RANK={env.local_rank}: need WORLD_SIZE >= 1, "
            "0 <= RANK < WORLD_SIZE and LOCAL_RANK >= 0"
        )
    if env.world > 1:  # the env:// rendezvous reads them; torch's own error is a traceback
        unset = [v for v in ("MASTER_ADDR", "MASTER_PORT") if not os.environ.get(v)]
        if unset:
            raise ConfigError(
                f"WORLD_SIZE={env.world} but {' and '.join(unset)} {'is' if len(unset) == 1 else 'are'} not set: the ranks meet at MASTER_ADDR:MASTER_PORT "
                "(rank 0's host and a free port); start the command with torchrun, which sets them, or set them"
            )
    return env


def check_request(nproc: int | None, device: str, env: TorchrunEnv | None = None) -> int:
    """The number of ranks for ``--nproc``/``--device`` (and torchrun's env), or a one-line error."""
    if env is not None:
        if nproc is not None and nproc != env.world:
            raise ConfigError(f"--nproc {nproc} disagrees with torchrun's WORLD_SIZE={env.world}; leave --nproc out under torchrun")
        nproc = env.world
    nproc = 1 if nproc is None else nproc
    if nproc < 1:
        raise ConfigError(f"--nproc must be >= 1 (the number of data-parallel training processes), got {nproc}")
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise ConfigError(f"--device {device!r} is not a torch device; use cpu or cuda") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch is a CPU-only build" if torch.version.cuda is None else "torch sees no GPU"
            raise ConfigError(f"--device {device}: CUDA is not available ({why}, torch {torch.__version__}); use --device cpu")
        if nproc > 1 and dev.index is not None:
            raise ConfigError(f"--nproc {nproc}: pass --device cuda without an index; rank r trains on cuda:r")
        count = torch.cuda.device_count()
        needed = env.local_rank + 1 if env is not None else nproc
        if needed > count:
            raise ConfigError(f"--nproc {nproc} --device cuda needs {needed} GPUs on this machine, it has {count}")
        if dev.index is not None and dev.index >= count:  # else "invalid device ordinal" once the model moves there
            raise ConfigError(f"--device {device}: this machine has {count} GPU(s), cuda:0 to cuda:{count - 1}")
    elif dev.type != "cpu" and nproc > 1:
        raise ConfigError(f"--nproc {nproc}: data-parallel training runs on cpu (gloo) or cuda (nccl), not {dev.type}")
    elif dev.type == "meta":  # tensors without data: the first step would fail
        raise ConfigError(f"--device {device}: the meta device holds no data and cannot train; use cpu or cuda")
    elif dev.type != "cpu":
        # mps, xpu...: torch names them on every build, but a build without one fails only when
        # the model is moved there, as a RuntimeError from deep inside torch
        try:
            torch.empty(0, device=dev)
        except (RuntimeError, AssertionError) as exc:
            raise ConfigError(f"--device {device}: not usable with this torch {torch.__version__} ({str(exc)[:120]}); use --device cpu") from None
    return nproc


def init_process(rank: int, world: int, local_rank: int, device: str, init_method: str = "env://") -> Dist:
    """Join the process group (gloo for cpu, nccl for cuda); world 1 needs no group."""
    dev = torch.device(device)
    if dev.type == "cuda":
        dev = torch.device("cuda", local_rank if world > 1 or dev.index is None else dev.index)
        torch.cuda.set_device(dev)
    if world == 1:
        return Dist(0, 1, 0, dev)
    if dev.type == "cuda":
        tdist.init_process_group("nccl", init_method=init_method, rank=rank, world_size=world, timeout=COLLECTIVE_TIMEOUT, device_id=dev)
    else:
        tdist.init_process_group("gloo", init_method=init_method, rank=rank, world_size=world, timeout=COLLECTIVE_TIMEOUT)
    return Dist(rank, world, local_rank, dev)


def teardown(d: Dist, clean: bool = True) -> None:
    """Leave the process group; ``clean``: wait for every rank first (rank 0 may still be evaluating)."""
    if not d.enabled or not tdist.is_initialized():
        return
    if clean:
        tdist.barrier()
    tdist.destroy_process_group()


# ---- launching ------------------------------------------------------------------------------

RankFn = Callable[[Dist, Any], None]


def launch(fn: RankFn, nproc: int, payload: Any, device: str) -> None:
    """Run ``fn(dist, payload)`` in ``nproc`` spawned processes on this machine and wait for all.

    ``fn`` must be importable (a module-level function) and ``payload``
    picklable. The first rank to fail stops the others; its error comes back
    as one :class:`RankFailedError`.
    """
    import torch.multiprocessing as mp
    from torch.multiprocessing.spawn import ProcessException

    with tempfile.TemporaryDirectory(prefix="hyperdcm-ddp-") as tmp:
        ctx = mp.start_processes(
            _rank_entry, args=(fn, payload, nproc, device, tmp, os.getpid()), nprocs=nproc, join=False, start_method="spawn"
        )
        spawn_log = logging.getLogger("torch.multiprocessing.spawn")
        level = spawn_log.level
        spawn_log.setLevel(logging.ERROR)  # "Terminating process ... via SIGTERM" per stopped rank
        try:
            while not ctx.join():
                pass
        except ProcessException as exc:
            raise _first_failure(Path(tmp), nproc, exc) from None
        except BaseException:
            for p in ctx.processes:
                if p.is_alive():
                    p.terminate()
            raise
        finally:
            spawn_log.setLevel(level)


#: how often a spawned rank checks that its launcher is still there
LAUNCHER_POLL_S = 0.5


def _exit_with_launcher(launcher_pid: int, tmp: str) -> None:
    """End this rank once the launcher that spawned it is gone, removing the launch's ``tmp`` folder.

    Why: a launcher killed by SIGKILL or SIGTERM (a scheduler's time limit,
    ``timeout``, an OOM kill) runs no ``finally``, and torch's own
    parent-death signal for its children is SIGINT, which a process started
    in the background of a script (``train --nproc 2 &``) ignores. The
    orphaned ranks would go on writing checkpoints and results after the
    run's training lock went with the launcher, while the rerun that resumes
    the run trains it too.
    """

    def watch() -> None:
        while os.getppid() == launcher_pid:
            time.sleep(LAUNCHER_POLL_S)
        shutil.rmtree(tmp, ignore_errors=True)  # the killed launcher's TemporaryDirectory: each rank tries
        os._exit(1)  # nobody reads the code; interpreter teardown could hang in a collective

    threading.Thread(target=watch, name="hyperdcm-launcher-watch", daemon=True).start()


def _rank_entry(rank: int, fn: RankFn, payload: Any, world: int, device: str, tmp: str, launcher_pid: int | None = None) -> None:
    d: Dist | None = None
    if launcher_pid is not None:
        _exit_with_launcher(launcher_pid, tmp)
    try:
        d = init_process(rank, world, rank, device, f"file://{tmp}/rendezvous")
        fn(d, payload)
        teardown(d)
    except KeyboardInterrupt:
        sys.exit(130)
    except BaseException as exc:  # noqa: BLE001 -- every failure becomes one record, never a traceback per rank
        if isinstance(exc, SystemExit) and not exc.code:
            raise
        code = exc.exit_code if isinstance(exc, HyperdcmError) else (int(exc.code) if isinstance(exc, SystemExit) and isinstance(exc.code, int) else 1)
        record = {
            "time_ns": time.time_ns(),
            "rank": rank,
            "user_error": isinstance(exc, HyperdcmError),
            "message": str(exc) if isinstance(exc, HyperdcmError) else f"{type(exc).__name__}: {exc}",
            "exit_code": code,
            "traceback": None if isinstance(exc, HyperdcmError) else traceback.format_exc(),
        }
        path = Path(tmp) / f"error-{rank}.json"
        part = path.with_suffix(".part")
        part.write_text(json.dumps(record))
        os.replace(part, path)
        sys.stdout.flush()
        sys.stderr.flush()
        if d is not None:
            try:
                teardown(d, clean=False)
            except Exception:  # noqa: BLE001 -- the group may already be broken
                pass
        os._exit(code)  # skip interpreter teardown: a peer's broken collective must not hang this rank


def _first_failure(tmp: Path, world: int, exc: Exception) -> RankFailedError:
    records = []
    for p in tmp.glob("error-*.json"):
        try:
            records.append(json.loads(p.read_text()))
        except (OSError, json.JSONDecodeError):
            continue
    if not records:
        index = getattr(exc, "error_index", "?")
        signal_name = getattr(exc, "signal_name", None)
        how = f"was killed by {signal_name}" if signal_name else f"exited with code {getattr(exc, 'exit_code', '?')}"
        hint = " (out of memory?)" if signal_name == "SIGKILL" else ""
        return RankFailedError(f"training rank {index} of {world} {how} without an error message{hint}")
    first = min(records, key=lambda r: r["time_ns"])
    if not first["user_error"] and first["traceback"]:
        sys.stderr.write(f"traceback of training rank {first['rank']} of {world}, the first to fail:\n{first['traceback']}")
    return RankFailedError(f"training rank {first['rank']} of {world}: {first['message']}", int(first["exit_code"]) or 1)


def run_torchrun_rank(fn: RankFn, payload: Any, device: str, env: TorchrunEnv) -> None:
    """Run ``fn`` as the rank torchrun started; a failure is one line naming the rank."""
    d = init_process(env.rank, env.world, env.local_rank, device)
    try:
        fn(d, payload)
    except HyperdcmError as exc:
        teardown(d, clean=False)
        raise RankFailedError(f"training rank {env.rank} of {env.world}: {exc}", exc.exit_code) from None
    except BaseException:
        teardown(d, clean=False)
        raise
    teardown(d)


# ---- step trace -------------------------------------------------------------------------------


class StepTrace:
    """Per-rank JSON lines of what each step trained on, when ``HYPERDCM_TRAIN_TRACE`` names a directory."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._file: Any = None

    @classmethod
    def from_env(cls, rank: int) -> StepTrace:
        root = os.environ.get(TRACE_ENV)
        return cls(Path(root) / f"rank-{rank}.jsonl" if root else None)

    @property
    def active(self) -> bool:
        return self.path is not None

    def record(
        self, stage: int, epoch: int, step: int, batch: np.ndarray, shard: BatchShard | None, replay: np.ndarray | None,
        goal_mask: np.ndarray | None = None, shifts: np.ndarray | None = None,
    ) -> None:
        """One step: the global ``batch``, this rank's rows of it, the replayed samples appended to it, their goal mask and view shifts."""
        if self.path is None:
            return
        if self._file is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "a", buffering=1)
        start, stop = (shard.start, shard.stop) if shard is not None else (0, len(batch))

        def refs(a: np.ndarray) -> list[list[int]]:
            return [[int(s["scene"]), int(s["anchor"]), int(s["goal"])] for s in a]

        line = {
            "stage": stage,
            "epoch": epoch,
            "step": step,
            "size": len(batch),
            "rows": [start, stop],
            "batch": refs(batch),
            "replay": None if replay is None else refs(replay),
            "goal_mask": None if goal_mask is None else [bool(m) for m in goal_mask],
            "shifts": None if shifts is None else [int(v) for v in shifts],  # this rank's rows
        }
        self._file.write(json.dumps(line) + "\n")
