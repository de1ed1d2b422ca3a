"""The Ray executor: frame-wise stages as Ray Data ``map_batches`` on an actor pool.

For a :class:`~pipeline.batch.BatchStage` the driver (this process, holding
the entry's lock) runs ``prepare``; every chunk becomes one block of a Ray
dataset, tagged with its index, and ``map_batches`` runs the stage's
``process`` once per chunk, in one of two ways (``compute`` in
``[executor.ray.stages.<name>]``, with ``num_cpus`` / ``num_gpus`` per worker):

* ``actors``: :class:`RayBatchWorker`, a callable class on an actor pool
  (``ActorPoolStrategy``), ``setup`` (the model load) once per actor. Ray
  Data starts a fresh pool for every dataset, i.e. for every entry: seconds
  of process start and imports each time. The default where ``num_gpus > 0``.
* ``tasks``: :func:`run_chunks_task` as Ray tasks on Ray's long-lived worker
  processes, ``setup`` once per process and stage config, kept there for the
  next entries; nothing starts per entry. The default on CPUs.

Results stream back to the driver, are put back in chunk order and go through the
stage's ``finish``: journal shards, counters, output batches. The runner then
commits the entry through the store exactly as for the local executor: Ray
itself writes nothing into the store.

A user error raised on a worker (a :class:`~pipeline.errors.HyperdcmError`:
bad config, bad input) comes back as data with the chunk and is raised here
as the same class with the same one-line message.

Stages that are not frame-wise (decode, graph, project) run in the driver as
with the local executor; so does a stage whose backend distributes itself
(``backend = "vllm"`` through ``ray.data.llm``), after Ray is started here.

Ray is imported and started on the first stage that needs it: a fully cached
``run --executor ray`` never imports it. A Ray instance this executor starts
is stopped by :meth:`RayExecutor.close`; one that was already running (a
cluster joined with ``address``, or a caller's ``ray.init``) is left alone.
A ``host:port`` address nothing answers at is a one-line ConfigError
(:func:`check_reachable`) rather than ``ray.init`` retrying it forever, and a
batch whose worker dies more than ``max_retries`` times (killed for memory, a
crash) is one StageError rather than Ray Data's endless retries.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import time
import warnings
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.batch import (
    CHUNK_COLUMN,
    INFO_COLUMN,
    BatchJob,
    BatchResults,
    BatchStage,
    BatchWorker,
    conform,
    merge_info,
    run_batches,
)
from pipeline.errors import ConfigError, HyperdcmError, StageError
from pipeline.executors.settings import RaySettings, RayStageSettings
from pipeline.stage import Stage, StageContext, StageReport


def _runs(ids: np.ndarray) -> Iterator[tuple[int, int, int]]:
    """(start, stop, value) of each run of equal values."""
    if len(ids) == 0:
        return
    cut = np.flatnonzero(np.diff(ids)) + 1
    starts = [0, *cut.tolist()]
    stops = [*cut.tolist(), len(ids)]
    for a, b in zip(starts, stops):
        yield a, b, int(ids[a])


def _to_batch(table: pa.Table) -> pa.RecordBatch:
    table = table.combine_chunks()
    batches = table.to_batches()
    return batches[0] if batches else pa.RecordBatch.from_pylist([], schema=table.schema)


def _error_block(table: pa.Table, exc: HyperdcmError) -> pa.Table:
    """A user error (bad config, bad input) travels back as data, not as a Ray
    exception: Ray's wrappers lose the exception object, and the CLI must
    print the one-line message."""
    cell = json.dumps({"error": {"type": type(exc).__name__, "message": str(exc)}})
    n = table.num_rows
    return pa.table({CHUNK_COLUMN: table.column(CHUNK_COLUMN), INFO_COLUMN: pa.array([cell] + [None] * (n - 1), pa.string())})


def _process_tagged(worker: BatchWorker | HyperdcmError, table: pa.Table) -> pa.Table:
    """Run ``worker`` on each chunk of a tagged block; results keep the tag and carry the info."""
    if isinstance(worker, HyperdcmError):  # setup() failed
        return _error_block(table, worker)
    ids = table.column(CHUNK_COLUMN).to_numpy()
    outs = []
    for start, stop, chunk in _runs(ids):
        part = _to_batch(table.slice(start, stop - start).drop_columns([CHUNK_COLUMN]))
        try:
            out, delta, seconds = worker(part)
        except HyperdcmError as exc:
            return _error_block(table, exc)
        n = out.num_rows
        info = json.dumps({"info": delta, "seconds": seconds}, default=str)
        t = pa.Table.from_batches([out])
        t = t.append_column(CHUNK_COLUMN, pa.array(np.full(n, chunk, dtype=np.int64)))
        t = t.append_column(INFO_COLUMN, pa.array([info] + [None] * (n - 1), pa.string()))
        outs.append(t)
    return pa.concat_tables(outs)


class RayBatchWorker:
    """The callable class ``map_batches`` runs on each actor (compute = "actors")."""

    def __init__(self, stage: BatchStage[Any], config: Any, params: dict[str, Any]) -> None:
        self.worker: BatchWorker | HyperdcmError
        try:
            self.worker = BatchWorker(stage, config, params)
        except HyperdcmError as exc:  # reported with the first batch
            self.worker = exc

    def __call__(self, table: pa.Table) -> pa.Table:
        return _process_tagged(self.worker, table)

    def __del__(self) -> None:
        try:
            if isinstance(self.worker, BatchWorker):
                self.worker.close()
        except Exception:  # noqa: BLE001 - an actor going away must not raise
            pass


#: compute = "tasks": this Ray worker process's workers by (stage, config, params), least recently used first
_PROCESS_WORKERS: OrderedDict[str, BatchWorker] = OrderedDict()
#: at most this many set-up stages per process (one per frame-wise stage of `extract`)
PROCESS_WORKERS_MAX = 4


def _task_key(stage: BatchStage[Any], config: Any, params: dict[str, Any]) -> str:
    cls = type(stage)
    return json.dumps(
        [cls.__module__, cls.__qualname__, config.model_dump(mode="json"), params], sort_keys=True, default=str
    )


def run_chunks_task(table: pa.Table, stage: BatchStage[Any], config: Any, params: dict[str, Any]) -> pa.Table:
    """The function ``map_batches`` runs as Ray tasks (compute = "tasks"): setup()
    once per worker process and (stage, config, params), kept for the next
    tasks, entries and runs of that process (the least recently used of more
    than :data:`PROCESS_WORKERS_MAX` is torn down)."""
    key = _task_key(stage, config, params)
    worker = _PROCESS_WORKERS.get(key)
    if worker is None:
        try:
            worker = BatchWorker(stage, config, params)
        except HyperdcmError as exc:
            return _error_block(table, exc)
        _PROCESS_WORKERS[key] = worker
        while len(_PROCESS_WORKERS) > PROCESS_WORKERS_MAX:
            _PROCESS_WORKERS.popitem(last=False)[1].close()
    _PROCESS_WORKERS.move_to_end(key)
    return _process_tagged(worker, table)


def _raise_remote(cell: str | None) -> None:
    """Re-raise a worker's user error (see :func:`_error_block`) as its own class."""
    if not cell or '"error"' not in cell:
        return
    rec = json.loads(cell).get("error")
    if rec:
        import pipeline.errors as errors

        cls = getattr(errors, rec["type"], None)
        if not (isinstance(cls, type) and issubclass(cls, HyperdcmError)):
            cls = StageError
        raise cls(rec["message"])


