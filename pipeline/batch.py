"""Frame-wise stages: one per-batch contract that every executor runs.

A :class:`BatchStage` splits its work in two halves:

* **driver side**, in the process that holds the entry's lock:
  :meth:`~BatchStage.prepare` reads the inputs and cuts the work into chunks
  of rows (deduplicated, minus what the shard journal already holds);
  :meth:`~BatchStage.finish` consumes one result per chunk, in chunk order,
  writes journal shards, counts, and yields the entry's record batches;
* **worker side**, where the model lives: :meth:`~BatchStage.setup` loads
  the model once (per run locally, per actor on Ray), :meth:`~BatchStage.process`
  turns one chunk into one result batch (one row out per row in, same order),
  :meth:`~BatchStage.teardown` lets it go.

The local executor (:meth:`BatchStage.run`) loops over the chunks in-process;
the Ray executor (:mod:`pipeline.executors.ray_executor`) ships the same
chunks to an actor pool with ``map_batches``. Both call the *same*
``process`` on the *same* chunks, so both give the same rows; the key is the
runner's and never depends on the executor.

Counters a backend keeps while it works (``describe_info()`` numbers such
as ``http_attempts``, ``unknown_predicates``) are read after every chunk
through :meth:`~BatchStage.batch_info`; numbers travel back as per-chunk
deltas and are summed over all workers, other values keep the latest.
"""

from __future__ import annotations

import time
from abc import abstractmethod
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pipeline.errors import StageError
from pipeline.stage import ConfigT, Stage, StageContext

if TYPE_CHECKING:
    import pyarrow as pa

#: extra columns the Ray executor adds to chunks and results (never stored)
CHUNK_COLUMN = "__hyperdcm_chunk__"
INFO_COLUMN = "__hyperdcm_info__"


@dataclass
class BatchJob:
    """What :meth:`BatchStage.prepare` hands an executor."""

    #: the work, one record batch per :meth:`BatchStage.process` call; may be lazy
    chunks: Iterable[pa.RecordBatch]
    #: what ``process`` returns for a chunk (results are cast to it)
    result_schema: pa.Schema
    #: picklable facts beyond the config that ``setup`` needs (e.g. the graph's relation names)
    params: dict[str, Any] = field(default_factory=dict)
    #: driver-side state for ``finish``; never shipped to a worker
    state: Any = None


class BatchResults(Iterable["pa.RecordBatch"]):
    """One result batch per non-empty chunk, in chunk order. ``info`` and
    ``seconds`` (time spent in ``process``, summed over workers) are complete
    once the iteration is."""

    info: dict[str, Any]
    seconds: float
    _gen: Iterator[pa.RecordBatch] | None = None

    def __iter__(self) -> Iterator[pa.RecordBatch]:
        # one generator per results object: iterating again continues, never reruns the chunks
        if self._gen is None:
            self._gen = self._run()
        return self._gen

    def _run(self) -> Iterator[pa.RecordBatch]:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - default
        pass


Mapper = Callable[["BatchStage[Any]", Any, BatchJob], BatchResults]


class BatchStage(Stage[ConfigT]):
    """A stage whose rows are computed chunk by chunk by a pure ``process``."""

    # ---- driver side ----------------------------------------------------
    def chunk_rows(self, config: ConfigT, requested: int | None) -> int:
        """Rows per chunk. ``requested`` is the executor's batch size setting
        (None: none set). Stages whose chunking is part of the key (float
        rounding depends on which rows share a forward pass) ignore it or
        refuse a different value."""
        return requested or 1024

    @abstractmethod
    def prepare(self, ctx: StageContext[ConfigT], chunk_rows: int) -> BatchJob: ...

    @abstractmethod
    def finish(self, ctx: StageContext[ConfigT], job: BatchJob, results: BatchResults) -> Iterator[pa.RecordBatch]: ...

    def distributed(self, config: ConfigT) -> bool:
        """False when the configured backend distributes itself (vLLM through
        ``ray.data.llm``): executors then run the stage in the driver."""
        return True

    # ---- worker side ----------------------------------------------------
    def setup(self, config: ConfigT, params: dict[str, Any]) -> Any:
        """Load models once; the returned state is passed to every ``process``."""
        return None

    @abstractmethod
    def process(self, state: Any, batch: pa.RecordBatch) -> pa.RecordBatch:
        """One row out per row in, in order, matching ``job.result_schema``."""

    def batch_info(self, state: Any) -> dict[str, Any]:
        """What the worker's backend reports so far (its ``describe_info()``)."""
        return {}

    def teardown(self, state: Any) -> None:
        pass

    # ---- the local executor ----------------------------------------------
    def run(self, ctx: StageContext[ConfigT]) -> Iterator[pa.RecordBatch]:
        return run_batches(self, ctx, LocalResults)


