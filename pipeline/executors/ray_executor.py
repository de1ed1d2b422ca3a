"""The Ray executor: frame-wise stages as Ray Data ``map_batches`` on an actor pool.

For a :class:`~pipeline.batch.BatchStage` the driver (this process, holding
the entry's lock) runs ``prepare``; every chunk becomes one block of a Ray
dataset, tagged with its index; ``map_batches`` runs :class:`RayBatchWorker`,
a callable class that calls the stage's ``setup`` once per actor and
``process`` once per chunk (``compute=ActorPoolStrategy``, ``num_cpus`` /
``num_gpus`` per actor from ``[executor.ray.stages.<name>]``). Results
stream back to the driver, are put back in chunk order and go through the
stage's ``finish``: journal shards, counters, output batches. The runner then
commits the entry through the store exactly as for the local executor: Ray
itself writes nothing into the store.

Stages that are not frame-wise (decode, graph, project) run in the driver as
with the local executor; so does a stage whose backend distributes itself
(``backend = "vllm"`` through ``ray.data.llm``), after Ray is started here.

Ray is imported and started on the first stage that needs it: a fully cached
``run --executor ray`` never imports it. A Ray instance this executor starts
is stopped by :meth:`RayExecutor.close`; one that was already running (a
cluster joined with ``address``, or a caller's ``ray.init``) is left alone.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Iterator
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


class RayBatchWorker:
    """The callable class ``map_batches`` runs on each actor."""

    def __init__(self, stage: BatchStage[Any], config: Any, params: dict[str, Any]) -> None:
        self.worker = BatchWorker(stage, config, params)

    def __call__(self, table: pa.Table) -> pa.Table:
        ids = table.column(CHUNK_COLUMN).to_numpy()
        outs = []
        for start, stop, chunk in _runs(ids):
            part = _to_batch(table.slice(start, stop - start).drop_columns([CHUNK_COLUMN]))
            out, delta, seconds = self.worker(part)
            n = out.num_rows
            info = json.dumps({"info": delta, "seconds": seconds}, default=str)
            t = pa.Table.from_batches([out])
            t = t.append_column(CHUNK_COLUMN, pa.array(np.full(n, chunk, dtype=np.int64)))
            t = t.append_column(INFO_COLUMN, pa.array([info] + [None] * (n - 1), pa.string()))
            outs.append(t)
        return pa.concat_tables(outs)

    def __del__(self) -> None:
        try:
            self.worker.close()
        except Exception:  # noqa: BLE001 - an actor going away must not raise
            pass


def _user_error(exc: BaseException) -> HyperdcmError | None:
    """The HyperdcmError a worker raised, out of Ray's wrappers (so the CLI prints one line)."""
    seen: set[int] = set()
    todo: list[BaseException | None] = [exc]
    while todo:
        e = todo.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        cause = getattr(e, "cause", None)
        if isinstance(cause, BaseException):
            todo.append(cause)
        if isinstance(e, HyperdcmError):
            # RayTaskError subclasses the user's exception type; rebuild a plain one
            base = next((c for c in type(e).__mro__ if issubclass(c, HyperdcmError) and c.__module__.startswith("pipeline")), StageError)
            msg = e.args[0] if e.args and isinstance(e.args[0], str) else str(e)
            return base(msg)
        todo += [e.__cause__, e.__context__]
    return None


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
        self._gen: Iterator[pa.RecordBatch] | None = None

    def __iter__(self) -> Iterator[pa.RecordBatch]:
        if self._gen is None:
            self._gen = self._run()
        return self._gen

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()

    def _pool(self, ray: Any, chunks: int) -> Any:
        s = self.settings
        if isinstance(s.concurrency, tuple):
            return ray.data.ActorPoolStrategy(min_size=s.concurrency[0], max_size=s.concurrency[1])
        if s.concurrency is not None:
            return ray.data.ActorPoolStrategy(size=s.concurrency)
        res = ray.cluster_resources()
        if s.num_gpus > res.get("GPU", 0):
            raise ConfigError(
                f"executor.ray.stages.{self.stage.name}.num_gpus = {s.num_gpus:g}, but the Ray cluster has "
                f"{res.get('GPU', 0):g} GPUs"
            )
        size = default_pool_size(res.get("CPU", 1), res.get("GPU", 0), s.num_cpus, s.num_gpus, chunks)
        return ray.data.ActorPoolStrategy(size=size)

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
        pool = self._pool(ray, len(chunks))
        if s.max_tasks_in_flight_per_actor is not None:
            pool = ray.data.ActorPoolStrategy(
                min_size=pool.min_size, max_size=pool.max_size, max_tasks_in_flight_per_actor=s.max_tasks_in_flight_per_actor
            )
        # provenance: where the rows were computed (not part of the key)
        self.report.info["executor"] = {
            "kind": "ray",
            "ray": ray.__version__,
            "chunks": len(chunks),
            "actors": [pool.min_size, pool.max_size] if pool.min_size != pool.max_size else pool.min_size,
            "num_cpus": s.num_cpus,
            "num_gpus": s.num_gpus,
        }
        ds = ray.data.from_arrow(chunks).map_batches(
            RayBatchWorker,
            fn_constructor_args=(self.stage, self.config, self.job.params),
            batch_size=None,  # one block = one chunk = one process() call
            batch_format="pyarrow",
            zero_copy_batch=True,
            compute=pool,
            num_cpus=s.num_cpus,
            num_gpus=s.num_gpus or None,
            **remote,
        )
        pieces: dict[int, list[pa.Table]] = {}
        got = [0] * len(chunks)
        next_chunk = 0
        try:
            for block in ds.iter_batches(batch_size=None, batch_format="pyarrow"):
                for start, stop, chunk in _runs(block.column(CHUNK_COLUMN).to_numpy()):
                    pieces.setdefault(chunk, []).append(block.slice(start, stop - start))
                    got[chunk] += stop - start
                    if got[chunk] > expected[chunk]:
                        raise StageError(f"{self.stage.name}: Ray returned {got[chunk]} rows for a chunk of {expected[chunk]}")
                while next_chunk < len(chunks) and got[next_chunk] == expected[next_chunk]:
                    yield self._assemble(pieces.pop(next_chunk))
                    next_chunk += 1
        except HyperdcmError:
            raise
        except Exception as exc:
            err = _user_error(exc)
            if err is not None:
                raise err from None
            raise
        if next_chunk != len(chunks):
            raise StageError(f"{self.stage.name}: Ray returned results for {next_chunk} of {len(chunks)} chunks")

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
            kwargs: dict[str, Any] = {
                "include_dashboard": False,
                "logging_level": logging.INFO if s.progress_bars else logging.WARNING,
                "log_to_driver": s.progress_bars,
            }
            if s.runtime_env:
                kwargs["runtime_env"] = s.runtime_env
            if s.address:
                kwargs["address"] = s.address
            else:
                for name in ("num_cpus", "num_gpus"):
                    if getattr(s, name) is not None:
                        kwargs[name] = getattr(s, name)
                if s.object_store_memory_mb:
                    kwargs["object_store_memory"] = s.object_store_memory_mb * 1024 * 1024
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


def default_pool_size(cpus: float, gpus: float, num_cpus: float, num_gpus: float, chunks: int) -> int:
    """Actors a stage gets without a ``concurrency`` setting: as many as the
    cluster's CPUs (and GPUs) hold, at least one, at most one per chunk."""
    size = math.floor(cpus / num_cpus)
    if num_gpus > 0:
        size = min(size, math.floor(gpus / num_gpus))
    return max(1, min(size, chunks))