def _remote_option(map_batches: Any, name: str, value: Any) -> dict[str, Any]:
    """``{name: value}`` for ``map_batches``, as a named parameter or one of its ``**ray_remote_args``.

    Ray Data deprecates the ``**ray_remote_args`` catch-all (a warning on every
    entry) but names no retry parameter; a Ray without either gets nothing, and
    its own retry default.
    """
    import inspect

    params = inspect.signature(map_batches).parameters
    if name in params:
        return {name: value}
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        warnings.filterwarnings("ignore", message="`ray_remote_args` is deprecated")
        return {name: value}
    return {}


class RayResults(BatchResults):
    def __init__(
        self,
        executor: RayExecutor,
        stage: BatchStage[Any],
        config: Any,
        job: BatchJob,
        settings: RayStageSettings,
        report: StageReport,
    ) -> None:
        self.executor, self.stage, self.config, self.job, self.settings = executor, stage, config, job, settings
        self.report = report
        self.info: dict[str, Any] = {}
        self.seconds = 0.0
        self._gen = None

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()

    def _pool(self, ray: Any, chunks: int) -> tuple[int, int]:
        """(min, max) actors, or tasks at once."""
        s = self.settings
        res = ray.cluster_resources()
        if s.num_gpus > res.get("GPU", 0):
            raise ConfigError(
                f"executor.ray.stages.{self.stage.name}.num_gpus = {s.num_gpus:g}, but the Ray cluster has "
                f"{res.get('GPU', 0):g} GPUs"
            )
        if isinstance(s.concurrency, tuple):
            return s.concurrency
        if s.concurrency is not None:
            return s.concurrency, s.concurrency
        size = default_pool_size(res.get("CPU", 1), res.get("GPU", 0), s.num_cpus, s.num_gpus, chunks)
        return size, size

    def _run(self) -> Iterator[pa.RecordBatch]:
        chunks: list[pa.Table] = []
        for i, c in enumerate(b for b in self.job.chunks if b.num_rows):
            t = pa.Table.from_batches([c])
            chunks.append(t.append_column(CHUNK_COLUMN, pa.array(np.full(t.num_rows, i, dtype=np.int64))))
        if not chunks:
            return
        ray = self.executor.start()
        expected = [t.num_rows for t in chunks]
        s = self.settings
        remote: dict[str, Any] = {}
        if s.memory_mb:
            remote["memory"] = s.memory_mb * 1024 * 1024
        lo, hi = self._pool(ray, len(chunks))
        compute = s.compute if s.compute != "auto" else ("actors" if s.num_gpus > 0 else "tasks")
        if compute == "tasks" and s.num_gpus > 0:
            raise ConfigError(
                f"executor.ray.stages.{self.stage.name}: compute = 'tasks' is for CPU stages (a model cached in a "
                "worker process cannot follow a task to another GPU); use compute = 'actors' with num_gpus"
            )
        # provenance: where the rows were computed (not part of the key)
        self.report.info["executor"] = {
            "kind": "ray",
            "ray": ray.__version__,
            "compute": compute,
            "chunks": len(chunks),
            "workers": lo if lo == hi else [lo, hi],
            "num_cpus": s.num_cpus,
            "num_gpus": s.num_gpus,
        }
        common: dict[str, Any] = dict(
            batch_size=None,  # one block = one chunk = one process() call
            batch_format="pyarrow",
            zero_copy_batch=True,
            num_cpus=s.num_cpus,
            num_gpus=s.num_gpus or None,
            **remote,
        )
        data = ray.data.from_arrow(chunks)
        if compute == "tasks":
            ds = data.map_batches(
                run_chunks_task,
                fn_kwargs={"stage": self.stage, "config": self.config, "params": self.job.params},
                compute=ray.data.TaskPoolStrategy(size=hi),
                **_remote_option(data.map_batches, "max_retries", s.max_retries),
                **common,
            )
        else:
            pool_kw: dict[str, Any] = {"min_size": lo, "max_size": hi}
            if s.max_tasks_in_flight_per_actor is not None:
                pool_kw["max_tasks_in_flight_per_actor"] = s.max_tasks_in_flight_per_actor
            ds = data.map_batches(
                RayBatchWorker,
                fn_constructor_args=(self.stage, self.config, self.job.params),
                compute=ray.data.ActorPoolStrategy(**pool_kw),
                # the pool's dead actors are restarted; a batch is retried this often
                **_remote_option(data.map_batches, "max_task_retries", s.max_retries),
                **common,
            )
        pieces: dict[int, list[pa.Table]] = {}
        got = [0] * len(chunks)
        next_chunk = 0
        for block in self._blocks(ds):
            for cell in block.column(INFO_COLUMN).to_pylist():
                _raise_remote(cell)
            for start, stop, chunk in _runs(block.column(CHUNK_COLUMN).to_numpy()):
                pieces.setdefault(chunk, []).append(block.slice(start, stop - start))
                got[chunk] += stop - start
                if got[chunk] > expected[chunk]:
                    raise StageError(f"{self.stage.name}: Ray returned {got[chunk]} rows for a chunk of {expected[chunk]}")
            while next_chunk < len(chunks) and got[next_chunk] == expected[next_chunk]:
                yield self._assemble(pieces.pop(next_chunk))
                next_chunk += 1
        if next_chunk != len(chunks):
            raise StageError(f"{self.stage.name}: Ray returned results for {next_chunk} of {len(chunks)} chunks")
        self.report.info["executor"]["process_s"] = round(self.seconds, 3)  # in process(), summed over workers

    def _blocks(self, ds: Any) -> Iterator[pa.Table]:
        """The result blocks; a worker dying on a batch more than ``max_retries`` times is one StageError."""
        from ray import exceptions as rex

        died = (rex.WorkerCrashedError, rex.RayActorError, rex.OutOfMemoryError, rex.NodeDiedError)
        try:
            yield from ds.iter_batches(batch_size=None, batch_format="pyarrow")
        except died as exc:
            name, retries = self.stage.name, self.settings.max_retries
            first = (str(exc).strip().splitlines() or [""])[0][:200]
            raise StageError(
                f"{name}: a Ray worker died running a batch, also on its {retries} retries "
                f"(executor.ray.stages.{name}.max_retries), so it was killed for memory or crashed ({type(exc).__name__}: "
                f"{first}); give executor.ray.stages.{name} more memory_mb or a smaller batch_size, or see the worker "
                "logs (/tmp/ray/session_latest/logs)"
            ) from None

    def _assemble(self, parts: list[pa.Table]) -> pa.RecordBatch:
        table = pa.concat_tables(parts)
        for cell in table.column(INFO_COLUMN).to_pylist():
            if cell:
                rec = json.loads(cell)
                merge_info(self.info, rec["info"])
                self.seconds += rec["seconds"]
        return conform(table.drop_columns([CHUNK_COLUMN, INFO_COLUMN]), self.job.result_schema, self.stage.name)