def run_batches(
    stage: BatchStage[Any], ctx: StageContext[Any], mapper: Mapper, requested_rows: int | None = None
) -> Iterator[pa.RecordBatch]:
    """prepare -> map ``process`` over the chunks (how: ``mapper``) -> finish."""
    job = stage.prepare(ctx, stage.chunk_rows(ctx.config, requested_rows))
    results = mapper(stage, ctx.config, job)
    try:
        yield from stage.finish(ctx, job, results)
    finally:
        results.close()


# ---- info counters ------------------------------------------------------
def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def info_delta(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """Numbers as the change since ``before``, everything else as it is now."""
    out: dict[str, Any] = {}
    for k, v in after.items():
        prev = before.get(k)
        out[k] = v - prev if _is_number(v) and _is_number(prev) else v
    return out


def merge_info(into: dict[str, Any], delta: dict[str, Any]) -> None:
    """Sum numbers, keep the latest of everything else."""
    for k, v in delta.items():
        into[k] = into[k] + v if _is_number(v) and _is_number(into.get(k)) else v


class BatchWorker:
    """What runs where the model lives: ``setup`` once, then one call per chunk."""

    def __init__(self, stage: BatchStage[Any], config: Any, params: dict[str, Any]) -> None:
        self.stage = stage
        self.state = stage.setup(config, params)
        self._last = dict(stage.batch_info(self.state))
        self._closed = False

    def __call__(self, batch: pa.RecordBatch) -> tuple[pa.RecordBatch, dict[str, Any], float]:
        t0 = time.perf_counter()
        out = self.stage.process(self.state, batch)
        seconds = time.perf_counter() - t0
        if out.num_rows != batch.num_rows:
            raise StageError(f"{self.stage.name}: process() returned {out.num_rows} rows for a batch of {batch.num_rows}")
        now = dict(self.stage.batch_info(self.state))
        delta = info_delta(self._last, now)
        self._last = now
        return out, delta, seconds

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.stage.teardown(self.state)


def conform(data: pa.RecordBatch | pa.Table, schema: pa.Schema, what: str) -> pa.RecordBatch:
    """``data`` as one record batch of exactly ``schema`` (column order and types)."""
    import pyarrow as pa

    table = pa.Table.from_batches([data]) if isinstance(data, pa.RecordBatch) else data
    missing = [n for n in schema.names if n not in table.column_names]
    if missing:
        raise StageError(f"{what}: result lacks columns {missing}")
    table = table.select(schema.names).cast(schema).combine_chunks()
    batches = table.to_batches()
    if not batches:
        return pa.RecordBatch.from_pylist([], schema=schema)
    assert len(batches) == 1
    return batches[0]


def rechunk(batches: Iterable[pa.RecordBatch], rows: int) -> Iterator[pa.RecordBatch]:
    """Batches of exactly ``rows`` rows (the last one shorter), whatever the input's sizes."""
    import pyarrow as pa

    pending: list[pa.RecordBatch] = []
    have = 0
    for b in batches:
        while b.num_rows:
            take = min(rows - have, b.num_rows)
            pending.append(b.slice(0, take))
            have += take
            b = b.slice(take)
            if have == rows:
                yield conform(pa.Table.from_batches(pending), pending[0].schema, "rechunk")
                pending, have = [], 0
    if have:
        yield conform(pa.Table.from_batches(pending), pending[0].schema, "rechunk")


class LocalResults(BatchResults):
    """The local executor: the chunks, one after the other, in this process."""

    def __init__(self, stage: BatchStage[Any], config: Any, job: BatchJob) -> None:
        self.stage, self.config, self.job = stage, config, job
        self.info: dict[str, Any] = {}
        self.seconds = 0.0
        self._gen = None

    def _run(self) -> Iterator[pa.RecordBatch]:
        worker: BatchWorker | None = None
        try:
            for chunk in self.job.chunks:
                if chunk.num_rows == 0:
                    continue
                if worker is None:  # no model is loaded when there is nothing to do
                    worker = BatchWorker(self.stage, self.config, self.job.params)
                out, delta, seconds = worker(chunk)
                merge_info(self.info, delta)
                self.seconds += seconds
                yield conform(out, self.job.result_schema, self.stage.name)
        finally:
            if worker is not None:
                worker.close()

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()