class RayExecutor:
    name = "ray"

    def __init__(self, settings: RaySettings | None = None) -> None:
        self.settings = settings or RaySettings()
        self._ray: Any = None
        self._owned = False
        #: seconds ray.init took (0 when Ray was already running)
        self.startup_seconds = 0.0

    # ---- Ray itself -------------------------------------------------------
    def start(self) -> Any:
        """Import and start (or join) Ray once; returns the ``ray`` module."""
        if self._ray is not None:
            return self._ray
        try:
            import ray
            import ray.data
        except ImportError as exc:
            from pipeline.executors import RAY_INSTALL_HINT

            raise ConfigError(f"--executor ray needs Ray ({exc}): {RAY_INSTALL_HINT}") from None
        s = self.settings
        if not s.progress_bars:
            logging.getLogger("ray.data").setLevel(logging.WARNING)
        if not ray.is_initialized():
            t0 = time.perf_counter()
            kwargs = init_kwargs(s, os.environ)
            try:
                ray.init(**kwargs)
            except ConnectionError as exc:
                raise ConfigError(f"executor.ray.address = {s.address!r}: cannot reach a Ray cluster ({exc})") from None
            self._owned = True
            self.startup_seconds = time.perf_counter() - t0
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = s.progress_bars
        self._ray = ray
        return ray

    def close(self) -> None:
        if self._ray is not None and self._owned:
            self._ray.shutdown()
        self._ray, self._owned = None, False

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- stages -------------------------------------------------------------
    def run_stage(self, stage: Stage[Any], ctx: StageContext[Any]) -> Iterator[pa.RecordBatch]:
        if not isinstance(stage, BatchStage):
            return stage.run(ctx)
        if not stage.distributed(ctx.config):
            self.start()  # the backend submits its own Ray Data jobs (ray.data.llm)
            return stage.run(ctx)
        settings = self.settings.for_stage(stage.name)

        def mapper(st: BatchStage[Any], config: Any, job: BatchJob) -> BatchResults:
            return RayResults(self, st, config, job, settings, ctx.report)

        return run_batches(stage, ctx, mapper, requested_rows=settings.batch_size)


#: seconds to wait for a TCP connection to a cluster's GCS address before calling it unreachable
REACH_TIMEOUT_S = 10.0


def init_kwargs(s: RaySettings, environ: Mapping[str, str]) -> dict[str, Any]:
    """``ray.init``'s arguments for these settings, or a ConfigError for what Ray would hang on or answer with a traceback.

    An address (the settings', else ``RAY_ADDRESS``, which ``ray.init`` reads itself) is
    checked first (:func:`check_reachable`); sizes are for a local instance only, and
    ``ray.init`` refuses them beside ``RAY_ADDRESS`` with a ValueError.
    """
    kwargs: dict[str, Any] = {
        "include_dashboard": False,
        "logging_level": logging.INFO if s.progress_bars else logging.WARNING,
        "log_to_driver": s.progress_bars,
    }
    if s.runtime_env:
        kwargs["runtime_env"] = s.runtime_env
    if s.address:
        check_reachable(s.address)
        kwargs["address"] = s.address
        return kwargs
    joined = environ.get("RAY_ADDRESS", "")
    if joined:
        sizes = [f"executor.ray.{n}" for n in ("num_cpus", "num_gpus", "object_store_memory_mb") if getattr(s, n)]
        if sizes:
            raise ConfigError(
                f"RAY_ADDRESS={joined!r} joins a running Ray cluster, which has its own size, and {', '.join(sizes)} "
                "sizes a local one; unset those settings, or unset RAY_ADDRESS to start a local instance"
            )
        check_reachable(joined, "RAY_ADDRESS")
        return kwargs
    for name in ("num_cpus", "num_gpus"):
        if getattr(s, name) is not None:
            kwargs[name] = getattr(s, name)
    if s.object_store_memory_mb:
        kwargs["object_store_memory"] = s.object_store_memory_mb * 1024 * 1024
    return kwargs


def check_reachable(address: str, where: str = "executor.ray.address") -> None:
    """A ConfigError when nothing accepts a connection at a ``host:port`` GCS address.

    Why: ``ray.init`` retries such an address forever, printing a warning
    every few seconds, and ignores SIGTERM meanwhile. ``auto``, ``local``
    and ``ray://`` client addresses are left to Ray, which answers them
    with an error of its own.
    """
    if "://" in address or ":" not in address:
        return
    host, _, port_text = address.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"{where} = {address!r}: the port {port_text!r} is not a number; write host:port, auto or ray://host:10001") from None
    try:
        socket.create_connection((host, port), timeout=REACH_TIMEOUT_S).close()
    except OSError as exc:
        raise ConfigError(
            f"{where} = {address!r}: no Ray cluster answers at {host}:{port} ({exc.strerror or exc}); start one "
            f"there (`ray start --head --port {port}`), or fix {'RAY_ADDRESS' if where == 'RAY_ADDRESS' else '[executor.ray] address / --ray-address'}"
        ) from None


def default_pool_size(cpus: float, gpus: float, num_cpus: float, num_gpus: float, chunks: int) -> int:
    """Actors a stage gets without a ``concurrency`` setting: as many as the
    cluster's CPUs (and GPUs) hold, at least one, at most one per chunk."""
    size = math.floor(cpus / num_cpus)
    if num_gpus > 0:
        size = min(size, math.floor(gpus / num_gpus))
    return max(1, min(size, chunks))
